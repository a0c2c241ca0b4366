"""A town: a highway-env RoadNetwork plus everything bevkit draws and reasons about.

`build_town(layout)` turns a `Layout` (nodes and roads, see layouts.py) into a `Town`:
- lanes of every road and junction connector, as highway-env lanes in a `RoadNetwork`, plus a flat
  `LaneTable` sampling every lane every 0.5 m (the fast path that traffic, BEV and localisation use);
- lane markings typed solid / broken / double with colours, stop lines, crosswalks, sidewalks,
  the drivable-area polygons, buildings and props;
- junctions with their connectors, the conflict sets between connectors, traffic lights grouped
  into phases, stop zones.
Lanes drive on the right. Within a road direction lane 0 is the innermost (next to the centre
line) and the last is at the curb.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from bevkit.geometry import GeoOrigin, wrap_angle, wrap_angle_scalar
from bevkit.sim import hwenv
from bevkit.sim.hwenv import LineType

LANE_WIDTH = 3.5
SIDEWALK_WIDTH = 2.5
CROSSWALK_WIDTH = 3.0
SAMPLE_DS = 0.5          # lane sampling step of the fast path [m]
STOP_SETBACK = 3.0       # stop line before the mouth of a junction [m]
NEAR_POLE_PAST_LINE_M = 1.5   # a near-side light's pole stands this far past its stop line
NEAR_HOUSING_TOE_DEG = 30.0   # ... and its lamps turn this far from the approach's axis, towards
                              # its lane, so a car standing at the line still sees them face on
POLE_CLEARANCE_M = 1.0   # a light pole stands at least this far from any building [m]
INDEX_CELL = 8.0         # spatial-index cell [m]

GREEN, YELLOW, RED = 0, 1, 2


@dataclass
class Node:
    name: str
    xy: tuple[float, float]
    kind: str = "signal"     # "signal", "yield", "roundabout"; degree-2 nodes become bends


@dataclass
class Road:
    a: str
    b: str
    lanes: int = 1           # per direction
    bulge: float = 0.0       # sagitta of a curved road [m], positive bulges left of a->b


@dataclass
class Layout:
    name: str
    seed: int
    light_style: str          # "near" (European, Town01-02) or "far" (US, Town03-06)
    nodes: list[Node]
    roads: list[Road]
    geo: tuple[float, float, float]
    vehicles: tuple[int, int, int]     # training range lo, hi; evaluation value
    pedestrians: tuple[int, int, int]
    roundabout_radius: float = 16.0
    green_s: float = 12.0
    speed_limit: float = 8.3


@dataclass
class Marking:
    points: np.ndarray        # (K, 2) polyline
    kind: str                 # "solid", "broken", "double"
    colour: str               # "white", "yellow"


@dataclass
class Light:
    junction: int
    group: int
    approach_lanes: list[int]
    stop_line: np.ndarray     # (2, 2) segment across the approach
    heading: float            # travel heading of the approach
    pole_xy: np.ndarray
    housing_yaw: float        # the lamps face this way (towards the approach)


@dataclass
class Junction:
    centre: np.ndarray
    radius: float
    signalised: bool
    roundabout: bool
    connectors: list[int] = field(default_factory=list)
    lights: list[int] = field(default_factory=list)
    offset_s: float = 0.0
    groups: int = 0


class LaneTable:
    """Every lane sampled every SAMPLE_DS metres, flat arrays: the vectorised fast path.

    `pts[offsets[i]:offsets[i+1]]` are lane i's centreline samples at arc lengths `s`.
    """

    def __init__(self, lanes: list, index: list[tuple[str, str, int]]):
        self.lanes = lanes
        self.index = index
        self.id_of = {ix: i for i, ix in enumerate(index)}
        pts, hdg, ss, offs = [], [], [], [0]
        for lane in lanes:
            n = max(2, int(math.ceil(lane.length / SAMPLE_DS)) + 1)
            s = np.linspace(0.0, lane.length, n)
            pts.append(np.array([lane.position(x, 0.0) for x in s]))
            hdg.append(np.array([lane.heading_at(x) for x in s]))
            ss.append(s)
            offs.append(offs[-1] + n)
        self.pts = np.concatenate(pts)
        self.heading = np.concatenate(hdg)
        self.s = np.concatenate(ss)
        self.offsets = np.asarray(offs)
        self.lane_of_sample = np.repeat(np.arange(len(lanes)), np.diff(self.offsets))
        self.length = np.array([ln.length for ln in lanes])
        self.width = np.array([ln.width_at(0) for ln in lanes])
        self.speed_limit = np.array([ln.speed_limit for ln in lanes])
        self.step = self.length / (np.diff(self.offsets) - 1)
        self._last_seg = np.diff(self.offsets) - 2     # index of each lane's last segment
        self._build_index()

    def __len__(self):
        return len(self.lanes)

    def _build_index(self):
        cells = np.floor(self.pts / INDEX_CELL).astype(np.int64)
        self.cell_min = cells.min(0) - 1
        cells -= self.cell_min
        self.cell_shape = tuple(cells.max(0) + 2)
        key = cells[:, 0] * self.cell_shape[1] + cells[:, 1]
        order = np.argsort(key, kind="stable")
        self._cell_order = order
        self._cell_keys = key[order]
        n_cells = self.cell_shape[0] * self.cell_shape[1]
        self._cell_start = np.searchsorted(self._cell_keys, np.arange(n_cells + 1))

    def _candidates(self, xy, rings: int) -> np.ndarray:
        """Sample indices in the (2 rings + 1)^2 cells around xy (clipped to the grid), cell by
        cell in key order."""
        return _cell_samples(float(xy[0]), float(xy[1]), rings, self.cell_min[0],
                             self.cell_min[1], self.cell_shape[0], self.cell_shape[1],
                             self._cell_start, self._cell_order)

    def position(self, lane: np.ndarray, s: np.ndarray, lateral=0.0):
        """Vectorised lane.position(s, lateral) and heading_at(s) from the samples (1-D
        arrays; `lateral` a number or one per lane): interpolated between the two samples
        around s, which is clipped to the lane."""
        return _lane_poses(np.asarray(lane, np.int64).reshape(-1),
                           np.asarray(s, np.float64).reshape(-1),
                           np.atleast_1d(np.asarray(lateral, np.float64)), self.pts,
                           self.heading, self.offsets, self.step,
                           self._last_seg, self.length)

    def near(self, xy, radius: float):
        """Every lane passing within `radius` of a point: arrays (lane, s, lateral), in
        increasing lane order. Each lane is measured from its sample nearest to the point."""
        x, y = float(xy[0]), float(xy[1])
        cand = self._candidates((x, y), max(1, int(math.ceil(radius / INDEX_CELL))))
        return _near_lanes(x, y, float(radius), cand, self.pts, self.heading, self.s,
                           self.length, self.lane_of_sample)

    def localise(self, xy, heading: float | None = None, rings: int = 1):
        """Closest lane by highway-env's metric (|lateral| + distance past the ends + heading
        error), from the spatial index. Returns (lane, s, lateral, metric)."""
        x, y = float(xy[0]), float(xy[1])
        cand = self._candidates((x, y), rings)
        while cand.size == 0 and rings < 64:
            rings *= 2
            cand = self._candidates((x, y), rings)
        if cand.size == 0:  # far outside the town: every sample is a candidate
            cand = np.arange(len(self.pts))
        lane, s, lat, metric = _closest_lane(
            x, y, 0.0 if heading is None else float(heading), heading is not None, cand,
            self.pts, self.heading, self.s, self.length, self.lane_of_sample)
        return int(lane), float(s), float(lat), float(metric)


# ---------------------------------------------------------------------------------------------
# the spatial index's kernels (numba: these run several times per world step, on a few dozen
# samples, where numpy's per-call overhead costs more than the arithmetic)

@njit(cache=True)
def _lane_poses(lane, s, lateral, pts, heading, offsets, step, last_seg, length):
    p, h = np.empty((len(lane), 2)), np.empty(len(lane))
    for k in range(len(lane)):
        ln = lane[k]
        f = min(max(s[k], 0.0), length[ln]) / step[ln]
        i0 = min(int(f), last_seg[ln])
        w = f - i0
        j = offsets[ln] + i0
        h[k] = heading[j] + wrap_angle_scalar(heading[j + 1] - heading[j]) * w
        # the left normal (-sin h, cos h) times the lateral offset
        lat = lateral[min(k, len(lateral) - 1)]   # one offset for all, or one per lane
        p[k, 0] = pts[j, 0] * (1 - w) + pts[j + 1, 0] * w + lat * -math.sin(h[k])
        p[k, 1] = pts[j, 1] * (1 - w) + pts[j + 1, 1] * w + lat * math.cos(h[k])
    return p, h


@njit(cache=True)
def _cell_samples(x, y, rings, min_x, min_y, nx, ny, cell_start, cell_order):
    """Sample indices of the cells within `rings` cells of (x, y), clipped to the grid. The
    cells of one grid column have consecutive keys, so their samples are one run of
    `cell_order`: one slice per column."""
    cx = int(math.floor(x / INDEX_CELL)) - min_x
    cy = int(math.floor(y / INDEX_CELL)) - min_y
    x0, x1 = min(max(cx - rings, 0), nx - 1), max(min(cx + rings, nx - 1), 0)
    y0, y1 = min(max(cy - rings, 0), ny - 1), max(min(cy + rings, ny - 1), 0)
    n = 0
    for col in range(x0, x1 + 1):
        n += max(cell_start[col * ny + y1 + 1] - cell_start[col * ny + y0], 0)
    out = np.empty(n, np.int64)
    n = 0
    for col in range(x0, x1 + 1):
        for k in range(cell_start[col * ny + y0], cell_start[col * ny + y1 + 1]):
            out[n] = cell_order[k]
            n += 1
    return out


@njit(cache=True)
def _nearest_per_lane(x, y, cand, pts, lane_of_sample, n_lanes):
    """For each lane among the candidate samples, the position in `cand` of its sample nearest
    to (x, y) (the first one on ties), in increasing lane order; and every candidate's
    distance."""
    dist = np.empty(len(cand))
    best = np.full(n_lanes, -1)
    seen = np.empty(len(cand), np.int64)   # the lanes met, kept sorted (a handful)
    n = 0
    for k in range(len(cand)):
        i = cand[k]
        dist[k] = math.hypot(x - pts[i, 0], y - pts[i, 1])
        lane = lane_of_sample[i]
        if best[lane] < 0:
            j = n
            while j > 0 and seen[j - 1] > lane:
                seen[j] = seen[j - 1]
                j -= 1
            seen[j] = lane
            n += 1
            best[lane] = k
        elif dist[k] < dist[best[lane]]:
            best[lane] = k
    return best[seen[:n]], dist


@njit(cache=True)
def _on_sample(x, y, i, pts, heading, s_of):
    """(x, y) in the frame of lane sample i: its arc length s on the lane (the sample's s plus
    the offset along the sample's heading, unclipped) and its lateral offset (left +)."""
    dx, dy = x - pts[i, 0], y - pts[i, 1]
    c, sn = math.cos(heading[i]), math.sin(heading[i])
    return s_of[i] + (dx * c + dy * sn), c * dy - sn * dx


@njit(cache=True)
def _near_lanes(x, y, radius, cand, pts, heading, s_of, length, lane_of_sample):
    first, dist = _nearest_per_lane(x, y, cand, pts, lane_of_sample, len(length))
    lanes, s, lat = np.empty(len(first), np.int64), np.empty(len(first)), np.empty(len(first))
    n = 0
    for k in first:
        if not dist[k] < radius + SAMPLE_DS:
            continue
        i = cand[k]
        along, lateral = _on_sample(x, y, i, pts, heading, s_of)
        if abs(lateral) < radius:
            lane = lane_of_sample[i]
            lanes[n] = lane
            s[n] = min(max(along, 0.0), length[lane])
            lat[n] = lateral
            n += 1
    return lanes[:n], s[:n], lat[:n]


@njit(cache=True)
def _closest_lane(x, y, heading, use_heading, cand, pts, heading_of, s_of, length,
                  lane_of_sample):
    first, _ = _nearest_per_lane(x, y, cand, pts, lane_of_sample, len(length))
    best = (-1, 0.0, 0.0, np.inf)
    for k in first:
        i = cand[k]
        along, lateral = _on_sample(x, y, i, pts, heading_of, s_of)
        s = min(max(along, -1e9), 1e9)
        lane = lane_of_sample[i]
        metric = abs(lateral) + max(s - length[lane], 0.0) + max(-s, 0.0)
        if use_heading:
            metric = metric + abs(wrap_angle_scalar(heading - heading_of[i]))
        if metric < best[3]:   # the first of equal metrics, like np.argmin
            best = (lane, s, lateral, metric)
    return best


@dataclass
class Town:
    name: str
    layout: Layout
    network: hwenv.RoadNetwork
    lanes: LaneTable
    successors: list[list[int]]          # lane -> lanes it continues into
    predecessors: list[list[int]]
    left_of: np.ndarray                  # parallel lane to the left (same direction), -1
    right_of: np.ndarray
    road_of_lane: np.ndarray             # directed road index, -1 for connectors
    junction_of_lane: np.ndarray         # junction of a connector, -1 otherwise
    is_connector: np.ndarray             # connectors need a grant to enter (junction turns)
    conflicts: list[np.ndarray]          # connector -> lanes it must not share with
    siblings: list[np.ndarray]           # connector -> connectors leaving the same lane
    light_of_lane: np.ndarray            # approach lane -> light index, -1
    junctions: list[Junction]
    lights: list[Light]
    stop_zones: np.ndarray               # (Z, 4, 2) polygons
    stop_zone_lane: np.ndarray           # (Z,)
    stop_zone_light: np.ndarray          # (Z,)
    stop_zone_s: np.ndarray              # (Z, 2) lane arc-length range
    markings: list[Marking]
    stop_lines: list[np.ndarray]
    crosswalks: list[np.ndarray]         # (4, 2) quads
    crosswalk_light: list[int]           # pedestrians may cross when this light is red, -1
    road_polygons: list[np.ndarray]
    sidewalk_polygons: list[np.ndarray]
    buildings: np.ndarray                # (B, 6) x, y, length, width, yaw, height
    props: np.ndarray                    # (P, 6) x, y, length, width, yaw, height
    walk_nodes: np.ndarray               # (N, 2) pedestrian graph
    walk_edges: np.ndarray               # (E, 2) node pairs
    walk_edge_kind: np.ndarray           # 0 sidewalk, 1 crosswalk, 2 jaywalk
    walk_edge_light: np.ndarray          # crosswalk gate: light that must be red, -1
    walk_edge_lines: list[np.ndarray]    # polyline of each walk edge, from its first node
    geo: GeoOrigin
    bounds: np.ndarray                   # (2, 2) min xy, max xy

    @property
    def light_style(self) -> str:
        return self.layout.light_style

    @functools.cached_property
    def stop_line_mid(self) -> np.ndarray:
        """(n_lights, 2) the middle of each light's stop line: where the BEV measures a
        light's range, the red-light check its reach and the reward the distance to it."""
        return np.array([np.asarray(lt.stop_line, float).mean(0)
                         for lt in self.lights]).reshape(-1, 2)

    def summary(self) -> dict:
        size = self.bounds[1] - self.bounds[0]
        per_direction = {}
        for lane, road in enumerate(self.road_of_lane):
            if road >= 0:
                per_direction[road] = max(per_direction.get(road, 0.0), self.lanes.length[lane])
        return {
            "name": self.name,
            "road_length_m": round(float(sum(per_direction.values())) / 2, 1),
            "lane_length_m": round(float(self.lanes.length.sum()), 1),
            "lanes": int(len(self.lanes)),
            "junctions": len(self.junctions),
            "signalised_junctions": sum(j.signalised for j in self.junctions),
            "signalised_approaches": len(self.lights),
            "roundabouts": sum(j.roundabout for j in self.junctions),
            "light_style": self.light_style,
            "area_m": [round(float(size[0]), 1), round(float(size[1]), 1)],
            "buildings": int(len(self.buildings)),
            "props": int(len(self.props)),
            "crosswalks": len(self.crosswalks),
        }


# ----------------------------------------------------------------------------------------------
# building

def _bezier(p0, h0, p1, h1, step=0.5) -> np.ndarray:
    """Cubic Bezier from pose (p0, h0) to (p1, h1), approximating a circular arc."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    chord = float(np.linalg.norm(p1 - p0))
    theta = abs(float(wrap_angle(h1 - h0)))
    if theta < 1e-3:
        k = chord / 3
    else:
        r = chord / (2 * math.sin(theta / 2))
        k = 4 / 3 * math.tan(theta / 4) * r
    c0 = p0 + k * np.array([math.cos(h0), math.sin(h0)])
    c1 = p1 - k * np.array([math.cos(h1), math.sin(h1)])
    n = max(4, int(chord / step) * 2)
    t = np.linspace(0, 1, n)[:, None]
    return ((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t ** 2 * c1
            + t ** 3 * p1)


def _strip(points: np.ndarray, half_left: float, half_right: float) -> np.ndarray:
    """Polygon of a polyline buffered from -half_right to +half_left (left of travel)."""
    d = np.gradient(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    n = np.stack([-d[:, 1], d[:, 0]], -1)
    return np.concatenate([points + n * half_left, (points - n * half_right)[::-1]])


def _offset(points: np.ndarray, lateral: float) -> np.ndarray:
    d = np.gradient(points, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return points + lateral * np.stack([-d[:, 1], d[:, 0]], -1)


def _resample(points: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(2, int(s[-1] / step) + 1)
    t = np.linspace(0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], -1)


def _extend(points: np.ndarray, at_start: float, at_end: float) -> np.ndarray:
    """A polyline lengthened (positive) or shortened (negative) at each end, in metres."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    lo, hi = -at_start, s[-1] + at_end
    inner = points[(s > lo) & (s < hi)]

    def at(x):
        if x <= 0:
            d = (points[1] - points[0]) / seg[0]
            return points[0] + d * x
        if x >= s[-1]:
            d = (points[-1] - points[-2]) / seg[-1]
            return points[-1] + d * (x - s[-1])
        return np.array([np.interp(x, s, points[:, 0]), np.interp(x, s, points[:, 1])])

    return np.concatenate([[at(lo)], inner, [at(hi)]])


def _polyline_min_dist(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float(d.min())


def _paths_conflict(a, ha, b, hb) -> bool:
    """Two lane paths conflict when they come within a car width, or within a car length
    while at an angle (boxes turning past each other sweep their corners out)."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    if d.min() < 2.6:
        return True
    ang = np.abs(wrap_angle(ha[:, None] - hb[None, :]))
    angled = (ang > math.radians(20)) & (ang < math.radians(160))
    return bool((angled & (d < 6.0)).any())


class _Builder:
    def __init__(self, layout: Layout):
        self.L = layout
        self.rng = np.random.default_rng(layout.seed)
        self.net = hwenv.RoadNetwork()
        self.lanes: list = []
        self.index: list[tuple[str, str, int]] = []
        self.lane_meta: list[dict] = []
        self.markings: list[Marking] = []
        self.road_polys: list[np.ndarray] = []
        self.node_xy = {n.name: np.asarray(n.xy, float) for n in layout.nodes}
        self.node = {n.name: n for n in layout.nodes}

    # -- lanes ---------------------------------------------------------------------------------
    def add_lane(self, u: str, v: str, lane, **meta) -> int:
        k = len(self.net.graph.get(u, {}).get(v, []))
        self.net.add_lane(u, v, lane)
        self.lanes.append(lane)
        self.index.append((u, v, k))
        self.lane_meta.append(meta)
        return len(self.lanes) - 1

    def build(self):
        L = self.L
        names = [n.name for n in L.nodes]
        incident = {n: [] for n in names}
        for ri, r in enumerate(L.roads):
            if r.a not in self.node_xy or r.b not in self.node_xy:
                raise ValueError(f"{L.name}: road {r.a}-{r.b} names an unknown node")
            incident[r.a].append(ri)
            incident[r.b].append(ri)
        self.incident = incident
        # junction kind and clearance from the node centre to the stop line
        self.kind, self.clear, self.box = {}, {}, {}
        for n in names:
            deg = len(incident[n])
            hw = max(L.roads[ri].lanes * LANE_WIDTH for ri in incident[n])
            counts = {L.roads[ri].lanes for ri in incident[n]}
            # a degree-2 node is a bend, unless lanes merge there (then vehicles yield)
            kind = self.node[n].kind if (deg >= 3 or self.node[n].kind == "roundabout") else (
                "bend" if len(counts) == 1 else "yield")
            if deg < 2:
                raise ValueError(f"{L.name}: node {n} is a dead end; every node needs >= 2 roads")
            self.kind[n] = kind
            if kind == "roundabout":
                self.box[n] = L.roundabout_radius + LANE_WIDTH / 2 + 1.0
                self.clear[n] = self.box[n] + 4.0
            elif kind == "bend":
                self.box[n] = hw
                self.clear[n] = hw + 8.0
            else:
                self.box[n] = hw + 1.0
                self.clear[n] = self.box[n] + CROSSWALK_WIDTH + 0.5
        self._build_roads()
        self._build_junctions()
        self._finish_topology()
        self._build_sidewalks_and_walk_graph()
        self._place_buildings_and_props()

    def _road_centreline(self, ri: int, a: str, b: str) -> np.ndarray:
        """Centreline of road ri from node a's stop line to node b's, sampled every 0.5 m."""
        r = self.L.roads[ri]
        pa, pb = self.node_xy[a], self.node_xy[b]
        d = (pb - pa) / np.linalg.norm(pb - pa)
        p0, p1 = pa + d * self.clear[a], pb - d * self.clear[b]
        bulge = r.bulge if a == r.a else -r.bulge
        if abs(bulge) < 1e-6:
            return np.stack([p0, p1])
        c, rad, ph0, ph1, ccw = hwenv.arc_through(p0, p1, bulge)
        ph = np.linspace(ph0, ph1, max(8, int(abs(ph1 - ph0) * rad / SAMPLE_DS)))
        return c + rad * np.stack([np.cos(ph), np.sin(ph)], -1)

    def _build_roads(self):
        L = self.L
        self.road_dirs = []          # (road index, a, b, [lane ids]) per direction
        self.in_lanes = {n: [] for n in self.node_xy}    # node -> directed-road indices ending
        self.out_lanes = {n: [] for n in self.node_xy}
        for ri, r in enumerate(L.roads):
            hw = r.lanes * LANE_WIDTH
            for a, b in ((r.a, r.b), (r.b, r.a)):
                dr = len(self.road_dirs)
                u, v = f"out:{a}>{b}", f"in:{a}>{b}"
                bulge = r.bulge if a == r.a else -r.bulge
                pa, pb = self.node_xy[a], self.node_xy[b]
                d = (pb - pa) / np.linalg.norm(pb - pa)
                # stop lines sit STOP_SETBACK before the mouth so turning traffic clears
                # the noses of cars waiting there
                setback = STOP_SETBACK if self.kind[b] in ("signal", "yield") else 0.0
                p0, p1 = pa + d * self.clear[a], pb - d * (self.clear[b] + setback)
                ids = []
                for k in range(r.lanes):
                    off = -(k + 0.5) * LANE_WIDTH          # right of the centre line
                    left = LineType.CONTINUOUS if k == 0 else LineType.STRIPED
                    right = LineType.CONTINUOUS_LINE if k == r.lanes - 1 else LineType.NONE
                    if abs(bulge) < 1e-6:
                        n = np.array([-d[1], d[0]])
                        lane = hwenv.straight_lane(p0 + n * off, p1 + n * off, LANE_WIDTH,
                                                   left, right, L.speed_limit)
                    else:
                        # the arc through both mouths (shared by both directions)
                        c, rad, ph0, ph1, ccw = hwenv.arc_through(
                            p0, pb - d * self.clear[b], bulge)
                        if setback:  # shorten the arc at its end by the setback
                            ph1 = ph1 - np.sign(ph1 - ph0) * setback / rad
                        # right of travel (off < 0) is away from the centre when turning
                        # counter-clockwise, towards it when turning clockwise
                        lane_r = rad - off if ccw else rad + off
                        lane = hwenv.arc_lane(c, lane_r, ph0, ph1, ccw, LANE_WIDTH, left, right,
                                              L.speed_limit)
                    ids.append(self.add_lane(u, v, lane, road=dr, node_from=a, node_to=b, k=k))
                self.road_dirs.append((ri, a, b, ids))
                self.in_lanes[b].append(dr)
                self.out_lanes[a].append(dr)
            # markings and drivable area of the whole road (both directions)
            cl = _resample(self._road_centreline(ri, r.a, r.b), SAMPLE_DS)
            self.road_polys.append(_strip(cl, hw, hw))
            centre_kind = "double" if r.lanes >= 2 else "broken"
            self.markings.append(Marking(cl, centre_kind, "yellow"))
            for side in (1, -1):
                for k in range(1, r.lanes):
                    self.markings.append(Marking(_offset(cl, side * k * LANE_WIDTH), "broken",
                                                 "white"))
                self.markings.append(Marking(_offset(cl, side * (hw - 0.15)), "solid", "white"))

    def _heading_end(self, lane_id):
        ln = self.lanes[lane_id]
        return np.asarray(ln.position(ln.length, 0)), float(ln.heading_at(ln.length))

    def _heading_start(self, lane_id):
        ln = self.lanes[lane_id]
        return np.asarray(ln.position(0, 0)), float(ln.heading_at(0))

    def _connector(self, node, a_lane, b_lane, junction: int) -> int:
        p0, h0 = self._heading_end(a_lane)
        p1, h1 = self._heading_start(b_lane)
        u, v = self.index[a_lane][1], self.index[b_lane][0]
        if abs(wrap_angle(h1 - h0)) < 1e-3 and abs(wrap_angle(
                math.atan2(*(p1 - p0)[::-1]) - h0)) < 1e-3:
            lane = hwenv.straight_lane(p0, p1, LANE_WIDTH, speed_limit=self.L.speed_limit)
        else:
            lane = hwenv.poly_lane(_bezier(p0, h0, p1, h1), LANE_WIDTH, self.L.speed_limit)
        return self.add_lane(u, v, lane, road=-1, junction=junction, src=a_lane, dst=b_lane,
                             node=node)

    def _build_junctions(self):
        self.junctions: list[Junction] = []
        self.lights: list[Light] = []
        self.conn_lane_ids = []
        self.crosswalks, self.crosswalk_light, self.stop_lines = [], [], []
        self.approach_light = {}
        for n in self.node_xy:
            kind = self.kind[n]
            centre = self.node_xy[n]
            jid = -1
            if kind != "bend":
                jid = len(self.junctions)
                self.junctions.append(Junction(centre, self.box[n], kind == "signal",
                                               kind == "roundabout"))
            if kind == "roundabout":
                self._build_roundabout(n, jid)
            else:
                for dr_in in self.in_lanes[n]:
                    ri_in, a_in, _, ids_in = self.road_dirs[dr_in]
                    _, h_in = self._heading_end(ids_in[0])
                    for dr_out in self.out_lanes[n]:
                        ri_out, _, b_out, ids_out = self.road_dirs[dr_out]
                        if ri_out == ri_in:
                            continue  # no U-turns
                        _, h_out = self._heading_start(ids_out[0])
                        turn = float(wrap_angle(h_out - h_in))
                        if len(self.in_lanes[n]) == 2 or abs(turn) < math.radians(35):
                            pairs = [(i, min(i, len(ids_out) - 1)) for i in range(len(ids_in))]
                        elif turn > 0:
                            pairs = [(0, 0)]
                        else:
                            pairs = [(len(ids_in) - 1, len(ids_out) - 1)]
                        for i, j in pairs:
                            c = self._connector(n, ids_in[i], ids_out[j], jid)
                            if jid >= 0:
                                self.junctions[jid].connectors.append(c)
                if kind != "bend":
                    # junction box: hull of the approach mouths
                    mouths = []
                    for dr in self.in_lanes[n] + self.out_lanes[n]:
                        ids = self.road_dirs[dr][3]
                        for lid in ids:
                            ln = self.lanes[lid]
                            s = ln.length if dr in self.in_lanes[n] else 0.0
                            for lat in (-LANE_WIDTH / 2, LANE_WIDTH / 2):
                                mouths.append(ln.position(s, lat))
                    hull = cv2.convexHull(np.asarray(mouths, np.float32)).reshape(-1, 2)
                    self.road_polys.append(hull.astype(np.float64))
            if kind == "signal":
                self._build_lights(n, jid)

    def _build_roundabout(self, n, jid):
        L = self.L
        centre = self.node_xy[n]
        R = L.roundabout_radius
        roads = []
        for dr_in in self.in_lanes[n]:
            ri, a, _, ids = self.road_dirs[dr_in]
            ang = math.atan2(*(self.node_xy[a] - centre)[::-1])
            dr_out = next(d for d in self.out_lanes[n] if self.road_dirs[d][0] == ri)
            roads.append((ang, dr_in, dr_out))
        roads.sort()
        delta = math.radians(14)
        # ring nodes: for each road, exit at ang - delta, entry at ang + delta (counter-clockwise)
        ring_ids = []
        pts = []
        for k, (ang, _, _) in enumerate(roads):
            pts += [(ang - delta, f"ring:{n}:{k}:x"), (ang + delta, f"ring:{n}:{k}:e")]
        for i in range(len(pts)):
            (p0, u), (p1, v) = pts[i], pts[(i + 1) % len(pts)]
            if p1 <= p0:
                p1 += 2 * math.pi
            lane = hwenv.arc_lane(centre, R, p0, p1, True, LANE_WIDTH, LineType.CONTINUOUS,
                                  LineType.CONTINUOUS_LINE, L.speed_limit)
            ring_ids.append(self.add_lane(u, v, lane, road=-2, ring=n))
        self.ring_lanes = getattr(self, "ring_lanes", []) + ring_ids
        # ring markings and drivable area (annulus as lane strips)
        ph = np.linspace(0, 2 * math.pi, 181)
        circle = lambda r: centre + r * np.stack([np.cos(ph), np.sin(ph)], -1)  # noqa: E731
        self.markings.append(Marking(circle(R + LANE_WIDTH / 2 - 0.15), "solid", "white"))
        self.markings.append(Marking(circle(R - LANE_WIDTH / 2 + 0.15), "solid", "white"))
        self.road_polys.append(_strip(circle(R), LANE_WIDTH / 2 + 0.3, LANE_WIDTH / 2 + 0.3))
        self.island = getattr(self, "island", []) + [circle(R - LANE_WIDTH / 2)]
        for k, (ang, dr_in, dr_out) in enumerate(roads):
            exit_lane, entry_lane = ring_ids[2 * k - 1], ring_ids[(2 * k + 1) % len(ring_ids)]
            # entry: incoming lanes merge onto the ring at the entry node
            for lid in self.road_dirs[dr_in][3]:
                p0, h0 = self._heading_end(lid)
                p1 = np.asarray(self.lanes[entry_lane].position(0, 0))
                h1 = float(self.lanes[entry_lane].heading_at(0))
                lane = hwenv.poly_lane(_bezier(p0, h0, p1, h1), LANE_WIDTH, L.speed_limit)
                c = self.add_lane(self.index[lid][1], self.index[entry_lane][0], lane, road=-1,
                                  junction=jid, src=lid, dst=entry_lane, node=n)
                self.junctions[jid].connectors.append(c)
            for lid in self.road_dirs[dr_out][3][-1:]:  # exits lead into the curb lane
                ln = self.lanes[exit_lane]
                p0, h0 = np.asarray(ln.position(ln.length, 0)), float(ln.heading_at(ln.length))
                p1, h1 = self._heading_start(lid)
                lane = hwenv.poly_lane(_bezier(p0, h0, p1, h1), LANE_WIDTH, L.speed_limit)
                self.add_lane(self.index[exit_lane][1], self.index[lid][0], lane, road=-1,
                              junction=-1, src=exit_lane, dst=lid, node=n)
            # mouth pavement between road and ring
            for dr in (dr_in, dr_out):
                for lid in self.road_dirs[dr][3]:
                    ln = self.lanes[lid]
                    s = ln.length if dr == dr_in else 0.0
                    p = np.asarray(ln.position(s, 0))
                    inward = centre - p
                    inward /= np.linalg.norm(inward)
                    q = centre - inward * R
                    self.road_polys.append(_strip(np.stack([p, q]), LANE_WIDTH / 2 + 0.5,
                                                  LANE_WIDTH / 2 + 0.5))

    def _build_lights(self, n, jid):
        L = self.L
        centre = self.node_xy[n]
        j = self.junctions[jid]
        # phase groups: approaches along the first approach's axis, and the rest
        approaches = []
        for dr in self.in_lanes[n]:
            ids = self.road_dirs[dr][3]
            p, h = self._heading_end(ids[0])
            approaches.append((dr, ids, h))
        h_ref = approaches[0][2]
        for dr, ids, h in approaches:
            axis = abs(wrap_angle(h - h_ref))
            group = 0 if (axis < math.radians(35) or axis > math.radians(145)) else 1
            ln0, lnk = self.lanes[ids[0]], self.lanes[ids[-1]]
            a = np.asarray(ln0.position(ln0.length, LANE_WIDTH / 2))
            b = np.asarray(lnk.position(lnk.length, -LANE_WIDTH / 2))
            fwd = np.array([math.cos(h), math.sin(h)])
            right = np.array([math.sin(h), -math.cos(h)])
            if L.light_style == "near":
                # beside the crosswalk, past the stop line: a car standing at the line sees
                # the whole housing in its right camera (at the line itself the housing is
                # above the image and edge-on; reports/cpu/redlight)
                pole = b + right * 1.8 + fwd * NEAR_POLE_PAST_LINE_M
            else:  # far side: across the junction, beyond the far crosswalk, right of the lane
                # beside the widest road of the junction, at the sidewalk's back edge
                pole = centre + fwd * (self.box[n] + CROSSWALK_WIDTH + 1.5) + right * (
                    self.box[n] - 1.0 + SIDEWALK_WIDTH - 0.4)
            toe = math.radians(NEAR_HOUSING_TOE_DEG) if L.light_style == "near" else 0.0
            li = len(self.lights)
            self.lights.append(Light(jid, group, list(ids), np.stack([a, b]), h, pole,
                                     float(wrap_angle(h + math.pi - toe))))
            j.lights.append(li)
            for lid in ids:
                self.approach_light[lid] = li
            self.stop_lines.append(np.stack([a, b]))
            # crosswalk across this road (both directions) between box and stop line
            ri = self.road_dirs[dr][0]
            hw = L.roads[ri].lanes * LANE_WIDTH
            out_dir = -fwd
            mid = self._walk_s(n)
            c0 = centre + out_dir * (mid - CROSSWALK_WIDTH / 2)
            c1 = centre + out_dir * (mid + CROSSWALK_WIDTH / 2)
            side = np.array([-out_dir[1], out_dir[0]]) * hw
            self.crosswalks.append(np.stack([c0 - side, c0 + side, c1 + side, c1 - side]))
            self.crosswalk_light.append(li)
        j.groups = 1 + max(lt.group for lt in (self.lights[i] for i in j.lights))
        cycle = j.groups * (L.green_s + 3.0 + 2.0)
        j.offset_s = float(self.rng.uniform(0, cycle))

    def _finish_topology(self):
        nl = len(self.lanes)
        for i, m in enumerate(self.lane_meta):  # connectors pave the junctions and bends
            if "src" in m:
                ln = self.lanes[i]
                pts = np.array([ln.position(s, 0) for s in np.linspace(0, ln.length, 24)])
                self.road_polys.append(_strip(pts, LANE_WIDTH / 2 + 0.2, LANE_WIDTH / 2 + 0.2))
        self.succ = [[] for _ in range(nl)]
        for i, m in enumerate(self.lane_meta):
            if "src" in m:
                self.succ[m["src"]].append(i)
                self.succ[i].append(m["dst"])
        # ring arcs chain into each other
        by_start = {}
        for i, ix in enumerate(self.index):
            by_start.setdefault(ix[0], []).append(i)
        for i, m in enumerate(self.lane_meta):
            if m.get("road") == -2:
                for j in by_start.get(self.index[i][1], []):
                    if self.lane_meta[j].get("road") == -2 and j not in self.succ[i]:
                        self.succ[i].append(j)
        for i in range(nl):
            if not self.succ[i]:
                raise ValueError(f"{self.L.name}: lane {self.index[i]} has no successor")
        self.left_of = np.full(nl, -1)
        self.right_of = np.full(nl, -1)
        for _, _, _, ids in self.road_dirs:
            for a, b in zip(ids[:-1], ids[1:]):
                self.right_of[a], self.left_of[b] = b, a
        self.is_connector = np.array(["src" in m and m.get("junction", -1) >= 0
                                      for m in self.lane_meta])
        self.junction_of_lane = np.array([m.get("junction", -1) if "src" in m else -1
                                          for m in self.lane_meta])
        self.road_of_lane = np.array([m["road"] if m.get("road", -1) >= 0 else -1
                                      for m in self.lane_meta])

    def conflicts_and_siblings(self, table: LaneTable):
        """Connector -> lanes whose paths come within a car width (crossing or merging), and
        connectors leaving the same lane (diverging)."""
        nl = len(self.lanes)
        conflicts = [np.zeros(0, np.int64) for _ in range(nl)]
        siblings = [np.zeros(0, np.int64) for _ in range(nl)]
        ring = set(getattr(self, "ring_lanes", []))
        for j in self.junctions:
            members = list(j.connectors)
            # ring arcs and roundabout exits near this junction are held by whoever is on them
            others = members + [r for r in range(nl) if r not in members and (
                r in ring or self.lane_meta[r].get("junction") == -1) and np.linalg.norm(
                table.pts[table.offsets[r]] - j.centre) < j.radius + 10]
            poly = {i: table.pts[table.offsets[i]:table.offsets[i + 1]] for i in others}
            head = {i: table.heading[table.offsets[i]:table.offsets[i + 1]] for i in others}
            for a in members:
                src_a, dst_a = self.lane_meta[a]["src"], self.lane_meta[a]["dst"]
                conf, sib = [], []
                for b in others:
                    if b == a:
                        continue
                    mb = self.lane_meta[b]
                    if mb.get("src") == src_a:
                        sib.append(b)
                        if mb.get("dst") != dst_a:
                            # diverging paths may still cross further on (left vs right turns)
                            pa, pb = poly[a][12:], poly[b][12:]
                            if len(pa) and len(pb) and _polyline_min_dist(pa, pb) < 2.2:
                                conf.append(b)
                        continue
                    if b in ring and b == dst_a:
                        continue
                    if _paths_conflict(poly[a], head[a], poly[b], head[b]):
                        conf.append(b)
                conflicts[a] = np.asarray(sorted(conf), np.int64)
                siblings[a] = np.asarray(sorted(sib), np.int64)
        return conflicts, siblings

    # -- pedestrians' world --------------------------------------------------------------------
    def _build_sidewalks_and_walk_graph(self):
        L = self.L
        nodes, node_id = [], {}
        edges, kinds, gates, polys = [], [], [], []

        def nid(key, xy):
            if key not in node_id:
                node_id[key] = len(nodes)
                nodes.append(np.asarray(xy, float))
            return node_id[key]

        lines = []

        def add_edge(a, b, kind, gate=-1, poly=None, line=None):
            edges.append((a, b))
            kinds.append(kind)
            gates.append(gate)
            lines.append(np.stack([nodes[a], nodes[b]]) if line is None else line)
            if poly is not None:
                polys.append(poly)

        cw_gate = {}
        for li, lt in enumerate(self.lights):
            cw_gate[(lt.junction, tuple(lt.approach_lanes))] = li
        # sidewalks along each road, both sides, ending at the crosswalk centre line
        ends = {}   # (node, road, side) -> walk node
        for ri, r in enumerate(L.roads):
            hw = r.lanes * LANE_WIDTH
            cl = _resample(self._road_centreline(ri, r.a, r.b), SAMPLE_DS)
            path = _extend(cl, self.clear[r.a] - self._walk_s(r.a),
                           self.clear[r.b] - self._walk_s(r.b))
            long_block = np.linalg.norm(path[-1] - path[0]) > 60
            mids = []
            for side in (1, -1):
                line = _offset(path, side * (hw + SIDEWALK_WIDTH / 2))
                a = ends[(r.a, ri, side)] = nid((r.a, ri, side), line[0])
                b = ends[(r.b, ri, side)] = nid((r.b, ri, side), line[-1])
                polys.append(_strip(line, SIDEWALK_WIDTH / 2, SIDEWALK_WIDTH / 2))
                if long_block:  # a jaywalking link across the middle of long blocks
                    k = len(line) // 2
                    m = nid(("mid", ri, side), line[k])
                    mids.append(m)
                    add_edge(a, m, 0, line=line[:k + 1])
                    add_edge(m, b, 0, line=line[k:])
                else:
                    add_edge(a, b, 0, line=line)
            if mids:
                add_edge(mids[0], mids[1], 2)
        # corners and crosswalks around each node
        for n in self.node_xy:
            centre = self.node_xy[n]
            ring = []
            for ri in self.incident[n]:
                r = L.roads[ri]
                other = r.b if r.a == n else r.a
                ang = math.atan2(*(self.node_xy[other] - centre)[::-1])
                ring.append((ang, ri))
            ring.sort()
            for k, (ang, ri) in enumerate(ring):
                r = L.roads[ri]
                # looking outward along the road from the node, +1 side of a->b is left
                out_left = 1 if r.a == n else -1
                left_end = ends[(n, ri, out_left)]
                right_end = ends[(n, ri, -out_left)]
                ang2, ri2 = ring[(k + 1) % len(ring)]
                r2 = L.roads[ri2]
                out_left2 = 1 if r2.a == n else -1
                nxt_right = ends[(n, ri2, -out_left2)]
                p0, p1 = nodes[left_end], nodes[nxt_right]
                turn = self._right_turn(n, ri, ri2)
                if turn is not None:
                    # the corner follows the curb of the turn that sweeps it (from road ri's
                    # curb lane into road ri2's: its right side faces this corner)
                    ln = self.lanes[turn]
                    s = np.linspace(0.0, ln.length, max(4, int(ln.length)))
                    curb = np.array([ln.position(x, -(LANE_WIDTH / 2 + 0.25 + SIDEWALK_WIDTH / 2))
                                     for x in s])
                    arc = np.concatenate([[p0], curb, [p1]])
                else:
                    arc = self._corner_arc(centre, p0, p1)
                add_edge(left_end, nxt_right, 0, line=arc,
                         poly=_strip(arc, SIDEWALK_WIDTH / 2, SIDEWALK_WIDTH / 2))
                if self.kind[n] == "signal":
                    dr_in = next(d for d in self.in_lanes[n] if self.road_dirs[d][0] == ri)
                    li = self.approach_light[self.road_dirs[dr_in][3][0]]
                    add_edge(left_end, right_end, 1, gate=li)
        self.walk_nodes = np.asarray(nodes)
        self.walk_edges = np.asarray(edges, np.int64)
        self.walk_edge_kind = np.asarray(kinds, np.int64)
        self.walk_edge_light = np.asarray(gates, np.int64)
        self.walk_edge_lines = lines
        self.sidewalk_polys = polys

    def _right_turn(self, n, road_in: int, road_out: int):
        """The connector turning right from road_in's curb lane into road_out's at node n."""
        src = [ids[-1] for ri, a, b, ids in self.road_dirs if ri == road_in and b == n]
        dst = [ids[-1] for ri, a, b, ids in self.road_dirs if ri == road_out and a == n]
        if not src or not dst:
            return None
        for i, m in enumerate(self.lane_meta):
            if m.get("src") == src[0] and m.get("dst") == dst[0]:
                return i
        return None

    def _walk_s(self, n) -> float:
        """Distance from the node centre at which sidewalks meet the crosswalk centre line:
        the crosswalk lies just past the stop line, before turning traffic sweeps the corner."""
        if self.kind[n] in ("signal", "yield"):
            return self.clear[n] + STOP_SETBACK - 0.5 - CROSSWALK_WIDTH / 2
        if self.kind[n] == "bend":
            return self.clear[n]
        return self.box[n] + 1.0

    @staticmethod
    def _corner_arc(centre, p0, p1) -> np.ndarray:
        a0 = math.atan2(*(p0 - centre)[::-1])
        a1 = math.atan2(*(p1 - centre)[::-1])
        if a1 < a0:
            a1 += 2 * math.pi
        r0, r1 = np.linalg.norm(p0 - centre), np.linalg.norm(p1 - centre)
        t = np.linspace(0, 1, max(3, int((a1 - a0) * max(r0, r1) / 1.0)))
        a = a0 + (a1 - a0) * t
        r = r0 + (r1 - r0) * t
        pts = centre + r[:, None] * np.stack([np.cos(a), np.sin(a)], -1)
        pts[0], pts[-1] = p0, p1
        return pts

    def _place_buildings_and_props(self):
        """Boxes off the road and sidewalks, rejected where they would touch either."""
        allp = np.concatenate(self.road_polys + self.sidewalk_polys)
        lo, hi = allp.min(0) - 30, allp.max(0) + 30
        res = 1.0
        shape = (int((hi[1] - lo[1]) / res) + 1, int((hi[0] - lo[0]) / res) + 1)
        occ = np.zeros(shape, np.uint8)

        def to_px(p):
            return np.round((np.asarray(p) - lo) / res).astype(np.int32)

        # a finer raster of the drivable area keeps poles and props off the road
        road_res = 0.25
        road_lo = lo
        road = np.zeros((int(shape[0] / road_res) + 1, int(shape[1] / road_res) + 1), np.uint8)
        for poly in self.road_polys:
            cv2.fillPoly(road, [np.round((poly - road_lo) / road_res).astype(np.int32)], 1)
        road = cv2.dilate(road, np.ones((7, 7), np.uint8))  # 0.75 m of clearance

        def on_road(p) -> bool:
            q = np.round((np.asarray(p) - road_lo) / road_res).astype(int)
            return bool(road[np.clip(q[1], 0, road.shape[0] - 1), np.clip(q[0], 0, road.shape[1] - 1)])

        self._on_road = on_road
        for poly in self.road_polys + self.sidewalk_polys:
            cv2.fillPoly(occ, [to_px(poly)], 1)
        for isl in getattr(self, "island", []):
            cv2.fillPoly(occ, [to_px(isl)], 1)  # roundabout islands stay free of buildings
        occ = cv2.dilate(occ, np.ones((3, 3), np.uint8))
        buildings = []
        for _, a, b, ids in self.road_dirs[::2]:
            lane = self.lanes[ids[-1]]
            for s in np.arange(8.0, lane.length - 8.0, 1.0):
                if self.rng.random() > 0.12:
                    continue
                length = float(self.rng.uniform(8, 22))
                depth = float(self.rng.uniform(8, 16))
                height = float(self.rng.uniform(5, 28))
                for side in (-1, 1):
                    # lateral from the road centre, then into the curb lane's frame
                    lat_road = side * (len(ids) * LANE_WIDTH + SIDEWALK_WIDTH + 2.0 + depth / 2)
                    p = np.asarray(lane.position(s, lat_road + (len(ids) - 0.5) * LANE_WIDTH))
                    yaw = float(lane.heading_at(s))
                    box = _box_poly(p, yaw, length, depth)
                    px = to_px(box)
                    if (px < 0).any() or (px[:, 0] >= shape[1]).any() or (px[:, 1] >= shape[0]).any():
                        continue
                    mask = np.zeros_like(occ)
                    cv2.fillPoly(mask, [px], 1)
                    if (mask & occ).any():
                        continue
                    cv2.fillPoly(occ, [px], 1)
                    buildings.append((p[0], p[1], length, depth, yaw, height))
        self.buildings = np.asarray(buildings, float).reshape(-1, 6)
        # props: street-light posts and boxes at the curb side of sidewalks
        props = []
        for _, a, b, ids in self.road_dirs:
            lane = self.lanes[ids[-1]]
            for s in np.arange(10.0, lane.length - 10.0, 25.0):
                lat = -(LANE_WIDTH / 2 + 1.6)
                p = np.asarray(lane.position(s, lat))
                kind = self.rng.random()
                if kind < 0.7:
                    props.append((p[0], p[1], 0.3, 0.3, 0.0, 5.0))      # light post
                else:
                    q = np.asarray(lane.position(s, lat - 1.0))
                    props.append((q[0], q[1], 0.8, 0.8, float(lane.heading_at(s)), 1.0))  # box
        props = [p for p in props if not on_road(p[:2])]
        boxes = [_box_poly(b[:2], b[4], b[2], b[3]).astype(np.float32) for b in self.buildings]

        def near_building(p) -> bool:
            return any(cv2.pointPolygonTest(box, (float(p[0]), float(p[1])), True)
                       > -POLE_CLEARANCE_M for box in boxes)

        for lt in self.lights:
            # a pole that lands on a (curving) road or in or against a building moves to the
            # nearest spot clear of both: a far-side pole at a T-junction's stem stands in the
            # block beyond the crossing road, where a building once hid it whole (Town05
            # light 18, invisible from its whole approach). Poles only matter to the cameras
            # and static collisions, so moving one changes nothing else in the simulation.
            if on_road(lt.pole_xy) or near_building(lt.pole_xy):
                ring = [lt.pole_xy + r * np.array([math.cos(a), math.sin(a)])
                        for r in np.arange(0.5, 12.0, 0.5)
                        for a in np.linspace(0, 2 * math.pi, 24, endpoint=False)]
                lt.pole_xy = next((q for q in ring if not on_road(q) and not near_building(q)),
                                  lt.pole_xy)
            props.append((lt.pole_xy[0], lt.pole_xy[1], 0.35, 0.35, 0.0, 5.5))
        self.props = np.asarray(props, float).reshape(-1, 6)


def _box_poly(p, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
    return p + local @ np.array([[c, s], [-s, c]])


def build_town(layout: Layout) -> Town:
    b = _Builder(layout)
    b.build()
    table = LaneTable(b.lanes, b.index)
    conflicts, siblings = b.conflicts_and_siblings(table)
    nl = len(b.lanes)
    preds = [[] for _ in range(nl)]
    for i, ss in enumerate(b.succ):
        for j in ss:
            preds[j].append(i)
    light_of_lane = np.full(nl, -1)
    for lid, li in b.approach_light.items():
        light_of_lane[lid] = li
    zones, zlane, zlight, zs = [], [], [], []
    zone_len = 8.0
    for lid, li in sorted(b.approach_light.items()):
        ln = b.lanes[lid]
        s0, s1 = max(0.0, ln.length - zone_len), ln.length
        w = LANE_WIDTH / 2
        zones.append(np.stack([ln.position(s1, w), ln.position(s1, -w), ln.position(s0, -w),
                               ln.position(s0, w)]))
        zlane.append(lid)
        zlight.append(li)
        zs.append((s0, s1))
    allp = np.concatenate(b.road_polys + b.sidewalk_polys)
    if len(b.buildings):
        allp = np.concatenate([allp, b.buildings[:, :2]])
    return Town(
        name=layout.name, layout=layout, network=b.net, lanes=table, successors=b.succ,
        predecessors=preds, left_of=b.left_of, right_of=b.right_of,
        road_of_lane=b.road_of_lane, junction_of_lane=b.junction_of_lane,
        is_connector=b.is_connector, conflicts=conflicts, siblings=siblings,
        light_of_lane=light_of_lane, junctions=b.junctions, lights=b.lights,
        stop_zones=np.asarray(zones).reshape(-1, 4, 2), stop_zone_lane=np.asarray(zlane, int),
        stop_zone_light=np.asarray(zlight, int), stop_zone_s=np.asarray(zs).reshape(-1, 2),
        markings=b.markings, stop_lines=b.stop_lines, crosswalks=b.crosswalks,
        crosswalk_light=b.crosswalk_light, road_polygons=b.road_polys,
        sidewalk_polygons=b.sidewalk_polys, buildings=b.buildings, props=b.props,
        walk_nodes=b.walk_nodes, walk_edges=b.walk_edges, walk_edge_kind=b.walk_edge_kind,
        walk_edge_light=b.walk_edge_light, walk_edge_lines=b.walk_edge_lines, geo=GeoOrigin(*layout.geo),
        bounds=np.stack([allp.min(0), allp.max(0)]))
