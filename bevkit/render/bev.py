"""The privileged bird's-eye view (SPEC 7): single-time binary layers and the ROACH 15-channel stack.

Layers (`BEV_LAYERS`, the one source of truth for their order), each a bool (H, W) raster of the
`BevGrid` (heading up, ego centred left-right, 8 m behind it, 38.4 m square, integer pixel
coordinates at pixel centres); the ego itself is never drawn:

- ``road``: the town's drivable area (union of `Town.road_polygons`).
- ``route``: the next 80 m of `Snapshot.route_xy` (measured along the polyline from its first
  point), a band 3.2 m wide (16 px at paper resolution, like ROACH's 16-px route line).
- ``lane``: every lane marking; ``lane_broken``: broken markings only. A marking is a band as
  wide as its paint (0.15 m; a double centre line 0.45 m) but at least one BEV pixel, so it never
  breaks up at low resolution. Broken markings are dashed like an urban road: 3 m painted, 3 m gap
  (`DASH_M`, `GAP_M`), phase 0 at the first point of the marking's polyline; ``lane`` holds the
  painted dashes only, so ``lane_broken`` is a subset of ``lane``.
- ``vehicle``: other vehicles' boxes at true size.
- ``pedestrian``: pedestrians' boxes scaled x2, each half-extent at least 0.8 m (ROACH).
- ``tl_green``, ``tl_yellow``, ``tl_red``: stop zones of lights whose stop line (its midpoint)
  is within `light_range_m` (50 m) of the ego, in the layer of the light's state (0 green,
  1 yellow, 2 red; any other value, e.g. -1 for a light that is off, draws nothing).

Rasterisation rule: a pixel is set when its centre lies inside the shape, with half-open ties
(left/top edges inclusive, right/bottom exclusive), so areas are preserved: a 4 m x 2 m car at
5 px/m is exactly 20 x 10 px, at 1.25 px/m 5 x 2.5 -> 5 x 2 or 5 x 3 px by position. Shapes are
filled by an exact scanline fill (`fill_polygons`, a numba kernel), not `cv2.fillPoly`, which
rounds vertices to whole pixels and fills inclusively (half a pixel too much on every side) and
XORs overlapping polygons of one call.

Static layers (road, lane, lane_broken) are pre-rasterised once per town and resolution, by the
same rule, into one bit-packed uint8 image at twice the BEV resolution (north up); each frame
samples it at the BEV pixel centres with one nearest-neighbour `cv2.warpAffine` (edges within a
quarter BEV pixel of the exact rule). This beat per-frame culling of static geometry through a
bounding-box index plus `cv2.fillPoly`/`polylines` in Town03: 0.13 vs 0.56 ms at 192 px, 0.04 vs
0.52 ms at 48 px, so only the warp is kept. Memory: one byte per source pixel, e.g. 44 MB for
Town04 at paper resolution (10 px/m source), 11 MB at cpu.

Dynamic shapes (route, boxes, stop zones) are culled to those that can reach the BEV square and
filled together by one scanline pass per frame.

The ROACH stack (`roach_stack`) uses the layers of frames t-15, t-10, t-5, t (oldest first; at
an episode's start the oldest available frame repeats, see `history_indices`).
"""

from __future__ import annotations

import json
import math
import time
from collections import deque

import cv2
import numpy as np
from numba import njit

from bevkit.geometry import BevGrid, box_corners, box_corners_into
from bevkit.sim.state import Snapshot

# ---------------------------------------------------------------------------------------------
# contract constants

BEV_LAYERS = ("road", "route", "lane", "lane_broken", "vehicle", "pedestrian",
              "tl_green", "tl_yellow", "tl_red")
LAYER_INDEX = {name: i for i, name in enumerate(BEV_LAYERS)}
N_LAYERS = len(BEV_LAYERS)
TL_LAYERS = ("tl_green", "tl_yellow", "tl_red")   # by light state 0, 1, 2

ROUTE_LENGTH_M = 80.0
ROUTE_WIDTH_M = 3.2
PED_SCALE = 2.0
PED_MIN_HALF_M = 0.8
LIGHT_RANGE_M = 50.0
DASH_M, GAP_M = 3.0, 3.0
MARKING_WIDTH_M = {"solid": 0.15, "broken": 0.15, "double": 0.45}

# ROACH 15-channel stack, channels first, float32 in [0, 1]
HISTORY_OFFSETS = (15, 10, 5, 0)              # frames t-15, t-10, t-5, t (oldest first)
ROACH_CHANNELS = (("road", "route", "lane")
                  + tuple(f"vehicle_t-{k}" if k else "vehicle_t" for k in HISTORY_OFFSETS)
                  + tuple(f"pedestrian_t-{k}" if k else "pedestrian_t" for k in HISTORY_OFFSETS)
                  + tuple(f"stop_t-{k}" if k else "stop_t" for k in HISTORY_OFFSETS))
