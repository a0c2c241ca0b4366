"""The world step (SPEC 5): town, lights, NPC traffic, pedestrians, the ego, its route, sensors
and infractions, at 10 Hz. Same seed, same bytes out."""

from __future__ import annotations

import hashlib
import math

import numpy as np
from highway_env.road.road import Road as HighwayRoad
from numba import njit

from bevkit import BevkitError
from bevkit.config import Config, get_config
from bevkit.geometry import wrap_angle_scalar
from bevkit.sim.ego import EgoVehicle, Control
from bevkit.sim.infractions import InfractionMonitor
from bevkit.sim.layouts import get_town
from bevkit.sim.lights import LightCycles
from bevkit.sim.pedestrians import Pedestrians
from bevkit.sim.routes import extend_random, make_route
from bevkit.sim.sensors import Sensors, targets_in_ego
from bevkit.sim.state import Snapshot
from bevkit.sim.traffic import WALKER_REAR_M, Obstacles, Traffic
from bevkit.render.weather import preset, sample_weather
from bevkit.sim.town import GREEN

ROUTE_AHEAD_M = 80
ENDLESS_START_M = 1000.0
ENDLESS_EXTEND_BELOW_M = 100.0   # keeps the 80 m route channel full (SPEC 6 says 10 points)
N_TARGETS = 5
STARTS = ("anywhere", "before_light")
BEFORE_LIGHT_M = (25.0, 60.0)   # start this far before the stop line (capped by the lane)
LIGHT_CLOCK_S = 3600.0          # before_light: the light clock starts at a random time below


def resolve_density(town, cfg: Config, rng, training: bool) -> tuple[int, int]:
    lo, hi, ev = town.layout.vehicles
    plo, phi, pev = town.layout.pedestrians
    nv = cfg.sim.vehicles if cfg.sim.vehicles >= 0 else (
        int(rng.integers(lo, hi + 1)) if training else ev)
    npd = cfg.sim.pedestrians if cfg.sim.pedestrians >= 0 else (
        int(rng.integers(plo, phi + 1)) if training else pev)
    cap_v = int(town.lanes.length[town.road_of_lane >= 0].sum() / 40.0)
    cap_p = int(sum(np.linalg.norm(np.diff(ln, axis=0), axis=1).sum()
                    for ln in town.walk_edge_lines) / 2.0)
    if cfg.sim.vehicles < -1 or cfg.sim.pedestrians < -1:
        raise BevkitError("densities must be >= 0 (or -1 for the town's default)")
    if nv > cap_v:
        raise BevkitError(f"{town.name} holds at most {cap_v} vehicles (one per 40 m of lane); "
                          f"asked for {nv}. Lower sim.vehicles")
    if npd > cap_p:
        raise BevkitError(f"{town.name} holds at most {cap_p} pedestrians; asked for {npd}. "
                          "Lower sim.pedestrians")
    return nv, npd


