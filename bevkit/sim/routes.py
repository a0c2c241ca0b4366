"""Global plans (SPEC 6): a length-weighted planner over the lane graph, the dense 1 m route and
sparse target waypoints, in route mode (start to goal) and endless mode (keeps growing)."""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

from bevkit.sim.town import Town

LANE_CHANGE_COST = 25.0     # metres a lane change "costs" the planner
LANE_CHANGE_LENGTH = 12.0   # metres over which the dense route shifts lanes
TARGET_SPACING = 50.0       # sparse target waypoints at most this far apart


def plan_lanes(town: Town, start: int, goal: int) -> list[int]:
    """Dijkstra over lanes: successors cost their length, a change to a parallel lane costs
    LANE_CHANGE_COST. Returns the lane sequence from start to goal."""
    n = len(town.lanes)
    dist = np.full(n, np.inf)
    prev = np.full(n, -1)
    dist[start] = 0.0
    heap = [(0.0, start)]
    L = town.lanes.length
    while heap:
        d, u = heapq.heappop(heap)
        if u == goal:
            break
        if d > dist[u]:
            continue
        moves = [(v, L[v]) for v in town.successors[u]]
        for side in (town.left_of[u], town.right_of[u]):
            if side >= 0:
                moves.append((int(side), LANE_CHANGE_COST))
        for v, c in moves:
            if d + c < dist[v]:
                dist[v] = d + c
                prev[v] = u
                heapq.heappush(heap, (d + c, v))
    if not np.isfinite(dist[goal]):
        raise ValueError(f"{town.name}: no route from lane {start} to lane {goal}")
    seq = [goal]
    while seq[-1] != start:
        seq.append(int(prev[seq[-1]]))
    return seq[::-1]


def _dense(town: Town, seq: list[int], s_start: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense 1 m points along a lane sequence (with lateral moves), and each point's lane."""
    T = town.lanes
    pts, lanes = [], []
    i, s = 0, s_start
    carry = 0.0
    while i < len(seq):
        lane = seq[i]
        nxt = seq[i + 1] if i + 1 < len(seq) else -1
        lateral = nxt >= 0 and nxt in (town.left_of[lane], town.right_of[lane])
        L = T.length[lane]
        if lateral:
            # drive part of the way, then blend across to the parallel lane
            s_x = s + max(0.0, (L - s - LANE_CHANGE_LENGTH) * 0.4)
            ss = np.arange(s + carry, s_x, 1.0)
            if ss.size:
                p, _ = T.position(np.full(ss.size, lane), ss)
                pts.append(p)
                lanes.append(np.full(ss.size, lane))
            start = ss[-1] + 1.0 if ss.size else s + carry
            blend = np.arange(start, min(start + LANE_CHANGE_LENGTH, L), 1.0)
            if blend.size:
                w = ((blend - start) / LANE_CHANGE_LENGTH)[:, None]
                scale = T.length[nxt] / L
                pa, _ = T.position(np.full(blend.size, lane), blend)
                pb, _ = T.position(np.full(blend.size, nxt), blend * scale)
                pts.append(pa * (1 - w) + pb * w)
                lanes.append(np.where(w[:, 0] < 0.5, lane, nxt))
                s = (blend[-1] + 1.0) * scale
            else:
                s = start * T.length[nxt] / L
            carry = 0.0
            i += 1
            continue
        ss = np.arange(s + carry, L, 1.0)
        if ss.size:
            p, _ = T.position(np.full(ss.size, lane), ss)
            pts.append(p)
            lanes.append(np.full(ss.size, lane))
            carry = ss[-1] + 1.0 - L
        else:
            carry = s + carry - L
        s = 0.0
        i += 1
    return np.concatenate(pts), np.concatenate(lanes).astype(np.int64)


@dataclass
class Route:
    """The ego's global plan: dense points at 1 m, their lanes, and sparse targets."""

    town: Town
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    lanes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    target_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    lane_seq: list[int] = field(default_factory=list)

    @property
    def length(self) -> float:
        return float(len(self.points))

    def extend(self, seq: list[int], s_start: float = 0.0):
        """Append a lane sequence (its first lane continues the route's last)."""
        p, ln = _dense(self.town, seq, s_start)
        if len(self.points):
            # continue the 1 m spacing across the seam
            d = np.linalg.norm(p - self.points[-1], axis=1)
            p, ln = p[d > 0.5], ln[d > 0.5]
        base = len(self.points)
        self.points = np.concatenate([self.points, p]) if base else p
        self.lanes = np.concatenate([self.lanes, ln]) if base else ln
        self.lane_seq += list(seq)
        # sparse targets: every TARGET_SPACING m and where the route enters a junction
        idx = list(range(base, len(self.points), int(TARGET_SPACING)))
        enter = np.flatnonzero(self.town.is_connector[ln[1:]] & ~self.town.is_connector[ln[:-1]])
        idx += list(base + enter)
        idx = sorted(set(i for i in idx if i > (self.target_index[-1] if len(
            self.target_index) else -1)))
        if self.target_index.size:
            idx = [i for i in idx if i - self.target_index[-1] > 5]
        self.target_index = np.concatenate([self.target_index, np.asarray(idx, np.int64)])
        self.targets = self.points[self.target_index]


def random_goal(town: Town, rng: np.random.Generator, start: int) -> int:
    roads = np.flatnonzero(town.road_of_lane >= 0)
    while True:
        g = int(rng.choice(roads))
        if g != start:
            return g


def extend_random(route: Route, rng: np.random.Generator) -> None:
    """Append a plan to a random goal, starting from a successor of the route's last lane (the
    dense route already runs to that lane's end)."""
    town = route.town
    succ = town.successors[route.lane_seq[-1]]
    start = int(succ[rng.integers(len(succ))])
    seq = plan_lanes(town, start, random_goal(town, rng, start))
    route.extend(seq, 0.0)


def make_route(town: Town, rng: np.random.Generator, start_lane: int, start_s: float,
               min_length: float) -> Route:
    route = Route(town)
    route.extend(plan_lanes(town, start_lane, random_goal(town, rng, start_lane)), start_s)
    while route.length < min_length:
        extend_random(route, rng)
    return route