N_ROACH_CHANNELS = len(ROACH_CHANNELS)        # 15
CH_ROAD, CH_ROUTE, CH_LANE = 0, 1, 2
CH_VEHICLE = slice(3, 7)
CH_PEDESTRIAN = slice(7, 11)
CH_STOP = slice(11, 15)
LANE_SOLID_VALUE = 1.0
LANE_BROKEN_VALUE = 120.0 / 255.0
TL_VALUES = (80.0 / 255.0, 170.0 / 255.0, 1.0)   # green, yellow, red


# ---------------------------------------------------------------------------------------------
# exact scanline rasterisation (pixel space)

def _apply(affine: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ affine[:, :2].T + affine[:, 2]


def _polygon_table(polys) -> tuple[np.ndarray, np.ndarray]:
    """Polygons -> their vertices (V, 2) float64 one after another, and where each polygon's
    run starts (P + 1,). `polys` is an (N,K,2) array or a list of such arrays and of single
    (K,2) polygons; polygons are numbered in that order."""
    if isinstance(polys, np.ndarray):
        polys = [polys]
    groups = [np.asarray(g, np.float64) for g in polys if len(g)]
    groups = [g[None] if g.ndim == 2 else g for g in groups]
    if not groups:
        return np.zeros((0, 2)), np.zeros(1, np.int64)
    sizes = np.concatenate([np.full(g.shape[0], g.shape[1], np.int64) for g in groups])
    starts = np.zeros(len(sizes) + 1, np.int64)
    np.cumsum(sizes, out=starts[1:])
    verts = groups[0].reshape(-1, 2) if len(groups) == 1 else np.concatenate(
        [g.reshape(-1, 2) for g in groups])
    return verts, starts


@njit(cache=True)
def _scanline_fill(out, verts, starts, layer, value):
    """Even-odd scanline fill of each polygon at pixel centres into ``out[layer[p]]`` (out is
    (L, H, W)). A pixel (column c, row r) is inside when its centre is, with half-open ties
    (x0 <= c < x1, y0 <= r < y1): areas are preserved and a shared edge belongs to one side.
    Edge k of a polygon runs from its vertex k to vertex k+1 (the last one back to the first);
    it crosses row r when ceil(min y) <= r < ceil(max y), at x = x_a + (r - y_a)(x_b - x_a) /
    (y_b - y_a); the crossings of a row, sorted, pair up into spans [ceil(x0), ceil(x1) - 1]."""
    h, w = out.shape[1], out.shape[2]
    xs = np.empty(verts.shape[0])
    for p in range(len(starts) - 1):
        v0, v1 = starts[p], starts[p + 1]
        lo, hi = h, 0
        for k in range(v0, v1):
            ya, yb = verts[k, 1], verts[v0 + (k + 1 - v0) % (v1 - v0), 1]
            lo = min(lo, int(min(max(math.ceil(min(ya, yb)), 0.0), h)))
            hi = max(hi, int(min(max(math.ceil(max(ya, yb)), 0.0), h)))
        img = out[layer[p]]
        for r in range(lo, hi):
            n = 0
            for k in range(v0, v1):
                j = v0 + (k + 1 - v0) % (v1 - v0)
                ya, yb = verts[k, 1], verts[j, 1]
                if math.ceil(min(ya, yb)) <= r < math.ceil(max(ya, yb)):
                    x = verts[k, 0] + (r - ya) * (verts[j, 0] - verts[k, 0]) / (yb - ya)
                    i = n  # insertion sort: a row crosses a handful of edges
                    while i > 0 and xs[i - 1] > x:
                        xs[i] = xs[i - 1]
                        i -= 1
                    xs[i] = x
                    n += 1
            for i in range(0, n - 1, 2):
                c0 = int(math.ceil(xs[i]))
                c1 = int(math.ceil(xs[i + 1])) - 1
                if c0 <= c1 and c1 >= 0 and c0 < w:
                    img[r, max(c0, 0):min(c1, w - 1) + 1] = value


def fill_polygons(img: np.ndarray, polys, value=1) -> None:
    """Fill polygons (pixel coordinates) into a 2-D image by the exact pixel-centre rule
    (each polygon even-odd on its own; polygons are OR-ed, unlike one cv2.fillPoly call)."""
    verts, starts = _polygon_table(polys)
    if len(verts):
        _scanline_fill(img[None], verts, starts, np.zeros(len(starts) - 1, np.int64), value)


def _box_corners_px(affine, xy, yaw, half_l, half_w) -> np.ndarray:
    return _apply(affine, box_corners(xy, yaw, 2 * np.asarray(half_l), 2 * np.asarray(half_w)))


@njit(cache=True)
def _boxes_in_reach(xy, yaw, half, ego_x, ego_y, reach_m):
    """World corners (N, 4, 2) of the boxes (centre, yaw, half extents) whose centre is within
    reach_m plus their half diagonal of the ego: those that can reach the BEV square."""
    near = [0 for _ in range(0)]   # an empty list of ints (numba types it from this)
    for k in range(len(xy)):
        dx, dy = xy[k, 0] - ego_x, xy[k, 1] - ego_y
        r = reach_m + math.sqrt(half[k, 0] * half[k, 0] + half[k, 1] * half[k, 1])
        if dx * dx + dy * dy <= r * r:
            near.append(k)
    i = np.array(near, np.int64)
    out = np.empty((len(i), 4, 2))
    box_corners_into(out, xy[i], yaw[i], 2 * half[i, 0], 2 * half[i, 1])
    return out


def _strip_px(points: np.ndarray, half_w: float) -> np.ndarray | None:
    """Band polygon of a pixel-space polyline, half-width `half_w` px (vertex normals averaged
    over the neighbouring segments). None when the polyline has no length."""
    band = _band(np.asarray(points, np.float64).reshape(-1, 2), float(half_w))
    return band if len(band) else None


@njit(cache=True)
def _zones_drawn(light_xy, zone_light, zone_centre, zone_reach, states, ego_x, ego_y,
                 light_range2, reach_m):
    """Stop zones whose light is within sqrt(light_range2) of the ego and in a valid state
    (0-2), and which reach within reach_m of the ego; and their lights' states."""
    z, state = [0 for _ in range(0)], [0 for _ in range(0)]   # empty, typed by numba
    for i in range(len(zone_light)):
        li = zone_light[i]
        dx, dy = light_xy[li, 0] - ego_x, light_xy[li, 1] - ego_y
        if not dx * dx + dy * dy <= light_range2:
            continue
        dx, dy = zone_centre[i, 0] - ego_x, zone_centre[i, 1] - ego_y
        if dx * dx + dy * dy <= (reach_m + zone_reach[i]) ** 2 and 0 <= states[li] <= 2:
            z.append(i)
            state.append(states[li])
    return np.array(z, np.int64), np.array(state, np.int64)


@njit(cache=True)
def _band(p, half_w):
    """`_strip_px`'s polygon: repeated points dropped, then each point moved half_w to both
    sides along its normal, the normal of the central difference (one-sided at the ends);
    left side forwards, right side backwards. Empty when fewer than two points remain."""
    keep = np.ones(len(p), np.bool_)
    for k in range(1, len(p)):
        dx, dy = p[k, 0] - p[k - 1, 0], p[k, 1] - p[k - 1, 1]
        keep[k] = math.sqrt(dx * dx + dy * dy) > 1e-6
    p = p[keep]
    n = len(p)
    if n < 2:
        return np.zeros((0, 2))
    out = np.empty((2 * n, 2))
    for k in range(n):
        a, b = max(k - 1, 0), min(k + 1, n - 1)
        dx, dy = p[b, 0] - p[a, 0], p[b, 1] - p[a, 1]
        if 0 < k < n - 1:
            dx, dy = dx / 2.0, dy / 2.0
        norm = math.sqrt(dx * dx + dy * dy) + 1e-12
        nx, ny = -(dy / norm), dx / norm
        out[k, 0], out[k, 1] = p[k, 0] + nx * half_w, p[k, 1] + ny * half_w
        out[2 * n - 1 - k, 0] = p[k, 0] - nx * half_w
        out[2 * n - 1 - k, 1] = p[k, 1] - ny * half_w
    return out


def _cut_polyline(points: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of a polyline between arc lengths s0 and s1 (interpolated end points)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s0, s1 = max(s0, 0.0), min(s1, s[-1])
    inner = points[(s > s0) & (s < s1)]
    a = np.array([np.interp(s0, s, points[:, 0]), np.interp(s0, s, points[:, 1])])
    b = np.array([np.interp(s1, s, points[:, 0]), np.interp(s1, s, points[:, 1])])
    return np.concatenate([a[None], inner, b[None]])


def _marking_pieces(marking) -> list[np.ndarray]:
    """World polylines of a marking's paint: dashes for broken markings, else the whole line."""
    pts = np.asarray(marking.points, np.float64)
    if len(pts) < 2:
        return []
    total = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    if marking.kind == "broken":
        starts = np.arange(0.0, total, DASH_M + GAP_M)
        return [_cut_polyline(pts, a, min(a + DASH_M, total)) for a in starts
                if min(a + DASH_M, total) - a > 1e-3]
    return [pts]


# ---------------------------------------------------------------------------------------------
# static layers

class _StaticRaster:
    """The town's static layers pre-rasterised once at `oversample` x the BEV resolution into one
    bit-packed uint8 image (bits: 1 road, 2 lane, 4 lane_broken), north up; each frame samples it
    at the BEV pixel centres with one nearest-neighbour `cv2.warpAffine`."""

    def __init__(self, town, grid: BevGrid, oversample: int = 2, margin_m: float = 5.0):
        ppm = grid.px_per_m
        k = ppm * oversample
        lo = np.asarray(town.bounds[0], float) - margin_m
        hi = np.asarray(town.bounds[1], float) + margin_m
        w, h = int(math.ceil((hi[0] - lo[0]) * k)), int(math.ceil((hi[1] - lo[1]) * k))
        # world -> source pixels, integer coordinates at pixel centres
        self.src_affine = np.array([[k, 0.0, -lo[0] * k - 0.5], [0.0, -k, hi[1] * k - 0.5]])
        road = np.zeros((h, w), np.uint8)
        fill_polygons(road, [_apply(self.src_affine, np.asarray(q, float))
                             for q in town.road_polygons])
        lane, broken = [], []
        for m in town.markings:
            half = 0.5 * max(MARKING_WIDTH_M.get(m.kind, 0.15), 1.0 / ppm) * k
            for piece in _marking_pieces(m):
                strip = _strip_px(_apply(self.src_affine, piece), half)
                if strip is not None:
                    (broken if m.kind == "broken" else lane).append(strip)
        lane_img = np.zeros((h, w), np.uint8)
        broken_img = np.zeros((h, w), np.uint8)
        fill_polygons(lane_img, lane)
        fill_polygons(broken_img, broken)
        lane_img |= broken_img
        self.packed = road | (lane_img << 1) | (broken_img << 2)
        self.size = grid.size_px
        self._src3 = np.vstack([self.src_affine, [0.0, 0.0, 1.0]])

    @property
    def nbytes(self) -> int:
        return self.packed.nbytes

    def draw(self, out: np.ndarray, affine: np.ndarray) -> None:
        """Write road, lane, lane_broken (out[0], out[2], out[3]) for the BEV affine."""
        inv = cv2.invertAffineTransform(affine)                 # BEV px -> world
        m = self._src3[:2, :2] @ inv
        m[:, 2] += self.src_affine[:, 2]                        # BEV px -> source px
        s = cv2.warpAffine(self.packed, m, (self.size, self.size),
                           flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        _unpack_static(s, out)


@njit(cache=True)
def _unpack_static(packed, out):
    """Bits 0, 1, 2 of the warped static raster into road, lane, lane_broken (out[0, 2, 3])."""
    for i in range(packed.shape[0]):
        for j in range(packed.shape[1]):
            b = packed[i, j]
            out[0, i, j] = b & 1
            out[2, i, j] = (b >> 1) & 1
            out[3, i, j] = b >> 2


# ---------------------------------------------------------------------------------------------
# the renderer

class BevRenderer:
    """Privileged BEV layers of a town at one resolution (see the module docstring).

    >>> r = BevRenderer(get_town("Town01"), BevGrid(192, 5.0)); layers = r.layers(snapshot)
    """

    def __init__(self, town, grid: BevGrid, light_range_m: float = LIGHT_RANGE_M):
        self.town = town
        self.grid = grid
        self.size = grid.size_px
        self.ppm = grid.px_per_m
        self.light_range_m = float(light_range_m)
        self._static = _StaticRaster(town, grid)
        self._zones = np.asarray(town.stop_zones, float).reshape(-1, 4, 2)
        self._zone_light = np.asarray(town.stop_zone_light, int).reshape(-1)
        self._zone_centre = self._zones.mean(1)
        self._zone_reach = np.linalg.norm(self._zones - self._zone_centre[:, None], axis=-1).max(
            1, initial=0.0) if len(self._zones) else np.zeros(0)
        self._light_xy = town.stop_line_mid
        # radius of a disc around the ego that holds the whole BEV square (to cull actors)
        u0, v0 = grid.origin_uv
        n = grid.size_px
        corners = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
        self._reach_m = float(np.linalg.norm(corners - [u0, v0], axis=1).max() / self.ppm)

    def affine(self, snap: Snapshot) -> np.ndarray:
        """2x3 world metres -> BEV pixels for this snapshot's ego pose."""
        return self.grid.world_to_px_affine(np.asarray(snap.ego_xy, float), float(snap.ego_yaw))

    def route_polyline(self, route_xy) -> np.ndarray:
        """The part of the dense route drawn: its first `ROUTE_LENGTH_M` metres (world)."""
        r = np.asarray(route_xy, float).reshape(-1, 2)
        if len(r) >= 2:
            seg = np.sqrt(((r[1:] - r[:-1]) ** 2).sum(-1))
            if seg.sum() > ROUTE_LENGTH_M:
                r = _cut_polyline(r, 0.0, ROUTE_LENGTH_M)
        return r

    def active_zones(self, snap: Snapshot) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the stop zones drawn this frame and their states: zones of lights within
        range, in a valid state, that can reach the BEV square."""
        if len(self._zones) == 0 or len(self._light_xy) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        states = np.asarray(snap.light_state, np.int64).reshape(-1)
        if len(states) != len(self._light_xy):
            raise ValueError(f"snapshot has {len(states)} light states, the town has "
                             f"{len(self._light_xy)} lights")
        ego = np.asarray(snap.ego_xy, float)
        return _zones_drawn(self._light_xy, self._zone_light, self._zone_centre,
                            self._zone_reach, states, float(ego[0]), float(ego[1]),
                            self.light_range_m ** 2, self._reach_m)

    def shapes(self, snap: Snapshot, affine: np.ndarray | None = None):
        """The dynamic shapes of a frame in BEV pixels: a list of (polygons (N,K,2), layer
        index per polygon (N,)). Boxes and stop zones are culled to those that can reach the
        BEV square."""
        A = self.affine(snap) if affine is None else affine
        ego = np.asarray(snap.ego_xy, float)
        groups = []
        route = self.route_polyline(snap.route_xy)
        if len(route) >= 2:
            strip = _strip_px(_apply(A, route), 0.5 * ROUTE_WIDTH_M * self.ppm)
            if strip is not None:
                groups.append((strip[None], np.array([1])))
        for xy, yaw, half, li in (
                (snap.veh_xy, snap.veh_yaw, np.asarray(snap.veh_size, float).reshape(-1, 2) / 2,
                 4),
                (snap.ped_xy, snap.ped_yaw,
                 np.maximum(np.asarray(snap.ped_size, float).reshape(-1, 2) * (PED_SCALE / 2),
                            PED_MIN_HALF_M), 5)):
            xy = np.asarray(xy, float).reshape(-1, 2)
            if len(xy) == 0:
                continue
            q = _boxes_in_reach(xy, np.asarray(yaw, float).reshape(-1), half, float(ego[0]),
                                float(ego[1]), self._reach_m)
            if len(q):
                groups.append((_apply(A, q), np.full(len(q), li)))
        z, state = self.active_zones(snap)
        if len(z):
            groups.append((_apply(A, self._zones[z]), 6 + state))
        return groups

    def layers(self, snap: Snapshot) -> np.ndarray:
        """bool (9, H, W) in `BEV_LAYERS` order."""
        n = self.size
        out = np.zeros((N_LAYERS, n, n), np.uint8)
        A = self.affine(snap)
        self._static.draw(out, A)
        groups = self.shapes(snap, A)
        if groups:
            verts, starts = _polygon_table([g for g, _ in groups])
            _scanline_fill(out, verts, starts, np.concatenate([li for _, li in groups]), 1)
        return out.view(bool)

    __call__ = layers


# ---------------------------------------------------------------------------------------------
# the ROACH stack and history

def history_indices(t: int, available: int | None = None) -> list[int]:
    """Frame indices for the stack at frame t: t-15, t-10, t-5, t (oldest first), each clamped
    to the oldest available frame. `available` is how many frames up to and including t exist
    (default t + 1: frames 0..t of the episode), so at an episode's start the oldest repeats."""
    t = int(t)
    avail = t + 1 if available is None else int(available)
    if avail < 1:
        raise ValueError("at least the current frame must be available")
    lo = t - avail + 1
    return [max(t - k, lo) for k in HISTORY_OFFSETS]


def roach_stack(history) -> np.ndarray:
    """Layers of frames t-15, t-10, t-5, t (oldest first; a list of four (9,H,W) arrays or an
    array (..., 4, 9, H, W)) -> float32 (..., 15, H, W), the ROACH observation. Road, route and
    lanes come from frame t; lane is 1.0 on solid and 120/255 on broken markings; stop zones are
    80/255 green, 170/255 yellow, 1.0 red (the brightest where zones overlap)."""
    h = np.asarray(history) if not isinstance(history, (list, tuple)) else np.stack(history)
    if h.shape[-4:-2] != (len(HISTORY_OFFSETS), N_LAYERS):
        raise ValueError(f"expected (..., 4, {N_LAYERS}, H, W) layers, got {h.shape}")
    h = h.astype(bool, copy=False)
    cur = h[..., -1, :, :, :]
    out = np.empty(h.shape[:-4] + (N_ROACH_CHANNELS,) + h.shape[-2:], np.float32)
    out[..., CH_ROAD, :, :] = cur[..., 0, :, :]
    out[..., CH_ROUTE, :, :] = cur[..., 1, :, :]
    lane = cur[..., 2, :, :].astype(np.float32)
    lane[cur[..., 3, :, :]] = LANE_BROKEN_VALUE
    out[..., CH_LANE, :, :] = lane
    out[..., CH_VEHICLE, :, :] = h[..., :, 4, :, :]
    out[..., CH_PEDESTRIAN, :, :] = h[..., :, 5, :, :]
    stop = h[..., :, 8, :, :] * np.float32(TL_VALUES[2])
    np.maximum(stop, h[..., :, 7, :, :] * np.float32(TL_VALUES[1]), out=stop)
    np.maximum(stop, h[..., :, 6, :, :] * np.float32(TL_VALUES[0]), out=stop)
    out[..., CH_STOP, :, :] = stop
    return out


def stack_value_u8(v: float) -> int:
    """A stack value as an observation stores it: uint8(float32(v) * 255 + 0.5), computed in
    float32 like the float path (`RoachEnv` before issue 7), so both give the same bytes."""
    return int((np.array([v], np.float32) * 255.0 + 0.5).astype(np.uint8)[0])


_U8_ON = stack_value_u8(1.0)
_U8_BROKEN = stack_value_u8(LANE_BROKEN_VALUE)
_U8_TL = tuple(stack_value_u8(v) for v in TL_VALUES)


def frame_planes_u8(layers: np.ndarray) -> np.ndarray:
    """One frame's share of the uint8 ROACH stack, (6, H, W): road, route, lane (solid 255,
    broken 120), vehicle, pedestrian, stop zones (80 / 170 / 255, the brightest on overlaps)."""
    lay = np.ascontiguousarray(np.asarray(layers).astype(bool, copy=False))
    return _frame_planes(lay.view(np.uint8))   # the kernel reshapes: C order needed


@njit(cache=True)
def _frame_planes(lay):
    """`frame_planes_u8` of 0/1 layers; plane by plane over flat pixels, which LLVM vectorises.
    Stop zones: max(red, yellow, green) of the float path; the uint8 map is monotone, so it
    commutes."""
    n = lay.shape[1] * lay.shape[2]
    f = lay.reshape(lay.shape[0], n)
    out = np.empty((6, n), np.uint8)
    _scaled(f[0], out[0], _U8_ON)                              # road
    _scaled(f[1], out[1], _U8_ON)                              # route
    _scaled(f[4], out[3], _U8_ON)                              # vehicle
    _scaled(f[5], out[4], _U8_ON)                              # pedestrian
    lane, solid, broken = out[2], f[2], f[3]
    for j in range(n):
        lane[j] = _U8_BROKEN if broken[j] else solid[j] * _U8_ON
    stop, green, yellow, red = out[5], f[6], f[7], f[8]
    for j in range(n):
        a, b, c = red[j] * _U8_TL[2], yellow[j] * _U8_TL[1], green[j] * _U8_TL[0]
        a = a if a > b else b
        stop[j] = a if a > c else c
    return out.reshape((6,) + lay.shape[1:])


@njit(cache=True)
def _scaled(src, dst, value):
    for j in range(len(src)):
        dst[j] = src[j] * value


class LayerHistory:
    """Online history for a running episode: push each frame's layers, get the ROACH stack."""

    def __init__(self):
        # [layers, uint8 planes or None]; planes are made once per frame, when first needed
        self._frames: deque = deque(maxlen=HISTORY_OFFSETS[0] + 1)

    def reset(self):
        self._frames.clear()

    def push(self, layers: np.ndarray) -> None:
        self._frames.append([layers, None])

    def __len__(self):
        return len(self._frames)

    def _indices(self) -> list[int]:
        n = len(self._frames)
        if n == 0:
            raise ValueError("no frames pushed")
        return history_indices(n - 1, n)

    def stack(self) -> np.ndarray:
        return roach_stack([self._frames[i][0] for i in self._indices()])

    def stack_u8(self) -> np.ndarray:
        """The stack as the env's observation stores it: uint8 (15, H, W), byte for byte
        ``(stack() * 255.0 + 0.5).astype(np.uint8)``, from per-frame planes made once (each
        frame serves four stacks) instead of a float32 stack per step."""
        planes = []
        for i in self._indices():
            f = self._frames[i]
            if f[1] is None:
                f[1] = frame_planes_u8(f[0])
            planes.append(f[1])
        cur = planes[-1]
        out = np.empty((N_ROACH_CHANNELS,) + cur.shape[1:], np.uint8)
        out[:3] = cur[:3]
        # channels 3-14 as (vehicle, pedestrian, stop) x 4 frames: one copy per frame
        per_frame = out[CH_VEHICLE.start:].reshape((3, len(HISTORY_OFFSETS)) + cur.shape[1:])
        for k, p in enumerate(planes):
            per_frame[:, k] = p[3:]
        return out


# ---------------------------------------------------------------------------------------------
# pictures for people

LAYER_BGR = {  # ROACH's visualisation palette (tango), BGR
    "road": (54, 52, 46), "route": (133, 138, 136), "lane": (255, 0, 255),
    "lane_broken": (255, 140, 255), "vehicle": (255, 0, 0), "pedestrian": (255, 255, 0),
    "tl_green": (0, 255, 0), "tl_yellow": (0, 255, 255), "tl_red": (0, 0, 255),
}
EGO_BGR = (255, 255, 255)
_DRAW_ORDER = ("road", "route", "lane", "lane_broken", "tl_green", "tl_yellow", "tl_red",
               "vehicle", "pedestrian")


def colourise(layers: np.ndarray, grid: BevGrid | None = None, ego_size=None) -> np.ndarray:
    """Layers (9,H,W) -> BGR uint8 (H,W,3), later layers over earlier ones like ROACH. With a
    grid and the ego's (length, width) the ego box is drawn in white (for people only: the
    layers never contain the ego)."""
    layers = np.asarray(layers).astype(bool, copy=False)
    img = np.zeros(layers.shape[1:] + (3,), np.uint8)
    for name in _DRAW_ORDER:
        img[layers[LAYER_INDEX[name]]] = LAYER_BGR[name]
    if grid is not None and ego_size is not None:
        q = _box_corners_px(grid.world_to_px_affine((0.0, 0.0), 0.0), np.zeros((1, 2)),
                            np.zeros(1), ego_size[0] / 2, ego_size[1] / 2)
        mask = np.zeros(img.shape[:2], np.uint8)
        fill_polygons(mask, q)
        img[mask > 0] = EGO_BGR
    return img


def stack_to_bgr(stack: np.ndarray) -> np.ndarray:
    """A ROACH stack (15,H,W) -> BGR picture (current frame in full colour, history faded)."""
    s = np.asarray(stack, np.float32)
    img = np.zeros(s.shape[1:] + (3,), np.float32)

    def put(mask_val, col):
        m = mask_val > 0
        img[m] = np.asarray(col, np.float32) * mask_val[m, None]

    put(s[CH_ROAD], LAYER_BGR["road"])
    put(s[CH_ROUTE], LAYER_BGR["route"])
    put((s[CH_LANE] > 0).astype(np.float32), LAYER_BGR["lane"])
    for k in range(4):
        f = 0.25 + 0.25 * k
        put(s[CH_STOP][k] * f, LAYER_BGR["tl_red"])
        put((s[CH_VEHICLE][k] > 0) * f, LAYER_BGR["vehicle"])
        put((s[CH_PEDESTRIAN][k] > 0) * f, LAYER_BGR["pedestrian"])
    return np.clip(img, 0, 255).astype(np.uint8)


def _label(img, text, org=(4, 14), scale=0.4):
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def labelled_layers(layers: np.ndarray, tile_px: int = 192, cols: int = 5, grid=None,
                    ego_size=None) -> np.ndarray:
    """A labelled picture: every layer as its own tile in its colour, then the composite."""
    layers = np.asarray(layers).astype(bool, copy=False)
    tiles = []
    for i, name in enumerate(BEV_LAYERS):
        t = np.full(layers.shape[1:] + (3,), 24, np.uint8)
        t[layers[i]] = LAYER_BGR[name]
        tiles.append((t, f"{i} {name}"))
    tiles.append((colourise(layers, grid, ego_size), "all"))
    rows = []
    for r in range(0, len(tiles), cols):
        row = []
        for t, text in tiles[r:r + cols]:
            t = cv2.resize(t, (tile_px, tile_px), interpolation=cv2.INTER_NEAREST)
            _label(t, text)
            cv2.rectangle(t, (0, 0), (tile_px - 1, tile_px - 1), (90, 90, 90), 1)
            row.append(t)
        while len(row) < cols:
            row.append(np.zeros((tile_px, tile_px, 3), np.uint8))
        rows.append(np.hstack(row))
    return np.vstack(rows)


def legend(width: int = 160, row_px: int = 18) -> np.ndarray:
    """Colour key of the layers (BGR)."""
    img = np.full((row_px * (N_LAYERS + 1) + 4, width, 3), 24, np.uint8)
    for i, name in enumerate(BEV_LAYERS + ("ego (pictures only)",)):
        y = 2 + i * row_px
        col = LAYER_BGR.get(name, EGO_BGR)
        cv2.rectangle(img, (4, y + 3), (4 + row_px - 6, y + row_px - 3), col, -1)
        _label(img, name, (row_px + 2, y + row_px - 5), 0.4)
    return img


labelled_legend = labelled_layers


# ---------------------------------------------------------------------------------------------
# benchmark (folded into tools/bench_sim.py by the lead; run tools/bench_bev.py)

def busy_scene(town, n_vehicles: int = 60, n_pedestrians: int = 100, seed: int = 0):
    """Actors placed at random on lanes and the walking graph, for benchmarks and pictures.
    Returns (veh dict of arrays, ped dict of arrays) for `scene_snapshot`."""
    rng = np.random.default_rng(seed)
    lanes = town.lanes
    n_l = len(lanes)
    lane = rng.integers(0, n_l, n_vehicles)
    s = rng.uniform(0, 1, n_vehicles) * lanes.length[lane]
    vxy, vyaw = lanes.position(lane, s)
    kinds = np.array([[4.5, 1.9], [5.2, 2.1], [8.0, 2.5], [1.8, 0.7]])
    vsize = kinds[rng.choice(4, n_vehicles, p=[0.65, 0.15, 0.1, 0.1])]
    wn = np.asarray(town.walk_nodes, float).reshape(-1, 2)
    if len(wn):
        e = np.asarray(town.walk_edges).reshape(-1, 2)
        k = rng.integers(0, len(e), n_pedestrians)
        f = rng.uniform(0, 1, n_pedestrians)[:, None]
        pxy = wn[e[k, 0]] * (1 - f) + wn[e[k, 1]] * f
    else:
        pxy = rng.uniform(town.bounds[0], town.bounds[1], (n_pedestrians, 2))
    veh = dict(xy=vxy, yaw=vyaw, size=vsize)
    ped = dict(xy=pxy, yaw=rng.uniform(-np.pi, np.pi, n_pedestrians),
               size=np.stack([rng.uniform(0.3, 0.5, n_pedestrians),
                              rng.uniform(0.4, 0.6, n_pedestrians)], -1))
    return veh, ped


def route_along(town, lane: int, s: float, length_m: float = 100.0, seed: int = 0) -> np.ndarray:
    """A dense route (1 m spacing) from (lane, s) along random successors."""
    rng = np.random.default_rng(seed)
    lanes = town.lanes
    pts, lane, s = [], int(lane), float(s)
    while len(pts) < int(length_m) + 1:
        if s > lanes.length[lane]:
            nxt = town.successors[lane]
            if not nxt:
                break
            s -= lanes.length[lane]
            lane = int(nxt[rng.integers(len(nxt))])
            continue
        p, _ = lanes.position(np.array([lane]), np.array([s]))
        pts.append(p[0])
        s += 1.0
    return np.asarray(pts).reshape(-1, 2)


def scene_snapshot(town, ego_lane: int, ego_s: float, veh: dict, ped: dict, t: float = 0.0,
                   light_state=None, seed: int = 0) -> Snapshot:
    """A Snapshot with the ego on (lane, s) and the given actors (those within 3 m of the ego
    removed, as the simulator never overlaps them)."""
    exy, eyaw = town.lanes.position(np.array([ego_lane]), np.array([ego_s]))
    exy, eyaw = exy[0], float(eyaw[0])
    keep = np.linalg.norm(veh["xy"] - exy, axis=1) > 3.0
    nv, npd = int(keep.sum()), len(ped["xy"])
    if light_state is None:
        light_state = np.random.default_rng(seed).integers(0, 3, len(town.lights))
    return Snapshot(
        t=t, ego_xy=exy, ego_yaw=eyaw, ego_speed=5.0, ego_size=np.array([4.6, 2.0]),
        veh_xy=veh["xy"][keep], veh_yaw=veh["yaw"][keep], veh_size=veh["size"][keep],
        veh_height=np.full(nv, 1.5), veh_colour=np.full((nv, 3), 128, np.uint8),
        veh_kind=np.zeros(nv, np.int64), veh_speed=np.zeros(nv), veh_braking=np.zeros(nv, bool),
        ped_xy=ped["xy"], ped_yaw=ped["yaw"], ped_size=ped["size"], ped_height=np.full(npd, 1.7),
        ped_colour=np.full((npd, 2, 3), 100, np.uint8),
        light_state=np.asarray(light_state, np.int64),
        route_xy=route_along(town, ego_lane, ego_s, 100.0, seed))


def bench_bev(n_frames: int = 200, town_name: str = "Town03",
              presets=(("paper", 192, 5.0), ("cpu", 96, 2.5), ("tiny", 48, 1.25)),
              seed: int = 0) -> dict:
    """Mean ms per `BevRenderer.layers` call on one core in a busy scene (60 vehicles,
    100 pedestrians) over `n_frames` ego poses along lanes: {"bev_ms": {preset: ms}}."""
    from bevkit.sim.layouts import get_town
    town = get_town(town_name)
    veh, ped = busy_scene(town, 60, 100, seed)
    rng = np.random.default_rng(seed + 1)
    lanes = rng.integers(0, len(town.lanes), n_frames)
    ss = rng.uniform(0, 1, n_frames) * town.lanes.length[lanes]
    snaps = [scene_snapshot(town, int(l), float(s), veh, ped, seed=i)
             for i, (l, s) in enumerate(zip(lanes, ss))]
    try:
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
    except Exception:  # pragma: no cover
        threads = None
    res, setup = {}, {}
    try:
        for name, size, ppm in presets:
            t0 = time.perf_counter()
            r = BevRenderer(town, BevGrid(size, ppm))
            setup[name] = round((time.perf_counter() - t0) * 1e3, 1)
            for s in snaps[:10]:
                r.layers(s)
            t0 = time.perf_counter()
            for s in snaps:
                r.layers(s)
            res[name] = round((time.perf_counter() - t0) * 1e3 / len(snaps), 4)
    finally:
        if threads is not None:
            cv2.setNumThreads(threads)
    return {"bev_ms": res, "bev_setup_ms": setup, "bev_town": town_name, "bev_frames": n_frames}


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(bench_bev()))