class World:
    def __init__(self, town: str, cfg: Config | None = None, seed: int = 0,
                 training: bool = False, route_mode: str | None = None,
                 weather: str | None = None):
        self.cfg = cfg or get_config("cpu")
        self.town = get_town(town)
        self.training = training
        self.route_mode = route_mode or self.cfg.sim.route_mode
        if self.route_mode not in ("endless", "route"):
            raise BevkitError(f"unknown route mode '{self.route_mode}'; use endless or route")
        if self.cfg.sim.start not in STARTS:
            raise BevkitError(f"unknown sim.start '{self.cfg.sim.start}'; use one of "
                              f"{', '.join(STARTS)}")
        self.lights = LightCycles(self.town)
        self.weather_name = None if weather in (None, "random") else weather
        if self.weather_name:
            preset(self.weather_name)  # fail early on an unknown name
        self.reset(seed)

    # -- episode -------------------------------------------------------------------------------
    def reset(self, seed: int):
        cfg, town = self.cfg, self.town
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.dt = cfg.sim.dt
        nv, npd = resolve_density(town, cfg, self.rng, self.training)
        lane, s, self.light_clock_s = self._start_on_lane()
        p, h = town.lanes.position(np.array([lane]), np.array([s]))
        road = HighwayRoad(network=town.network, vehicles=[], np_random=None)
        self.ego = EgoVehicle(road, p[0].copy(), float(h[0]), 0.0, self._localise)
        self.ego.lane_id = lane
        road.vehicles.append(self.ego)
        if self.route_mode == "endless":
            self.route = make_route(town, self.rng, lane, s, ENDLESS_START_M)
        else:
            lo, hi = cfg.sim.route_length_m
            self.route = make_route(town, self.rng, lane, s, float(self.rng.uniform(lo, hi)))
            self.route.points = self.route.points[: int(hi)]
            self.route.lanes = self.route.lanes[: len(self.route.points)]
            keep = self.route.target_index < len(self.route.points)
            self.route.target_index = self.route.target_index[keep]
            self.route.targets = self.route.points[self.route.target_index]
        self.progress = 0            # index of the last passed dense route point
        self.traffic = Traffic(town, nv, self.rng, avoid_xy=p[0])
        self.peds = Pedestrians(town, npd, self.rng, cfg.sim.jaywalk_share)
        self.sensors = Sensors(town.geo, cfg.sim.gnss_sigma_m, self.rng)
        self.monitor = InfractionMonitor(town, cfg.sim.blocked_time_s, self.dt)
        self.light_state = self.lights.state(self.t + self.light_clock_s)
        # weather has its own random stream, so traffic does not depend on it
        self.weather_rng = np.random.default_rng([seed, 7])
        self.weather = (preset(self.weather_name) if self.weather_name
                        else sample_weather(self.weather_rng))
        self.events: list[dict] = []
        self._red_cache = None
        self.reading = self.sensors.read(self.ego.position, self.ego.heading, 0.0, self.dt)
        return self

    def _start_on_lane(self) -> tuple[int, float, float]:
        """The ego's start for sim.start: lane, arc length, and the light clock's offset (s)."""
        town, rng = self.town, self.rng
        if self.cfg.sim.start == "before_light" and len(town.stop_zone_lane):
            z = int(rng.integers(len(town.stop_zone_lane)))
            lane, line_s = int(town.stop_zone_lane[z]), float(town.stop_zone_s[z, 1])
            back = float(rng.uniform(BEFORE_LIGHT_M[0], min(BEFORE_LIGHT_M[1], line_s - 5.0)))
            clock_s = float(rng.uniform(0.0, LIGHT_CLOCK_S))
            return lane, max(1.0, line_s - back), clock_s
        # anywhere: a random road lane, away from its ends (a town without lights as well)
        roads = np.flatnonzero((town.road_of_lane >= 0) & (town.lanes.length > 30))
        lane = int(rng.choice(roads))
        return lane, float(rng.uniform(5.0, town.lanes.length[lane] - 20.0)), 0.0

    def _localise(self, xy, heading):
        lane, _, _, _ = self.town.lanes.localise(xy, heading)
        return lane

    # -- step ----------------------------------------------------------------------------------
    def step(self, control: Control) -> list[dict]:
        prev = self.ego.position.copy()
        self.ego.apply(control, self.dt, self.cfg.sim.substeps)
        self.t = round(self.t + self.dt, 6)
        self.light_state = self.lights.state(self.t + self.light_clock_s)
        self.weather = self.weather.drift(self.weather_rng, self.dt)
        self.peds.step(self.dt, self.light_state,
                       np.vstack([self.traffic.xy.reshape(-1, 2), self.ego.position[None]]))
        ego_lane, ego_next = self._ego_junction_lanes()
        self.traffic.step(self.dt, self.light_state, self._obstacles(), ego_lane, ego_next)
        self._advance_route()
        d_route = self.distance_to_route()
        events = self.monitor.check(
            self.t, prev, self.ego.position, self.ego.heading, self.ego.speed,
            self.ego.LENGTH, self.ego.WIDTH, self.traffic, self.peds, self.light_state,
            self._allowed_lanes(), d_route, self.ego.lane_id, self._waiting())
        self.events = events
        self.reading = self.sensors.read(self.ego.position, self.ego.heading, self.ego.speed,
                                         self.dt)
        return events

    def _ego_junction_lanes(self) -> tuple[int, int]:
        """The connector the ego is on, and the one it is about to enter along its route
        (within 15 m): NPCs treat both as held, so they yield to the ego there."""
        town = self.town
        lane = self.ego.lane_id
        on = lane if lane >= 0 and town.is_connector[lane] else -1
        ahead = self.route.lanes[self.progress: self.progress + 15]
        conn = ahead[town.is_connector[ahead]]
        nxt = int(conn[0]) if len(conn) and conn[0] != on else -1
        if nxt >= 0:  # only while its light lets it go: a car waiting at red holds nothing
            approach = town.predecessors[nxt][0]
            li = town.light_of_lane[approach]
            if li >= 0 and self.light_state[li] != GREEN:
                nxt = -1
        return on, nxt

    def _obstacles(self) -> Obstacles:
        """The ego and pedestrians on the road, as lane obstacles for NPCs."""
        T = self.town.lanes
        ln, s, _ = T.near(self.ego.position, 2.5)
        h = T.position(ln, s)[1] if len(ln) else np.zeros(0)
        return Obstacles(*_lane_obstacles(ln, s, h, float(self.ego.heading),
                                          float(self.ego.speed), self.ego.LENGTH / 2,
                                          *self.peds.road_obstacles()))

    def _advance_route(self):
        r = self.route
        if self.route_mode == "endless" and len(r.points) - self.progress < ENDLESS_EXTEND_BELOW_M:
            extend_random(r, self.rng)
        p = self.ego.position
        k, d = _nearest_point(r.points, self.progress, min(len(r.points), self.progress + 40),
                              float(p[0]), float(p[1]))
        if d < 4.0:
            self.progress = k

    def distance_to_route(self) -> float:
        r, p = self.route, self.ego.position
        return _nearest_point(r.points, max(0, self.progress - 5),
                              min(len(r.points), self.progress + 40), float(p[0]), float(p[1]))[1]

    def _allowed_lanes(self) -> np.ndarray:
        """Mask over the town's lanes: the route's lanes about the ego and their neighbours."""
        r = self.route
        lanes = r.lanes[max(0, self.progress - 20): self.progress + 60]
        mask = np.zeros(len(self.town.lanes), bool)
        mask[lanes] = True
        for side in (self.town.left_of[lanes], self.town.right_of[lanes]):
            mask[side[side >= 0]] = True
        return mask

    def held_crossing_ahead(self, within: int) -> int:
        """Route offset (metres from the last passed point) of the first junction connector
        within `within` metres that the ego has not entered yet, if NPCs hold a connector
        crossing it; -1 otherwise."""
        town = self.town
        ahead = self.route.lanes[self.progress: self.progress + within]
        conn = np.flatnonzero(town.is_connector[ahead])
        if conn.size and ahead[conn[0]] != self.ego.lane_id:
            conflicts = town.conflicts[int(ahead[conn[0]])]
            if conflicts.size and self.traffic.held_lanes()[conflicts].any():
                return int(conn[0])
        return -1

    def _waiting(self) -> bool:
        """Legitimately stopped: at a red light, behind a vehicle or pedestrian, or at a
        junction mouth while NPCs hold a connector crossing the ego's."""
        if self.affected_by_red():
            return True
        if self.held_crossing_ahead(10) >= 0:
            return True
        x, y, h = float(self.ego.position[0]), float(self.ego.position[1]), self.ego.heading
        return _any_in_front(self.traffic.xy.reshape(-1, 2), x, y, h) or _any_in_front(
            self.peds.xy.reshape(-1, 2), x, y, h)

    # -- observations --------------------------------------------------------------------------
    @property
    def route_completed_m(self) -> float:
        return float(self.progress)

    def affected_by_red(self) -> bool:
        # asked two or three times per step (the blocked rule, the snapshot, pipelines) for
        # the same pose and lights: remembered by their values
        key = (float(self.ego.position[0]), float(self.ego.position[1]),
               float(self.ego.heading), self.light_state.tobytes())
        if self._red_cache is None or self._red_cache[0] != key:
            self._red_cache = (key, self.monitor.affected_by_red(
                self.ego.position, self.ego.heading, self.light_state))
        return self._red_cache[1]

    def next_targets(self, n: int = N_TARGETS):
        """Next n sparse targets: local xy, GNSS, and ego-relative from GNSS + compass."""
        r = self.route
        ahead = np.flatnonzero(r.target_index > self.progress)[:n]
        local = r.targets[ahead]
        while len(local) < n:  # pad with the last one (route mode near the goal)
            local = np.concatenate([local, r.points[-1:]]) if len(local) == 0 else np.concatenate(
                [local, local[-1:]])
        gnss = self.town.geo.to_gnss(local)
        rel = targets_in_ego(self.town.geo, gnss, self.reading["gnss"], self.reading["compass"])
        return local, gnss, rel

    def snapshot(self) -> Snapshot:
        tr, pd, r = self.traffic, self.peds, self.route
        return Snapshot(
            t=self.t, ego_xy=self.ego.position.copy(), ego_yaw=float(self.ego.heading),
            ego_speed=float(self.ego.speed), ego_size=np.array([self.ego.LENGTH, self.ego.WIDTH]),
            veh_xy=tr.xy.copy(), veh_yaw=tr.yaw.copy(),
            veh_size=np.stack([tr.length, tr.width], -1), veh_height=tr.height.copy(),
            veh_colour=tr.colour.copy(), veh_kind=tr.kind.copy(), veh_speed=tr.speed.copy(),
            veh_braking=tr.accel < -0.5, ped_xy=pd.xy.copy(), ped_yaw=pd.yaw.copy(),
            ped_size=pd.size.copy(), ped_height=pd.height.copy(), ped_colour=pd.colour.copy(),
            light_state=self.light_state.copy(),
            route_xy=r.points[self.progress: self.progress + ROUTE_AHEAD_M + 1].copy(),
            affected_by_red=self.affected_by_red())

    def state_hash(self) -> str:
        h = hashlib.sha256()
        for a in (self.ego.position, np.array([self.ego.heading, self.ego.speed]),
                  self.traffic.xy, self.traffic.speed, self.peds.xy, self.light_state):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()


