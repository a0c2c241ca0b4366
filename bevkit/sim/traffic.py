"""NPC vehicles, vectorised in lane coordinates (SPEC 5).

Each NPC lives on a lane of the town's highway-env network at arc length `s`; its world pose is
the lane's geometry (`LaneTable.position`, sampled from highway-env's lanes). Longitudinal control
is highway-env's IDM (same formula and constants, vectorised); lane changes follow MOBIL's
safety and incentive rules on multi-lane roads. Junctions are entered under a grant: a connector
may be entered only when its light (if any) allows it, no conflicting connector is held, the
vehicle ahead on a diverging connector has moved on and the exit lane has room. That is how
NPCs stop for red and yellow lights, yield at unsignalised junctions and roundabouts, and keep
out of each other's way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from numba import njit

from bevkit.geometry import box_corners, quads_overlap
from bevkit.sim.town import GREEN, RED, YELLOW, Town

# highway-env's IDM constants (IDMVehicle), shared so both agree
ACC_MAX = IDMVehicle.COMFORT_ACC_MAX           # 3.0
DECEL_COMFORT = -IDMVehicle.COMFORT_ACC_MIN    # 5.0
TIME_WANTED = IDMVehicle.TIME_WANTED           # 1.5
DELTA = IDMVehicle.DELTA                       # 4.0
MIN_GAP = 2.5            # bumper-to-bumper standstill gap [m] (highway-env: 5 m for 5 m cars)
EMERGENCY_DECEL = 8.0
TURN_SPEED = 5.0         # speed cap on turning connectors [m/s]
RING_HOLD_M = 35.0       # a circulating vehicle holds this much ring ahead of it
GRANT_RANGE = 14.0       # a vehicle asks for its junction grant this close to the stop line
KEY = 1.0e5              # sort key stride per lane
WALKER_REAR_M = 1.0      # a walker on a lane is an obstacle from this far before its path
KINDS = (  # name, share, length range, width range, height
    ("car", 0.70, (4.0, 4.9), (1.75, 2.0), 1.5),
    ("van", 0.15, (5.0, 5.6), (2.0, 2.1), 2.2),
    ("truck", 0.10, (7.0, 9.0), (2.4, 2.55), 3.3),
    ("bicycle", 0.05, (1.8, 1.9), (0.6, 0.7), 1.7),
)
PALETTE = np.array([[30, 30, 30], [230, 230, 230], [60, 60, 200], [200, 80, 40], [40, 140, 60],
                    [150, 150, 150], [40, 180, 220], [120, 40, 120], [20, 60, 120],
                    [200, 200, 60]], np.uint8)


@njit(cache=True)
def idm_acceleration(v, v0, gap, dv, min_gap=MIN_GAP):
    """highway-env's IDM for one vehicle, with the gap measured bumper to bumper. The maxima are
    written as numpy's (`a if a > b else b`: on a tie the second argument, so signed zeros come
    out as they did when this was vectorised)."""
    v = v if v > 0.0 else 0.0
    r = v / (v0 if v0 > 1e-3 else 1e-3)
    free = ACC_MAX * (1.0 - r ** DELTA)
    brake = v * TIME_WANTED + v * dv / (2 * math.sqrt(ACC_MAX * DECEL_COMFORT))
    s_star = min_gap + (0.0 if 0.0 > brake else brake)
    q = s_star / (gap if gap > 1e-2 else 1e-2)
    return free - ACC_MAX * (q * q)


@dataclass
class Obstacles:
    """Things on lanes that NPCs must not run into: (lane, s of its rear, speed), and which of
    them are walkers (the rest is the ego)."""

    lane: np.ndarray
    s: np.ndarray
    speed: np.ndarray
    walker: np.ndarray

    @staticmethod
    def empty():
        return Obstacles(np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, bool))


class Traffic:
    def __init__(self, town: Town, n: int, rng: np.random.Generator, avoid_xy=None):
        self.town = town
        self.rng = rng
        T = town.lanes
        self.cap = self._speed_caps()
        on_ring = np.array([bool(town.road_of_lane[i] < 0 and not town.is_connector[i]
                                 and town.lanes.index[i][0].startswith("ring:"))
                            for i in range(len(T))])
        # first successor of every lane (-1: none), looked up every step
        self._succ0 = np.array([succ[0] if succ else -1 for succ in town.successors], np.int64)
        # and the first predecessor (a connector's approach lane)
        self._pred0 = np.array([pred[0] if pred else -1 for pred in town.predecessors], np.int64)
        # connector -> lanes it must not share with, and connectors leaving the same lane, flat
        self._conflicts = _flatten(town.conflicts)
        self._siblings = _flatten(town.siblings)
        ring_entry = np.array([bool(town.is_connector[i] and on_ring[town.successors[i][0]])
                               for i in range(len(T))])
        # vehicles on these hold the ring ahead of them (`_held`)
        self._circulating = on_ring | ring_entry
        self._successors = _flatten(town.successors)
        kinds = rng.choice(len(KINDS), size=n, p=[k[1] for k in KINDS])
        self.kind = kinds.astype(np.int64)
        self.length = np.array([rng.uniform(*KINDS[k][2]) for k in kinds])
        self.width = np.array([rng.uniform(*KINDS[k][3]) for k in kinds])
        self.height = np.array([KINDS[k][4] for k in kinds], float)
        self.colour = PALETTE[rng.integers(0, len(PALETTE), n)]
        self.v0 = np.where(self.kind == 3, 4.5, rng.uniform(0.8, 1.0, n) * T.speed_limit.max())
        self.lane, self.s = self._spawn(n, avoid_xy)
        self.speed = rng.uniform(0.3, 0.6, n) * np.minimum(self.v0, self.cap[self.lane])
        self.next = np.array([self._choose_next(l) for l in self.lane], np.int64).reshape(n)
        self.granted = np.zeros(n, bool)
        self.lat = np.zeros(n)
        self.accel = np.zeros(n)
        self.collision_pairs: set[tuple[int, int]] = set()
        self.collisions = 0
        self._pair_r2 = None      # (n, n) squared pair radii for `_count_collisions`
        self._lc_phase = rng.integers(0, 10, n)
        self._step_i = 0
        self.update_pose()

    # -- setup ---------------------------------------------------------------------------------
    def _speed_caps(self) -> np.ndarray:
        T, town = self.town.lanes, self.town
        cap = T.speed_limit.copy()
        for i in range(len(T)):
            h = T.heading[T.offsets[i]:T.offsets[i + 1]]
            turn = abs(float(np.angle(np.exp(1j * (h[-1] - h[0])))))
            if town.is_connector[i] and turn > math.radians(30):
                cap[i] = min(cap[i], TURN_SPEED)
            if town.road_of_lane[i] < 0 and not town.is_connector[i]:
                cap[i] = min(cap[i], 6.0)  # roundabout ring and bends
        return cap

    def _spawn(self, n, avoid_xy):
        town, T = self.town, self.town.lanes
        roads = np.flatnonzero(town.road_of_lane >= 0)
        w = T.length[roads] / T.length[roads].sum()
        lanes, ss = [], []
        tries = 0
        while len(lanes) < n:
            tries += 1
            if tries > 200 * max(n, 1):
                raise ValueError(f"{town.name}: could not place {n} vehicles; lower the density")
            l = int(self.rng.choice(roads, p=w))
            L = T.length[l]
            if L < 16:
                continue
            s = float(self.rng.uniform(6.0, L - 10.0))
            if any(ll == l and abs(sv - s) < 14.0 for ll, sv in zip(lanes, ss)):
                continue
            if avoid_xy is not None:
                p, _ = T.position(np.array([l]), np.array([s]))
                if np.linalg.norm(p[0] - avoid_xy) < 20.0:
                    continue
            lanes.append(l)
            ss.append(s)
        return np.asarray(lanes, np.int64).reshape(n), np.asarray(ss, float).reshape(n)

    def _choose_next(self, lane: int) -> int:
        succ = self.town.successors[lane]
        return int(succ[self.rng.integers(len(succ))]) if len(succ) > 1 else int(succ[0])

    # -- per step ------------------------------------------------------------------------------
    def update_pose(self):
        p, h = self.town.lanes.position(self.lane, self.s, self.lat)
        self.xy, self.yaw = p, h

    def step(self, dt: float, light_state: np.ndarray, extra: Obstacles,
             ego_lane: int = -1, ego_next: int = -1):
        town, T = self.town, self.town.lanes
        n = len(self.s)
        if n == 0:
            return
        L = self.length
        # 1. blockers: every vehicle's rear, plus the ego and pedestrians on the road, sorted
        # by (lane, s) into one key
        keys, b_lane, b_s, b_v, walker = _sorted_blockers(
            self.lane, self.s, L, self.speed, extra.lane, extra.s, extra.speed, extra.walker)
        nxt = self.next
        front = self.s + L / 2
        rem = T.length[self.lane] - front       # front bumper to the end of the lane
        gap, dv, queued = _leader_gaps(
            self.lane, self.s, front, rem, L, self.speed, self.lat, nxt, T.length,
            town.left_of, town.right_of, self._succ0, keys, b_s, b_v, walker)

        # merges: vehicles on different lanes heading into the same lane take turns; each
        # follows the rear of whoever is nearer to the merge point
        close = np.flatnonzero(rem < 40.0)
        if close.size > 1:
            # only vehicles that share their next lane with another can be in a merge group
            # (the groups, and the order within each, are those of all close vehicles)
            shared = np.bincount(nxt[close], minlength=len(T))[nxt[close]] >= 2
            groups: dict[int, list[int]] = {}
            for k in close[shared]:
                groups.setdefault(int(nxt[k]), []).append(int(k))
            for members in groups.values():
                if len(members) < 2 or len({int(self.lane[k]) for k in members}) < 2:
                    continue
                members.sort(key=lambda k: rem[k])
                for pos, j in enumerate(members[1:], 1):
                    lead = next((m for m in reversed(members[:pos])
                                 if self.lane[m] != self.lane[j]), None)
                    if lead is None:
                        continue
                    g = rem[j] - (rem[lead] + L[lead])
                    if g < gap[j]:
                        gap[j], dv[j] = g, self.speed[j] - self.speed[lead]

        # vehicles that just took a diverging connector still lead those behind them
        _diverged_leaders(self.lane, self.s, L, self.speed, nxt, rem, town.is_connector,
                          self._pred0, gap, dv)

        # 2. junction grants
        self._grants(rem, light_state, b_lane, b_s, ego_lane, ego_next, queued)

        # 3. IDM towards the tighter of the leader and the stop line
        self.accel, self.speed, self.s, self.lat = _idm_step(
            self.speed, self.s, self.lat, self.v0, self.cap, self.lane, nxt, rem, gap, dv,
            town.is_connector, self.granted, dt, 1.2 * dt)

        # 4. lane transitions
        over = self.s > T.length[self.lane]
        for k in np.flatnonzero(over):
            while self.s[k] > T.length[self.lane[k]]:
                self.s[k] -= T.length[self.lane[k]]
                self.lane[k] = self.next[k]
                self.next[k] = self._choose_next(self.lane[k])
                self.granted[k] = False
        # 5. lane changes, a tenth of the fleet per step
        self._step_i += 1
        self._lane_changes(b_lane, b_s, b_v)
        self.update_pose()
        self._count_collisions()

    def held_lanes(self) -> np.ndarray:
        """How many NPCs hold each lane (on it, granted into it, or circulating towards it)."""
        return self._holders(-1, -1)

    def _holders(self, ego_lane, ego_next):
        """Lanes currently held: occupied connectors/ring lanes, granted connectors."""
        return _held(self.lane, self.s, self.next, self.granted, self.town.lanes.length,
                     self._circulating, *self._successors, ego_lane, ego_next)

    def _grants(self, rem, light_state, b_lane, b_s, ego_lane, ego_next, queued):
        town = self.town
        li, lstate, can_stop, order = _grant_requests(
            town.light_of_lane, light_state, self.lane, self.next, self.speed, rem,
            town.is_connector, self.granted, queued)
        if len(order) == 0:
            return
        _grant(order, self.next, li, lstate, can_stop, *self._conflicts, *self._siblings,
               self.lane, self.s, self.length, self._succ0, b_lane, b_s, town.lanes.length,
               self._holders(ego_lane, ego_next), self.granted)

    def _lane_changes(self, b_lane, b_s, b_v):
        """MOBIL lane changes of a tenth of the fleet (the kernel decides; each decision reads
        only the vehicle's own state and the blockers, so they are applied afterwards, in
        order)."""
        town, T = self.town, self.town.lanes
        for k, target, s_t, sign in zip(*_lane_change_decisions(
                self._lc_phase, self._step_i % 10, self.kind, self.lane, self.s, self.lat,
                self.length, self.v0, self.speed, self.accel, self.cap, town.road_of_lane,
                town.left_of, town.right_of, T.length, b_lane, b_s, b_v)):
            self.lane[k] = target
            self.s[k] = s_t
            self.lat[k] = -sign * 3.5
            self.next[k] = self._choose_next(target)
            self.granted[k] = False

    def _count_collisions(self):
        if len(self.s) < 2:
            return
        if self._pair_r2 is None or len(self._pair_r2) != len(self.s):
            # lengths never change: the pair radii are made once
            r = (self.length[:, None] + self.length[None, :]) / 2
            self._pair_r2 = r ** 2
        corners = box_corners(self.xy, self.yaw, self.length, self.width)
        now = set(_overlapping_pairs(self.xy, corners, self._pair_r2))
        self.collisions += len(now - self.collision_pairs)
        self.collision_pairs = now


def _flatten(rows: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Ragged rows -> (values, start of each row (len(rows) + 1)): row i is
    values[start[i]:start[i + 1]]."""
    start = np.zeros(len(rows) + 1, np.int64)
    np.cumsum([len(r) for r in rows], out=start[1:])
    return np.concatenate([np.asarray(r, np.int64) for r in rows] + [np.zeros(0, np.int64)]), start


