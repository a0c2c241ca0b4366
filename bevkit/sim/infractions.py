"""Event and infraction detection for the ego, every step (SPEC 5).

- collisions with vehicles, pedestrians and static objects (props, light poles, buildings);
  the same other actor counts once per DEDUP_S seconds;
- red-light running: the ego's reference point crosses a stop line whose light is red, moving
  along the approach;
- outside route lanes: distance driven more than OUTSIDE_M outside the route's lanes (or their
  same-direction neighbours), or on a lane of the opposite direction, outside junctions;
- route deviation: farther than DEVIATION_M from the dense route;
- blocked: slower than BLOCKED_SPEED for `blocked_time_s` while not waiting at a red light or
  behind a vehicle.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from bevkit.geometry import box_corners, box_corners_into, quads_overlap, wrap_angle
from bevkit.sim.town import RED, Town

DEDUP_S = 5.0
OUTSIDE_M = 1.3
DEVIATION_M = 30.0
BLOCKED_SPEED = 0.1
PED_SCALE = 1.0


def _segments_cross(p0, p1, a, b) -> bool:
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
    o1, o2 = orient(p0, p1, a), orient(p0, p1, b)
    o3, o4 = orient(a, b, p0), orient(a, b, p1)
    return (o1 * o2 < 0) and (o3 * o4 < 0)


def quad_edges(quads: np.ndarray) -> np.ndarray:
    """Edge vectors (Z, 4, 2) of quads, corner k to k + 1 (for `point_in_quads`)."""
    return np.roll(quads, -1, axis=1) - quads


def point_in_quads(p, quads: np.ndarray, edges: np.ndarray | None = None) -> np.ndarray:
    """Is point p inside each convex quad (Z, 4, 2)? `edges`: `quad_edges(quads)`, when the
    quads are fixed (the town's stop zones)."""
    if len(quads) == 0:
        return np.zeros(0, bool)
    quads = np.asarray(quads, np.float64)
    e = quad_edges(quads) if edges is None else edges
    return _inside_quads(float(p[0]), float(p[1]), quads, e)


@njit(cache=True)
def _inside_quads(x, y, quads, edges):
    """`point_in_quads`: inside when the point is on one side of every edge (on it counts)."""
    out = np.empty(len(quads), np.bool_)
    for z in range(len(quads)):
        left, right = True, True
        for k in range(quads.shape[1]):
            cross = (edges[z, k, 0] * (y - quads[z, k, 1])
                     - edges[z, k, 1] * (x - quads[z, k, 0]))
            left, right = left and cross >= 0, right and cross <= 0
        out[z] = left or right
    return out


class InfractionMonitor:
    def __init__(self, town: Town, blocked_time_s: float, dt: float = 0.1):
        self.town = town
        self.dt = dt
        self.blocked_time_s = blocked_time_s
        self.last_hit: dict[tuple[str, int], float] = {}
        self.still_s = 0.0
        self.deviated = False
        self.outside_m = 0.0
        self.driven_m = 0.0
        st = town.props
        self.static = np.concatenate([town.props, town.buildings]) if len(town.buildings) else st
        # as the collision kernel takes them (contiguous): centre, yaw, length, width
        self._static_boxes = tuple(np.ascontiguousarray(c) for c in (
            self.static[:, :2], self.static[:, 4], self.static[:, 2], self.static[:, 3]))
        lines = np.array([lt.stop_line for lt in town.lights]).reshape(-1, 2, 2)
        self.stop_reach = np.linalg.norm(lines[:, 0] - lines[:, 1], axis=1) / 2 + 10.0
        self._zone_edges = quad_edges(town.stop_zones) if len(town.stop_zones) else None

    def affected_by_red(self, xy, yaw, light_state) -> bool:
        """The red-light label: inside an active (red) stop zone of a lane it travels along."""
        town = self.town
        inside = point_in_quads(np.asarray(xy, float), town.stop_zones, self._zone_edges)
        if not inside.any():
            return False
        for z in np.flatnonzero(inside):
            lane = town.stop_zone_lane[z]
            _, h = town.lanes.position(np.array([lane]), np.array([town.stop_zone_s[z, 1]]))
            if light_state[town.stop_zone_light[z]] == RED and abs(
                    wrap_angle(yaw - h[0])) < math.radians(60):
                return True
        return False

    def check(self, t, prev_xy, xy, yaw, speed, length, width, traffic, peds, light_state,
              allowed_mask, dist_to_route, ego_lane, waiting) -> list[dict]:
        """This step's events. `allowed_mask`: the lanes the ego may drive on, as a mask over
        the town's lanes (`World._allowed_lanes`)."""
        town = self.town
        events = []
        ego, diagonal = box_corners(xy, yaw, length, width)[0], math.hypot(length, width)
        for kind, oxy, oyaw, olen, owid in (
                ("collision_vehicle", traffic.xy, traffic.yaw, traffic.length, traffic.width),
                ("collision_pedestrian", peds.xy, peds.yaw, peds.size[:, 0] * PED_SCALE,
                 peds.size[:, 1] * PED_SCALE),
                ("collision_static", *self._static_boxes)):
            for k in _boxes_hit(ego, float(xy[0]), float(xy[1]), diagonal, oxy, oyaw, olen,
                                owid):
                key = (kind, int(k))
                if t - self.last_hit.get(key, -1e9) >= DEDUP_S:
                    events.append({"type": kind, "other": int(k), "t": round(t, 3)})
                self.last_hit[key] = t
        # red light: crossing a stop line of a red light, moving along its approach
        for li in _red_lines_near(town.stop_line_mid, self.stop_reach, light_state, float(xy[0]),
                                  float(xy[1])):
            lt = town.lights[li]
            if abs(wrap_angle(yaw - lt.heading)) > math.pi / 2:
                continue
            if _segments_cross(prev_xy, xy, lt.stop_line[0], lt.stop_line[1]):
                events.append({"type": "red_light", "light": li, "t": round(t, 3)})
        # outside route lanes (junctions excepted)
        step_m = float(np.hypot(*(np.asarray(xy) - np.asarray(prev_xy))))
        self.driven_m += step_m
        in_junction = ego_lane >= 0 and (town.is_connector[ego_lane]
                                         or town.road_of_lane[ego_lane] < 0)
        if not in_junction:
            lanes, _, lat = town.lanes.near(xy, 6.0)
            outside = _outside_by(lanes, lat, town.lanes.width, allowed_mask)
            opposite = False
            if ego_lane >= 0 and not allowed_mask[ego_lane]:
                h = town.lanes.position(np.array([ego_lane]), np.array([0.0]))[1][0]
                opposite = abs(wrap_angle(yaw - h)) > math.pi / 2
            if outside > OUTSIDE_M or opposite:
                self.outside_m += step_m
                events.append({"type": "outside_route_lanes", "m": round(step_m, 3),
                               "t": round(t, 3)})
        if dist_to_route > DEVIATION_M and not self.deviated:  # reported once per departure
            events.append({"type": "route_deviation", "t": round(t, 3)})
        self.deviated = dist_to_route > DEVIATION_M
        # blocked
        if speed < BLOCKED_SPEED and not waiting:
            self.still_s += self.dt
        else:
            self.still_s = 0.0
        if self.still_s >= self.blocked_time_s:
            events.append({"type": "blocked", "t": round(t, 3)})
            self.still_s = 0.0
        return events


@njit(cache=True)
def _red_lines_near(stop_mid, stop_reach, light_state, x, y):
    """The lights that are red and whose stop line's middle is within its reach of (x, y)."""
    near = [0 for _ in range(0)]   # an empty list of ints (numba types it from this)
    for li in range(len(stop_mid)):
        if (light_state[li] == RED
                and math.hypot(stop_mid[li, 0] - x, stop_mid[li, 1] - y) < stop_reach[li]):
            near.append(li)
    return near


@njit(cache=True)
def _outside_by(lanes, lat, width, allowed):
    """How far (m) the ego is outside the nearest of `lanes` that `allowed` (a mask over the
    town's lanes) lets it use, from its lateral offsets `lat` (inf: none of them)."""
    best = math.inf
    for k in range(len(lanes)):
        if allowed[lanes[k]]:
            excess = abs(lat[k]) - width[lanes[k]] / 2
            best = min(best, max(0.0, excess))
    return best


@njit(cache=True)
def _boxes_hit(ego, x, y, diagonal, oxy, oyaw, olen, owid):
    """Indices of the boxes (oxy, oyaw, olen, owid) that overlap the ego's quad `ego` (4, 2),
    centred at (x, y) with diagonal `diagonal`; only those whose centre is nearer than half the
    sum of both diagonals are tested."""
    hits = [0 for _ in range(0)]   # an empty list of ints (numba types it from this)
    other = np.empty((1, 4, 2))
    for k in range(len(oxy)):
        if math.hypot(oxy[k, 0] - x, oxy[k, 1] - y) < (
                math.hypot(olen[k], owid[k]) + diagonal) / 2:
            box_corners_into(other, oxy[k:k + 1], oyaw[k:k + 1], olen[k:k + 1],
                             owid[k:k + 1])
            if quads_overlap(ego, other[0]):
                hits.append(k)
    return hits
