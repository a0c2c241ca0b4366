"""Pedestrians on the town's walk graph (SPEC 5), vectorised.

The walk graph's edges are sidewalks, crosswalks (gated: a walker starts across only while the
light of the road being crossed is red) and mid-block links that only jaywalkers take. Each walker
moves along its edge's polyline; at a node it picks another edge at random.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from bevkit.sim.town import RED, Town

SIDEWALK, CROSSWALK, JAYWALK = 0, 1, 2
JAYWALK_CLEAR_M = 25.0    # walkers step off the kerb only with no vehicle this close
CROSSWALK_CLEAR_M = 15.0
YIELD_M = 3.0              # a walker on the road pauses for a vehicle this close in front
SHIRTS = np.array([[40, 40, 180], [180, 60, 40], [50, 160, 50], [200, 200, 200], [30, 30, 30],
                   [40, 170, 220], [150, 60, 150], [90, 120, 160]], np.uint8)
TROUSERS = np.array([[40, 40, 40], [120, 70, 30], [90, 90, 90], [30, 40, 80]], np.uint8)


class Pedestrians:
    def __init__(self, town: Town, n: int, rng: np.random.Generator, jaywalk_share: float):
        self.town = town
        self.rng = rng
        lines = town.walk_edge_lines
        seg = [np.linalg.norm(np.diff(ln, axis=0), axis=1) for ln in lines]
        self.edge_len = np.array([s.sum() for s in seg])
        # one global monotone arc-length array over all edges (edge e starts at base[e])
        self.base = np.concatenate([[0.0], np.cumsum(self.edge_len + 1.0)])[:-1]
        self.cum = np.concatenate([b + np.concatenate([[0.0], np.cumsum(s)])
                                   for b, s in zip(self.base, seg)])
        self.pts = np.concatenate(lines)
        self.incident: list[list[tuple[int, int]]] = [[] for _ in range(len(town.walk_nodes))]
        for e, (a, b) in enumerate(town.walk_edges):
            self.incident[a].append((e, +1))
            self.incident[b].append((e, -1))
        sidewalks = np.flatnonzero(town.walk_edge_kind == SIDEWALK)
        self.edge = rng.choice(sidewalks, size=n)
        self.pos = rng.uniform(0, 1, n) * self.edge_len[self.edge]
        self.dir = rng.choice([-1, 1], size=n)
        self.speed_pref = rng.uniform(1.0, 1.6, n)
        self.speed = self.speed_pref.copy()
        self.jaywalker = rng.random(n) < jaywalk_share
        self.height = rng.uniform(1.55, 1.95, n)
        self.size = np.stack([rng.uniform(0.35, 0.5, n), rng.uniform(0.5, 0.7, n)], -1)
        self.colour = np.stack([SHIRTS[rng.integers(0, len(SHIRTS), n)],
                                TROUSERS[rng.integers(0, len(TROUSERS), n)]], 1)
        self._crossings = self._lane_crossings()
        # the same, flat: rows of edge e are _cross_rows[_cross_start[e]:_cross_start[e + 1]]
        n_edges = len(town.walk_edges)
        counts = np.array([len(self._crossings.get(e, ())) for e in range(n_edges)])
        self._cross_start = np.concatenate([[0], np.cumsum(counts)])
        self._cross_rows = np.concatenate([self._crossings.get(e, np.zeros((0, 3)))
                                           for e in range(n_edges)] + [np.zeros((0, 3))])
        self.update_pose()

    def _lane_crossings(self) -> dict[int, np.ndarray]:
        """For each edge across the road: rows (lane, s on the lane, distance along the edge)
        where it crosses a lane, precomputed so walkers on the road cost nothing to look up."""
        out = {}
        T = self.town.lanes
        for e in np.flatnonzero(self.town.walk_edge_kind != SIDEWALK):
            line = self.town.walk_edge_lines[e]
            seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
            s_line = np.concatenate([[0.0], np.cumsum(seg)])
            ts = np.arange(0.0, s_line[-1], 0.25)
            pts = np.stack([np.interp(ts, s_line, line[:, 0]), np.interp(ts, s_line, line[:, 1])], -1)
            best: dict[int, tuple[float, float, float]] = {}
            for tpos, p in zip(ts, pts):
                lanes, s, lat = T.near(p, 2.0)
                for l, sv, la in zip(lanes, s, lat):
                    if abs(la) < T.width[l] / 2 and (l not in best or abs(la) < best[l][2]):
                        best[int(l)] = (sv, tpos, abs(la))
            out[int(e)] = np.array([(l, v[0], v[1]) for l, v in best.items()]).reshape(-1, 3)
        return out

    def road_obstacles(self, reach: float = 2.6) -> tuple[np.ndarray, np.ndarray]:
        """(lane, s) of walkers on the road within `reach` of where their path crosses a lane."""
        return _near_crossings(self.edge, self.pos, self._cross_start, self._cross_rows, reach)

    def update_pose(self):
        self.xy, self.yaw = _poses(self.edge, self.base, self.edge_len, self.pos, self.dir,
                                   self.cum, self.pts)

    @property
    def on_road(self) -> np.ndarray:
        return self.town.walk_edge_kind[self.edge] != SIDEWALK

    def step(self, dt: float, light_state: np.ndarray, vehicle_xy: np.ndarray | None = None):
        if vehicle_xy is None:
            vehicle_xy = np.zeros((0, 2))
        town = self.town
        self.pos, done = _walk(self.pos, self.dir, self.speed, dt, self.edge, self.edge_len,
                               town.walk_edge_kind, self.xy, self.yaw, vehicle_xy)
        for k in done:
            e = self.edge[k]
            node = town.walk_edges[e][1 if self.dir[k] > 0 else 0]
            self._arrive(k, e, node, light_state, vehicle_xy)
        _start_crossing(self.speed, self.speed_pref, self.edge, town.walk_edge_light,
                        light_state, self.xy, vehicle_xy)
        self.update_pose()

    def _arrive(self, k, e_from, node, light_state, vehicle_xy):
        town = self.town
        # jaywalkers still look first: no vehicle within JAYWALK_CLEAR_M
        clear = self._clear(town.walk_nodes[node], vehicle_xy, JAYWALK_CLEAR_M)
        options = [(e, d) for e, d in self.incident[node] if e != e_from]
        weights = []
        for e, _ in options:
            kind = town.walk_edge_kind[e]
            weights.append(1.0 if kind == SIDEWALK else 0.6 if kind == CROSSWALK else
                           (3.0 if self.jaywalker[k] and clear else 0.0))
        weights = np.asarray(weights)
        if not options or weights.sum() == 0:
            options, weights = [(e_from, -self.dir[k])], np.ones(1)
        e, d = options[self.rng.choice(len(options), p=weights / weights.sum())]
        self.edge[k], self.dir[k] = e, d
        self.pos[k] = 0.0 if d > 0 else self.edge_len[e]
        gate = town.walk_edge_light[e]
        wait = town.walk_edge_kind[e] == CROSSWALK and gate >= 0 and (
            light_state[gate] != RED or not self._clear(town.walk_nodes[node], vehicle_xy,
                                                         CROSSWALK_CLEAR_M))
        self.speed[k] = 0.0 if wait else self.speed_pref[k]

    @staticmethod
    def _clear(xy, vehicle_xy, radius) -> bool:
        """No vehicle within `radius` of xy (`vehicle_xy` (V, 2), possibly empty)."""
        return bool(_clear_of_vehicles(np.asarray(xy, np.float64).reshape(1, 2), vehicle_xy,
                                       radius)[0])


# per-step kernels (numba: a hundred walkers, where numpy's per-call overhead costs more than
# the arithmetic)

@njit(cache=True)
def _poses(edge, edge_base, edge_len, pos, direction, cum, pts):
    """Position and heading of each walker at `pos` along its edge's polyline (edges laid end
    to end in the global arc length `cum`, edge e from `edge_base[e]`); walking backwards turns
    the heading by pi."""
    n = len(pos)
    xy, yaw = np.empty((n, 2)), np.empty(n)
    for k in range(n):
        g = edge_base[edge[k]] + min(max(pos[k], 0.0), edge_len[edge[k]])
        i = min(max(np.searchsorted(cum, g, side="right") - 1, 0), len(cum) - 2)
        w = min(max((g - cum[i]) / max(cum[i + 1] - cum[i], 1e-9), 0.0), 1.0)
        xy[k, 0] = pts[i, 0] * (1 - w) + pts[i + 1, 0] * w
        xy[k, 1] = pts[i, 1] * (1 - w) + pts[i + 1, 1] * w
        yaw[k] = math.atan2(pts[i + 1, 1] - pts[i, 1], pts[i + 1, 0] - pts[i, 0]) + (
            0.0 if direction[k] > 0 else math.pi)
    return xy, yaw


@njit(cache=True)
def _walk(pos, direction, speed, dt, edge, edge_len, edge_kind, xy, yaw, vehicle_xy):
    """Every walker one step along its edge (a walker on the road pauses while a vehicle is
    closer than YIELD_M in front of it); returns the new positions and the walkers that
    reached the end of their edge."""
    new_pos = np.empty(len(pos))
    for k in range(len(pos)):
        v = speed[k]
        if v > 0 and edge_kind[edge[k]] != SIDEWALK and _vehicle_in_front(xy[k], yaw[k],
                                                                           vehicle_xy):
            v = 0.0
        new_pos[k] = pos[k] + direction[k] * v * dt
    done = np.flatnonzero((new_pos < 0) | (new_pos > edge_len[edge]))
    return new_pos, done


@njit(cache=True)
def _start_crossing(speed, speed_pref, edge, edge_light, light_state, xy, vehicle_xy):
    """Walkers waiting at a crosswalk set off (`speed` updated in place) once the road's light
    is red and no vehicle is within CROSSWALK_CLEAR_M of them."""
    for k in range(len(speed)):
        if (speed[k] == 0 and light_state[edge_light[edge[k]]] == RED
                and _clear_of_vehicles(xy[k:k + 1], vehicle_xy, CROSSWALK_CLEAR_M)[0]):
            speed[k] = speed_pref[k]


@njit(cache=True)
def _near_crossings(edge, pos, cross_start, cross_rows, reach):
    """(lane, s) of every lane crossing (rows of `cross_rows`: lane, s on the lane, distance
    along the edge) within `reach` of a walker's position on its edge, walker by walker.
    Sidewalks have no rows, so only walkers on the road yield any."""
    lane, s = [0 for _ in range(0)], [0.0 for _ in range(0)]   # empty, typed by numba
    for k in range(len(edge)):
        for r in range(cross_start[edge[k]], cross_start[edge[k] + 1]):
            if abs(cross_rows[r, 2] - pos[k]) < reach:
                lane.append(int(cross_rows[r, 0]))
                s.append(cross_rows[r, 1])
    return np.array(lane, np.int64), np.array(s, np.float64)


@njit(cache=True)
def _vehicle_in_front(xy, yaw, vehicle_xy):
    """Is a vehicle closer than YIELD_M ahead of a walker at `xy` heading `yaw`?"""
    c, s = math.cos(yaw), math.sin(yaw)
    for v in range(len(vehicle_xy)):
        dx, dy = vehicle_xy[v, 0] - xy[0], vehicle_xy[v, 1] - xy[1]
        if math.hypot(dx, dy) < YIELD_M and dx * c + dy * s > 0:
            return True
    return False


@njit(cache=True)
def _clear_of_vehicles(points, vehicle_xy, radius):
    """For each point: is every vehicle farther than `radius`?"""
    out = np.ones(len(points), np.bool_)
    for n in range(len(points)):
        for v in range(len(vehicle_xy)):
            if not math.hypot(vehicle_xy[v, 0] - points[n, 0],
                              vehicle_xy[v, 1] - points[n, 1]) > radius:
                out[n] = False
                break
    return out