@njit(cache=True)
def _grant(order, nxt, li, lstate, can_stop, conflicts, conflict_start, siblings, sibling_start,
           lane, s, length, succ0, b_lane, b_s, lane_length, held, granted):
    """Junction grants, vehicle by vehicle in `order`: a vehicle may enter its next lane (a
    connector c) unless its light is red (or yellow with room to stop), a lane conflicting
    with c is held, a vehicle is still at the start of a connector leaving the same lane, the
    exit lane's start is occupied or a vehicle is about to leave c. Each grant holds c for the
    vehicles after it (`held` and `granted` are updated in place)."""
    for k in order:
        c = nxt[k]
        if li[k] >= 0 and (lstate[k] == RED or (lstate[k] == YELLOW and can_stop[k])):
            continue
        if held[conflicts[conflict_start[c]:conflict_start[c + 1]]].any():
            continue
        sib = siblings[sibling_start[c]:sibling_start[c + 1]]
        blocked = False
        for v in range(len(lane)):  # near the start of a sibling connector, or about to leave c
            if ((s[v] < length[v] + 3.0 and (sib == lane[v]).any())
                    or (lane[v] == c and s[v] > lane_length[c] - 2.0)):
                blocked = True
                break
        for v in range(len(b_lane)):  # anyone at the start of the exit lane
            if blocked or (b_lane[v] == succ0[c] and b_s[v] < length[k] + 4.0):
                blocked = True
                break
        if not blocked:
            granted[k] = True
            held[c] += 1


