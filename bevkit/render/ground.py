"""The ground of a town as top-down textures, for the camera renderer's perspective warp.

Built once per (town, resolution) and cached in the process:
- `levels`: a mip pyramid of the BGR albedo (asphalt, lane markings, stop lines, zebra
  crosswalks, sidewalks with curbs, grass terrain), level 0 at `px_per_m` (8 px/m by default),
  each next level half the resolution. Far image rows sample coarser levels so the ground does
  not alias.
- `road_mask`: 1 on asphalt (where rain makes the ground glossy), 2 px/m.
- `lamp_map`: the pools of light under street lamps, BGR, 1 px/m (added at night).
World (x east, y north) maps to texture pixels by `tex_from_world` (north up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from bevkit.sim.town import Town

ALBEDO = {  # BGR, what noon light shows
    "terrain": (72, 118, 96), "sidewalk": (158, 162, 166), "curb": (185, 188, 190),
    "road": (78, 76, 74), "white": (232, 234, 236), "yellow": (50, 190, 225),
    "crosswalk": (225, 228, 230), "stop_line": (238, 240, 240), "island": (80, 128, 100),
}
MARGIN_M = 60.0
N_LEVELS = 4
_CACHE: dict = {}


def _noise(rng, shape, cell, amp):
    """Smooth multiplicative noise field around 1 (+-amp)."""
    h, w = shape
    small = rng.standard_normal((max(2, h // cell + 2), max(2, w // cell + 2))).astype(np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return 1.0 + amp * np.clip(big, -2.5, 2.5) / 2.5


def _polyline_offset(pts: np.ndarray, d: float) -> np.ndarray:
    t = np.gradient(pts, axis=0)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    t = t / np.maximum(n, 1e-9)
    return pts + d * np.stack([-t[:, 1], t[:, 0]], -1)


def _dashes(pts: np.ndarray, on: float, off: float):
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < 1e-6:
        return []
    out = []
    start = 0.0
    while start < s[-1]:
        end = min(start + on, s[-1])
        ss = np.concatenate([[start], s[(s > start) & (s < end)], [end]])
        xs = np.interp(ss, s, pts[:, 0])
        ys = np.interp(ss, s, pts[:, 1])
        out.append(np.stack([xs, ys], -1))
        start += on + off
    return out


@dataclass
class GroundTexture:
    town_name: str
    px_per_m: float
    origin: np.ndarray            # world (x_min, y_max) of texture pixel (0, 0)'s corner
    levels: list                  # BGR uint8 pyramid
    road_mask: np.ndarray         # uint8 0/1 at mask_ppm
    mask_ppm: float
    lamp_map: np.ndarray          # BGR uint8 at lamp_ppm
    lamp_ppm: float
    border_bgr: tuple

    def tex_from_world(self, ppm: float) -> np.ndarray:
        """3x3 affine (homogeneous) world metres -> texture pixel (centres at integers)."""
        x0, y1 = self.origin
        return np.array([[ppm, 0.0, -x0 * ppm - 0.5], [0.0, -ppm, y1 * ppm - 0.5],
                         [0.0, 0.0, 1.0]])


def ground_texture(town: Town, px_per_m: float = 8.0, seed: int = 0) -> GroundTexture:
    key = (town.name, float(px_per_m), int(seed))
    if key not in _CACHE:
        if len(_CACHE) >= 3:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = _build(town, px_per_m, seed)
    return _CACHE[key]


def _build(town: Town, ppm: float, seed: int) -> GroundTexture:
    rng = np.random.default_rng([seed, sum(map(ord, town.name))])
    lo = town.bounds[0] - MARGIN_M
    hi = town.bounds[1] + MARGIN_M
    w = int(math.ceil((hi[0] - lo[0]) * ppm))
    h = int(math.ceil((hi[1] - lo[1]) * ppm))
    if max(w, h) > 32000:
        raise ValueError(f"{town.name} texture {w}x{h} px too large; lower px_per_m")
    origin = np.array([lo[0], hi[1]])
    shift = 3
    sc = float(1 << shift)

    def px(poly, k=ppm):
        p = np.asarray(poly, np.float64)
        q = np.stack([(p[:, 0] - origin[0]) * k, (origin[1] - p[:, 1]) * k], -1)
        return np.round(q * sc).astype(np.int32)

    # material ids: 0 terrain, 1 sidewalk, 2 road; painted after
    mat = np.zeros((h, w), np.uint8)
    for poly in town.sidewalk_polygons:
        cv2.fillPoly(mat, [px(poly)], 1, cv2.LINE_8, shift)
    for poly in town.road_polygons:
        cv2.fillPoly(mat, [px(poly)], 2, cv2.LINE_8, shift)
    img = np.empty((h, w, 3), np.float32)
    for m, name in enumerate(("terrain", "sidewalk", "road")):
        img[mat == m] = ALBEDO[name]
    # curbs: the sidewalk's boundary next to the road
    road = (mat == 2).astype(np.uint8)
    side = (mat == 1).astype(np.uint8)
    k = max(1, int(round(0.25 * ppm)))
    curb = cv2.dilate(road, np.ones((2 * k + 1, 2 * k + 1), np.uint8)) & side
    img[curb.astype(bool)] = ALBEDO["curb"]
    # texture noise: grass blotches, asphalt grain, paving
    grain = _noise(rng, (h, w), max(2, int(ppm * 0.7)), 0.07)
    blotch = _noise(rng, (h, w), max(4, int(ppm * 6)), 0.18)
    f = np.where(mat == 0, grain * blotch, np.where(mat == 2, grain * (0.5 + 0.5 * blotch), grain))
    img *= f[..., None]
    img = np.clip(img, 0, 255).astype(np.uint8)
    del f, grain, blotch
    # paving joints on sidewalks (a light grid of darker lines every 1.5 m)
    # (cheap alternative to per-slab polygons: darker rows/cols through sidewalk pixels)
    step = max(2, int(round(1.5 * ppm)))
    lines = np.zeros((h, w), bool)
    lines[::step, :] = True
    lines[:, ::step] = True
    joint = lines & side.astype(bool) & ~curb.astype(bool)
    img[joint] = (img[joint] * 0.82).astype(np.uint8)
    del lines, joint

    lw = 0.15  # marking width [m]

    def line(pts, col, width_m):
        t = max(1, int(round(width_m * ppm)))
        cv2.polylines(img, [px(pts)], False, col, t, cv2.LINE_AA, shift)

    for cw in town.crosswalks:
        cw = np.asarray(cw, float)
        p0, p1, p3 = cw[0], cw[1], cw[3]
        ea, eb = p1 - p0, p3 - p0
        n = max(1, int(np.linalg.norm(ea) / 1.0))
        for i in range(n):
            a0, a1 = (i + 0.2) / n, (i + 0.7) / n
            q = np.stack([p0 + ea * a0, p0 + ea * a1, p0 + ea * a1 + eb, p0 + ea * a0 + eb])
            cv2.fillConvexPoly(img, px(q), ALBEDO["crosswalk"], cv2.LINE_AA, shift)
    for m in town.markings:
        pts = np.asarray(m.points, float)
        if len(pts) < 2:
            continue
        col = ALBEDO[m.colour]
        if m.kind == "broken":
            for d in _dashes(pts, 3.0, 5.0):
                if len(d) >= 2:
                    line(d, col, lw)
        elif m.kind == "double":
            line(_polyline_offset(pts, 0.15), col, lw)
            line(_polyline_offset(pts, -0.15), col, lw)
        else:
            line(pts, col, lw)
    for sl in town.stop_lines:
        line(np.asarray(sl, float), ALBEDO["stop_line"], 0.45)

    levels = [img]
    for _ in range(N_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1]))

    mppm = 2.0
    mh, mw = int(math.ceil(h * mppm / ppm)), int(math.ceil(w * mppm / ppm))
    road_mask = cv2.resize(road, (mw, mh), interpolation=cv2.INTER_NEAREST)

    # lamp pools: street-light posts are the tall thin props
    lppm = 1.0
    lh, lw_ = int(math.ceil(h * lppm / ppm)), int(math.ceil(w * lppm / ppm))
    lamp = np.zeros((lh, lw_), np.float32)
    posts = town.props[(town.props[:, 5] >= 4.5) & (town.props[:, 2] < 0.5)] \
        if len(town.props) else np.zeros((0, 6))
    if len(posts):
        q = np.stack([(posts[:, 0] - origin[0]) * lppm, (origin[1] - posts[:, 1]) * lppm], -1)
        q = np.round(q).astype(int)
        ok = (q[:, 0] >= 0) & (q[:, 0] < lw_) & (q[:, 1] >= 0) & (q[:, 1] < lh)
        lamp[q[ok, 1], q[ok, 0]] = 1.0
        sig = 5.0 * lppm
        lamp = cv2.GaussianBlur(lamp, (0, 0), sig) * (2 * math.pi * sig * sig)
    lamp = np.clip(lamp, 0, 1.2) / 1.2
    lamp_bgr = np.clip(lamp[..., None] * np.array([120, 190, 255.0]), 0, 255).astype(np.uint8)
    border = tuple(int(c) for c in ALBEDO["terrain"])
    return GroundTexture(town.name, float(ppm), origin, levels, road_mask, mppm, lamp_bgr, lppm,
                         border)