@njit(cache=True)
def _nearest_point(points, lo, hi, x, y):
    """The point of points[lo:hi] nearest to (x, y) (the first on ties) and its distance;
    (-1, inf) when the range is empty."""
    k, d = -1, math.inf
    for i in range(lo, hi):
        di = math.hypot(points[i, 0] - x, points[i, 1] - y)
        if di < d:
            k, d = i, di
    return k, d


@njit(cache=True)
def _lane_obstacles(lane, s, lane_heading, heading, speed, half_length, walk_lane, walk_s):
    """`Obstacles` (lane, rear s, speed, walker?) of the ego on each nearby lane it drives along
    (heading within 90 degrees of the lane's at its s) and of walkers on the road (from
    WALKER_REAR_M before their crossing)."""
    along = np.empty(len(lane), np.bool_)
    for k in range(len(lane)):
        along[k] = abs(wrap_angle_scalar(heading - lane_heading[k])) < math.pi / 2
    n = along.sum() + len(walk_lane)
    out_lane, out_s, out_v = np.empty(n, np.int64), np.empty(n), np.zeros(n)
    walker = np.ones(n, np.bool_)
    i = 0
    for k in range(len(lane)):
        if along[k]:
            out_lane[i], out_s[i], out_v[i], walker[i] = lane[k], s[k] - half_length, speed, False
            i += 1
    for k in range(len(walk_lane)):
        out_lane[i], out_s[i] = walk_lane[k], walk_s[k] - WALKER_REAR_M
        i += 1
    return out_lane, out_s, out_v, walker


@njit(cache=True)
def _any_in_front(xy, x, y, heading):
    """Is any point less than 12 m ahead of (x, y) along `heading` and within 2.5 m of that
    line?"""
    c, s = math.cos(heading), math.sin(heading)
    for k in range(len(xy)):
        dx, dy = xy[k, 0] - x, xy[k, 1] - y
        ahead, side = dx * c + dy * s, -dx * s + dy * c
        if 0 < ahead < 12 and abs(side) < 2.5:
            return True
    return False