@njit(cache=True)
def _held(lane, s, nxt, granted, lane_length, circulating, succ, succ_start, ego_lane, ego_next):
    """How many hold each lane: the vehicles on it, those granted into it, those circulating a
    roundabout towards it (a circulating vehicle holds every ring arc and exit within
    RING_HOLD_M ahead of it), and the ego on it or granted into it (-1: none)."""
    held = np.zeros(len(lane_length), np.int64)
    for k in range(len(lane)):
        held[lane[k]] += 1
        if granted[k]:
            held[nxt[k]] += 1
    for k in range(len(lane)):
        rem = lane_length[lane[k]] - s[k]
        if not (circulating[lane[k]] and rem < RING_HOLD_M):
            continue
        frontier, ahead_of = [nxt[k]], [rem]
        while len(frontier):
            c, ahead = frontier.pop(), ahead_of.pop()
            held[c] += 1
            if circulating[c] and ahead + lane_length[c] < RING_HOLD_M:
                for j in range(succ_start[c], succ_start[c + 1]):
                    frontier.append(succ[j])
                    ahead_of.append(ahead + lane_length[c])
    if ego_lane >= 0:
        held[ego_lane] += 1
        if ego_next >= 0:
            held[ego_next] += 1
    return held


@njit(cache=True)
def _grant_requests(light_of_lane, light_state, lane, nxt, speed, rem, is_connector, granted,
                    queued):
    """Revoke each unused grant whose light turned while stopping is comfortable (`granted`
    updated in place); then who asks for a grant this step: vehicles first in line near a
    connector they have no grant for (a vehicle queued behind another asks only once it is
    first: a grant held from behind the ego would make the ego yield to a car that waits for
    it, a deadlock). Returns each vehicle's light (-1: none), its state, whether it can stop,
    and the askers nearest first."""
    n = len(lane)
    li, lstate, can_stop = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.bool_)
    want = np.zeros(n, np.bool_)
    for k in range(n):
        li[k] = light_of_lane[lane[k]]
        lstate[k] = light_state[li[k]] if li[k] >= 0 else GREEN
        can_stop[k] = rem[k] > speed[k] * speed[k] / (2 * 3.0) + 1.0
        if lstate[k] != GREEN and can_stop[k] and li[k] >= 0:
            granted[k] = False
        reach = speed[k] * 2.5
        want[k] = (is_connector[nxt[k]] and not granted[k] and not queued[k]
                   and rem[k] < (GRANT_RANGE if GRANT_RANGE > reach else reach))
    asking = np.flatnonzero(want)
    return li, lstate, can_stop, asking[np.argsort(rem[asking], kind="mergesort")]


@njit(cache=True)
def _sorted_blockers(lane, s, length, speed, extra_lane, extra_s, extra_speed, extra_walker):
    """Every NPC's rear and the extra obstacles (the ego, walkers on the road) as blockers
    sorted by one key, lane * KEY + rear s + 50 (stable: ties keep NPCs first, in order).
    Returns (keys, lane, rear s, speed, walker?), each in key order."""
    n, m = len(lane), len(extra_lane)
    b_lane, b_s = np.empty(n + m, np.int64), np.empty(n + m)
    b_v, walker = np.empty(n + m), np.zeros(n + m, np.bool_)
    for k in range(n):
        b_lane[k], b_s[k], b_v[k] = lane[k], s[k] - length[k] / 2, speed[k]
    for k in range(m):
        b_lane[n + k], b_s[n + k], b_v[n + k] = extra_lane[k], extra_s[k], extra_speed[k]
        walker[n + k] = extra_walker[k]
    keys = b_lane * KEY + b_s + 50.0
    order = np.argsort(keys, kind="mergesort")
    return keys[order], b_lane[order], b_s[order], b_v[order], walker[order]


@njit(cache=True)
def _lane_change_decisions(phase, step_phase, kind, lane, s, lat, length, v0, speed, accel, cap,
                           road_of_lane, left_of, right_of, lane_length, b_lane, b_s, b_v):
    """Which vehicles change lane this step, MOBIL-style: those whose phase is due, on a road
    lane away from its ends, not mid change, not bicycles, try left then right. A change needs
    10 m free ahead and a new follower that need not brake hard (its gap 4 m + 1 s of its
    speed), and must gain more than 0.4 m/s2 of IDM acceleration (a 0.1 bias to the right).
    Returns (vehicle, target lane, s on it, +1 left / -1 right) of each change, in order."""
    ks, targets = [0 for _ in range(0)], [0 for _ in range(0)]     # empty, typed by numba
    s_ts, signs = [0.0 for _ in range(0)], [0.0 for _ in range(0)]
    for k in range(len(lane)):
        if not (phase[k] == step_phase and road_of_lane[lane[k]] >= 0 and s[k] > 10
                and s[k] < lane_length[lane[k]] - 35 and abs(lat[k]) < 0.1 and kind[k] != 3):
            continue
        half = length[k] / 2
        for target, sign in ((left_of[lane[k]], 1.0), (right_of[lane[k]], -1.0)):
            if target < 0:
                continue
            s_t = s[k] * lane_length[target] / lane_length[lane[k]]
            ahead, behind, v_behind, any_behind = math.inf, -math.inf, 0.0, False
            for j in range(len(b_lane)):
                if b_lane[j] != target:
                    continue
                rel = b_s[j] - s_t
                if rel > -half:
                    ahead = min(ahead, rel)
                elif not any_behind or rel > behind:   # the nearest behind, first on ties
                    behind, v_behind, any_behind = rel, b_v[j], True
            gap_ahead = ahead - half if ahead < math.inf else 1e3
            gap_behind = -behind - half - 5.0 if any_behind else 1e3
            if gap_ahead < 10 or gap_behind < 4 + v_behind * 1.0:
                continue  # MOBIL safety: the new follower must not brake hard
            target_v0 = cap[target] if cap[target] < v0[k] else v0[k]   # Python's min
            gain = (idm_acceleration(speed[k], target_v0, gap_ahead, 0.0)
                    - accel[k]) + (0.1 if sign < 0 else -0.1)  # keep-right bias
            if gain > 0.4:
                ks.append(k)
                targets.append(target)
                s_ts.append(s_t)
                signs.append(sign)
                break
    return ks, targets, s_ts, signs


@njit(cache=True)
def _first_blocker(keys, lane, s_from):
    """Index into the sorted blocker keys of the first blocker on `lane` beyond `s_from`, or
    -1 when there is none."""
    i = np.searchsorted(keys, lane * KEY + s_from + 50.0, side="right")
    return i if i < len(keys) and math.floor(keys[i] / KEY) == lane else -1


@njit(cache=True)
def _leader_gaps(lane, s, front, rem, length, speed, lat, nxt, lane_length, left_of, right_of,
                 succ0, keys, b_s, b_v, walker):
    """Each NPC's gap to what is in front of it (bumper to bumper, 1e3 when nothing is) and its
    speed over that, from the blockers sorted by key (lane * KEY + rear s + 50); and whether
    something stands between it and its stop line (queued). `front` is each NPC's front bumper
    (s), `rem` its distance to the end of its lane (`Traffic.step` uses both further on).

    On its own lane: vehicles and the ego from its own rear on (one cutting in beside it
    counts), walkers only from 0.5 m behind its front bumper: a walker beside the body is not in
    its path, and stopping for one deadlocks, since the walker waits for the vehicle in front
    of it (Town03 seed 3001 of endless-cpu: a truck and a walker, for minutes). Mid lane change,
    the lane being left still has its tail in it. Then the next lane, and the one after it
    (the next one may be a short connector)."""
    veh, walk = np.flatnonzero(~walker), np.flatnonzero(walker)
    veh_keys, walk_keys = keys[veh], keys[walk]
    gap, dv, queued = np.full(len(s), 1e3), np.zeros(len(s)), np.zeros(len(s), np.bool_)
    for k in range(len(s)):
        f = front[k]
        i = _first_blocker(veh_keys, lane[k], s[k] - length[k] / 2 + 1e-6)
        if i >= 0 and -length[k] < b_s[veh[i]] - f < gap[k]:
            gap[k], dv[k] = b_s[veh[i]] - f, speed[k] - b_v[veh[i]]
        i = _first_blocker(walk_keys, lane[k], f - 0.5 - WALKER_REAR_M)
        if i >= 0 and b_s[walk[i]] - f < gap[k]:
            gap[k], dv[k] = b_s[walk[i]] - f, speed[k] - b_v[walk[i]]
        queued[k] = gap[k] < rem[k]
        origin = right_of[lane[k]] if lat[k] < 0 else left_of[lane[k]]
        if abs(lat[k]) > 0.3 and origin >= 0:
            i = _first_blocker(keys, origin, s[k] - length[k] / 2 + 1e-6)
            if i >= 0 and -length[k] < b_s[i] - f < gap[k]:
                gap[k], dv[k] = b_s[i] - f, speed[k] - b_v[i]
        i = _first_blocker(keys, nxt[k], -1e3)
        if i >= 0 and rem[k] + b_s[i] < gap[k]:
            gap[k], dv[k] = rem[k] + b_s[i], speed[k] - b_v[i]
        i = _first_blocker(keys, succ0[nxt[k]], -1e3)
        if i >= 0 and rem[k] + lane_length[nxt[k]] + b_s[i] < gap[k]:
            gap[k], dv[k] = rem[k] + lane_length[nxt[k]] + b_s[i], speed[k] - b_v[i]
    return gap, dv, queued


@njit(cache=True)
def _diverged_leaders(lane, s, length, speed, nxt, rem, is_connector, pred0, gap, dv):
    """A vehicle near the start of a connector still leads the vehicles behind it on the
    connector's approach lane that go elsewhere: their gap to its rear, where that is tighter
    (`gap` and `dv` updated in place)."""
    for m in range(len(s)):
        if not (is_connector[lane[m]] and s[m] < length[m] + 5.0):
            continue
        src = pred0[lane[m]]
        for k in range(len(s)):
            if lane[k] == src and nxt[k] != lane[m]:
                g = rem[k] + s[m] - length[m] / 2
                if g < gap[k]:
                    gap[k], dv[k] = g, speed[k] - speed[m]


@njit(cache=True)
def _idm_step(speed, s, lat, v0, cap, lane, nxt, rem, gap, dv, is_connector, granted, dt,
              lat_step):
    """One step of every NPC's IDM, towards the tighter of its leader (`gap`, `dv`) and its
    stop line (when its next lane is a connector it has no grant for), under its lane's speed
    cap and slowing for the next lane's; and the fading lateral offset of a lane change.
    Returns new arrays (acceleration, speed, s, lateral offset). Minima and maxima are numpy's
    (`a if a < b else b`, `a if a > b else b`), so signed zeros are as before."""
    n = len(s)
    accel, speed_out, s_out, lat_out = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        c = cap[lane[k]]
        target = v0[k] if v0[k] < c else c
        r = rem[k] if rem[k] > 0.0 else 0.0
        c = cap[nxt[k]] + r * 0.35
        target = target if target < c else c
        g_stop = rem[k] - 0.5 if is_connector[nxt[k]] and not granted[k] else 1e3
        a = idm_acceleration(speed[k], target, gap[k], dv[k])
        b = idm_acceleration(speed[k], target, g_stop, speed[k])
        a = a if a < b else b
        a = a if a > -EMERGENCY_DECEL else -EMERGENCY_DECEL
        a = a if a < ACC_MAX else ACC_MAX
        accel[k] = a
        v = speed[k] + a * dt
        speed_out[k] = 0.0 if 0.0 > v else v
        s_out[k] = s[k] + speed_out[k] * dt
        sign = 1.0 if lat[k] > 0 else (-1.0 if lat[k] < 0 else 0.0)
        fade = abs(lat[k]) - lat_step
        lat_out[k] = sign * (0.0 if 0.0 > fade else fade)
    return accel, speed_out, s_out, lat_out


@njit(cache=True)
def _overlapping_pairs(xy, corners, r2):
    """Pairs (i, j), i < j, whose boxes overlap; only pairs whose centres are closer than
    sqrt(r2[i, j]) are tested."""
    pairs = [(0, 0) for _ in range(0)]   # an empty list of int pairs (numba types it)
    for i in range(len(xy)):
        for j in range(i + 1, len(xy)):
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            if dx * dx + dy * dy < r2[i, j] and quads_overlap(corners[i], corners[j]):
                pairs.append((i, j))
    return pairs
