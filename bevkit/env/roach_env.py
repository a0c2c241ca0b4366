"""The privileged driving environment of the ROACH agent (SPEC 12), registered as
``bevkit/Roach-v0``.

Observation: ``{"bev": Box(0, 255, (C, H, W), uint8), "measurements": Box((M,), float32)}`` --
the ROACH 15-channel stack (SPEC 7) passed through an observation pipeline
(`bevkit.env.pipelines`), stored as uint8 (x255; every stack value, 120/255, 80/255, 170/255,
is exact in uint8); measurements throttle, steer, brake, gear/5, vx, vy (ego frame, m/s) of the
control applied in the step before.

Action: ``Box(-1, 1, (2,))`` = (acceleration, steer). acceleration >= 0 is throttle, < 0 is
brake (|a|); steer follows CARLA (+1 = right).

Reward (all weights 1; `reward_terms`): r_speed = 1 - |v - v_des| / 6 with
v_des = min(6, v_vehicle, v_pedestrian, v_light), each hazard term 6 * clip(d - d0, 0, 5) / 5,
d0 = 8 m (vehicle ahead), 6 m (pedestrian on the road ahead), 5 m (red or yellow light's stop
line ahead; with ``reward.junction_hazard`` also 5 m for the mouth of a junction connector
ahead while NPCs hold one crossing it); r_position = -lateral / 2; r_rotation = -|heading
error|; r_action = -0.1 when the steer changes by more than 0.01; r_terminal = -1 at any
termination, minus the ego speed for collisions and red-light runs.

Termination (training): any collision, a red-light run, lateral offset above 3.5 m and growing,
blocked (below 0.1 m/s for `sim.blocked_time_s`, 90 s, for any reason), a pedestrian box of the
BEV overlapping the ego's footprint. No time limit. ``info["reason"]`` names the termination.

Perception (``obs`` with ``pred_*`` steps): the env owns a `bevkit.env.perception.Perception`
that loads the checkpoints of ``models`` (a {kind: path} dict or ``simplebev=PATH,...`` string
over the defaults and ``$BEVKIT_MODELS``) at construction -- a missing or mismatched one is
refused there -- renders the cameras each step and records the models' latency
(``env.perception.mean_ms()``).

Evaluation mode (``training=False``, used by `bevkit.eval.drive`): collisions and red lights are
counted, not terminal; route deviation and the simulator's blocked event (which excuses waiting)
end the episode; ``max_steps`` truncates it; in route mode reaching the goal ends it.
"""

from __future__ import annotations

import functools
import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numba import njit

from bevkit import BevkitError
from bevkit.config import Config, get_config
from bevkit.env.pipelines import Pipeline
from bevkit.geometry import BevGrid, clip_scalar, wrap_angle_scalar
from bevkit.render.bev import BevRenderer, LayerHistory, colourise
from bevkit.sim.ego import Control
from bevkit.sim.layouts import TOWNS
from bevkit.sim.town import GREEN
from bevkit.sim.world import World

ENV_ID = "bevkit/Roach-v0"

V_MAX_DES = 6.0
D0_VEHICLE, D0_PEDESTRIAN, D0_LIGHT = 8.0, 6.0, 5.0
HAZARD_RAMP_M = 5.0
LOOKAHEAD_M = 30          # route points (1 m) searched for hazards
VEHICLE_CORRIDOR_M = 2.0  # an obstacle is "on the route" when its centre is this close to it
PED_CORRIDOR_M = 2.5
LATERAL_LIMIT_M = 3.5
STEER_CHANGE = 0.01

# termination reasons (codes are used by the PPO exploration loss)
REASONS = ("", "collision", "red_light", "off_route", "blocked", "pedestrian_bev",
           "route_deviation", "goal", "timeout")
REASON_CODE = {r: i for i, r in enumerate(REASONS)}

MEAS_LOW = np.array([0, -1, 0, 0, -1, -10], np.float32)
MEAS_HIGH = np.array([1, 1, 1, 1, 30, 10], np.float32)


@functools.lru_cache(maxsize=None)
def _renderer(town: str, size_px: int, px_per_m: float, light_range_m: float) -> BevRenderer:
    from bevkit.sim.layouts import get_town
    return BevRenderer(get_town(town), BevGrid(size_px, px_per_m), light_range_m)


# ---------------------------------------------------------------------------------------------
# geometry of the ego relative to its route, hazards, reward


def route_frame(world) -> tuple[float, float, float]:
    """(arc position along the dense route in metres, signed lateral offset (left +) in metres,
    heading error in radians) of the ego, by projection onto the route segments near
    `world.progress`."""
    pts = world.route.points
    lo, hi = max(0, world.progress - 5), min(len(pts), world.progress + 40)
    p = world.ego.position
    s, lat, h, on_segment = _route_projection(pts, lo, hi, float(p[0]), float(p[1]))
    if not on_segment:  # a one-point window (end of a finished route)
        return s, lat, 0.0
    return s, lat, wrap_angle_scalar(float(world.ego.heading) - h)


@njit(cache=True)
def _route_projection(pts, lo, hi, px, py):
    """`route_frame`'s projection of (px, py) onto the segments on either side of the route
    point of pts[lo:hi] nearest to it: (arc position, signed lateral offset, segment heading,
    True); the nearer segment wins unless the other is within 1e-9 m of it. A one-point window
    gives (its index, the distance to it, 0, False)."""
    k, d_min = lo, math.inf
    for i in range(lo, hi):
        ex, ey = pts[i, 0] - px, pts[i, 1] - py
        d2 = ex * ex + ey * ey
        if d2 < d_min:
            k, d_min = i, d2
    found, best_d, best_s, best_lat, best_h = False, 0.0, 0.0, 0.0, 0.0
    for a in (k - 1, k):
        if a < lo or a + 1 >= hi:
            continue
        sx, sy = pts[a + 1, 0] - pts[a, 0], pts[a + 1, 1] - pts[a, 1]
        l2 = sx * sx + sy * sy
        if l2 < 1e-9:
            continue
        t = ((px - pts[a, 0]) * sx + (py - pts[a, 1]) * sy) / l2
        t = 0.0 if 0.0 > t else t             # clip_scalar's order (Python's max, then min)
        t = 1.0 if 1.0 < t else t
        d = math.hypot(px - (pts[a, 0] + t * sx), py - (pts[a, 1] + t * sy))
        if not found or d < best_d - 1e-9:
            cross = sx * (py - pts[a, 1]) - sy * (px - pts[a, 0])
            found, best_d, best_s = True, d, a + t * math.sqrt(l2)
            best_lat, best_h = math.copysign(d, cross), math.atan2(sy, sx)
    if not found:
        return float(k), math.hypot(px - pts[k, 0], py - pts[k, 1]), 0.0, False
    return best_s, best_lat, best_h, True


def _obstacle_distance(world, s_ego: float, xy: np.ndarray, corridor: float) -> float:
    """Distance along the route from the ego to the nearest obstacle centre lying within
    `corridor` metres of the route ahead (inf when none)."""
    if len(xy) == 0:
        return math.inf
    pts = world.route.points
    i0 = int(math.floor(s_ego))
    ahead = pts[i0: i0 + LOOKAHEAD_M + 1]
    if len(ahead) < 2:
        return math.inf
    ego = world.ego.position
    return _nearest_ahead(np.asarray(xy, np.float64), float(ego[0]), float(ego[1]), ahead, i0,
                          float(s_ego), (LOOKAHEAD_M + corridor + 2) ** 2, corridor ** 2)


@njit(cache=True)
def _nearest_ahead(xy, ego_x, ego_y, ahead, i0, s_ego, reach2, corridor2):
    """`_obstacle_distance`'s search: each obstacle within sqrt(reach2) of the ego is placed at
    its nearest route point of `ahead` (the first on ties; route points are 1 m apart from
    index i0), and counts when that point is within sqrt(corridor2) of it and ahead of s_ego."""
    best = math.inf
    for k in range(len(xy)):
        dx, dy = xy[k, 0] - ego_x, xy[k, 1] - ego_y
        if not dx * dx + dy * dy < reach2:
            continue
        j_min, d_min = 0, math.inf
        for j in range(len(ahead)):
            ex, ey = xy[k, 0] - ahead[j, 0], xy[k, 1] - ahead[j, 1]
            d = ex * ex + ey * ey
            if d < d_min:
                j_min, d_min = j, d
        along = (i0 + j_min) - s_ego
        if d_min < corridor2 and 0 < along < best:
            best = along
    return best


def light_distance(world, s_ego: float) -> float:
    """Distance along the route to the stop line of the first signalised approach ahead, when
    its light is red or yellow (inf otherwise)."""
    return _light_ahead(world.route.lanes, world.route.points, int(math.floor(s_ego)),
                        float(s_ego), world.town.light_of_lane, world.light_state,
                        world.town.stop_line_mid)


@njit(cache=True)
def _light_ahead(route_lanes, route_points, i0, s_ego, light_of_lane, light_state, stop_mid):
    """`light_distance`: the first route lane within LOOKAHEAD_M with a light; when that light
    is not green, the route offset of the route point nearest its stop line's middle (within
    3 m, among the next LOOKAHEAD_M + 5), if that is ahead of s_ego."""
    light = -1
    for i in range(i0, min(len(route_lanes), i0 + LOOKAHEAD_M + 1)):
        if light_of_lane[route_lanes[i]] >= 0:
            light = light_of_lane[route_lanes[i]]
            break
    if light < 0 or light_state[light] == GREEN:
        return math.inf
    j, d2_min = -1, math.inf
    for i in range(i0, min(len(route_points), i0 + LOOKAHEAD_M + 6)):
        dx, dy = route_points[i, 0] - stop_mid[light, 0], route_points[i, 1] - stop_mid[light, 1]
        d2 = dx * dx + dy * dy
        if d2 < d2_min:
            j, d2_min = i, d2
    if j < 0 or d2_min > 9.0:
        return math.inf
    d = j - s_ego
    return d if d > 0 else math.inf


def junction_distance(world, s_ego: float) -> float:
    """Distance along the route to the mouth of the first junction connector ahead that the ego
    has not entered, while NPCs hold a connector crossing it (`World.held_crossing_ahead`, the
    autopilot's rule for waiting at a junction); inf otherwise."""
    k = world.held_crossing_ahead(LOOKAHEAD_M)
    if k < 0:
        return math.inf
    d = world.progress + k - s_ego
    return float(d) if d > 0 else math.inf


def hazard_distances(world, s_ego: float | None = None, junction: bool = False) -> dict:
    """Route distances to the hazards of the reward's desired speed; "junction" is inf unless
    ``junction`` (the ``reward.junction_hazard`` option)."""
    if s_ego is None:
        s_ego = route_frame(world)[0]
    peds = world.peds
    on_road = peds.xy[np.asarray(peds.on_road, bool)] if len(peds.xy) else peds.xy
    return {"vehicle": _obstacle_distance(world, s_ego, world.traffic.xy, VEHICLE_CORRIDOR_M),
            "pedestrian": _obstacle_distance(world, s_ego, on_road, PED_CORRIDOR_M),
            "light": light_distance(world, s_ego),
            "junction": junction_distance(world, s_ego) if junction else math.inf}


def hazard_speed(d: float, d0: float) -> float:
    """6 * clip(d - d0, 0, 5) / 5."""
    if not math.isfinite(d):
        return V_MAX_DES
    return V_MAX_DES * clip_scalar(d - d0, 0.0, HAZARD_RAMP_M) / HAZARD_RAMP_M


def desired_speed(hazards: dict) -> float:
    return min(V_MAX_DES, hazard_speed(hazards["vehicle"], D0_VEHICLE),
               hazard_speed(hazards["pedestrian"], D0_PEDESTRIAN),
               hazard_speed(hazards["light"], D0_LIGHT),
               hazard_speed(hazards["junction"], D0_LIGHT))


def reward_terms(world, steer: float, prev_steer: float, reason: str = "",
                 frame: tuple | None = None, junction: bool = False) -> dict:
    """Every reward term of SPEC 12 for the world's current state (after a step);
    ``junction``: the ``reward.junction_hazard`` option."""
    s, lat, herr = frame if frame is not None else route_frame(world)
    hz = hazard_distances(world, s, junction)
    v_des = desired_speed(hz)
    v = float(world.ego.speed)
    terms = {"r_speed": 1.0 - abs(v - v_des) / V_MAX_DES,
             "r_position": -abs(lat) / 2.0,
             "r_rotation": -abs(herr),
             "r_action": -0.1 if abs(steer - prev_steer) > STEER_CHANGE else 0.0,
             "r_terminal": 0.0}
    if reason:
        terms["r_terminal"] = -1.0 - (v if reason in ("collision", "red_light") else 0.0)
    terms["v_des"] = v_des
    return terms


def action_to_control(action) -> Control:
    acc, steer = float(action[0]), float(action[1])
    acc, steer = clip_scalar(acc, -1, 1), clip_scalar(steer, -1, 1)
    return Control(steer, acc if acc >= 0 else 0.0, -acc if acc < 0 else 0.0)


def measurements(world) -> np.ndarray:
    ego = world.ego
    c = ego.control
    beta = math.atan(0.5 * math.tan(ego.steering_angle))
    v = float(ego.speed)
    m = np.array([c.throttle, c.steer, c.brake, ego.gear / 5.0, v * math.cos(beta),
                  v * math.sin(beta)], np.float32)
    return np.clip(m, MEAS_LOW, MEAS_HIGH)


# ---------------------------------------------------------------------------------------------


class RoachEnv(gym.Env):
    """ROACH's training environment on bevkit's simulator (see the module docstring).

    Per reset: a town (uniform over `towns`), a world seed, densities (the town's training
    range when `training`, else its evaluation value, unless `vehicles`/`pedestrians` are set)
    and a weather, all drawn from the env's seeded generator. ``reset(options=...)`` may fix any
    of ``town, seed, vehicles, pedestrians, weather, route_mode, max_steps, route_length_m``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, preset: str = "cpu", obs: str = "privileged", towns=None,
                 training: bool = True, route_mode: str = "endless", max_steps: int | None = None,
                 overrides: list[str] | None = None, cfg: Config | None = None,
                 render_mode: str | None = None, expert: bool = False, models=None):
        self.cfg = cfg or get_config(preset, overrides)
        # expert=True: info["expert_action"] holds the autopilot's action for the returned
        # observation (the label of the imitation warm start, `bevkit.train.ppo`)
        self.expert = bool(expert)
        self._pilot = None
        self.preset = self.cfg.preset
        self.pipeline = Pipeline(obs)
        # model-backed pipelines (pred_*): the perception models, loaded (and a missing or
        # mismatched checkpoint refused) here, before any episode (`bevkit.env.perception`)
        self.perception = None
        if self.pipeline.model_kinds:
            from bevkit.env.perception import Perception
            self.perception = Perception(self.pipeline.model_kinds, self.cfg, models,
                                         pipeline=self.pipeline.spec)
        self.towns = list(towns) if towns else list(TOWNS)
        for t in self.towns:
            if t not in TOWNS:
                raise BevkitError(f"unknown town '{t}'; choose from {', '.join(TOWNS)}")
        self.training = training
        self.route_mode = route_mode
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.grid = BevGrid(self.cfg.bev.size_px, self.cfg.bev.px_per_m)
        n = self.grid.size_px
        self.observation_space = spaces.Dict({
            "bev": spaces.Box(0, 255, (self.pipeline.n_channels, n, n), np.uint8),
            "measurements": spaces.Box(
                np.concatenate([MEAS_LOW, np.zeros(self.pipeline.n_measurements - 6)]).astype(
                    np.float32),
                np.concatenate([MEAS_HIGH, np.ones(self.pipeline.n_measurements - 6)]).astype(
                    np.float32), dtype=np.float32)})
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        xy = self.grid.cell_centres_ego()
        from bevkit.sim.ego import EGO_LENGTH, EGO_WIDTH
        self._ego_mask = (np.abs(xy[..., 0]) <= EGO_LENGTH / 2) & (np.abs(xy[..., 1]) <=
                                                                     EGO_WIDTH / 2)
        self.history = LayerHistory()
        self.world = None
        self._layers = None

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        o = dict(options or {})
        rng = self.np_random
        town = o.get("town") or self.towns[int(rng.integers(len(self.towns)))]
        wseed = int(o["seed"]) if "seed" in o else int(rng.integers(2 ** 31 - 1))
        cfg = self.cfg
        extra = []
        if "vehicles" in o:
            extra.append(f"sim.vehicles={int(o['vehicles'])}")
        if "pedestrians" in o:
            extra.append(f"sim.pedestrians={int(o['pedestrians'])}")
        if "route_length_m" in o:
            lo, hi = o["route_length_m"]
            extra.append(f"sim.route_length_m={lo},{hi}")
        if extra:
            from bevkit.config import apply_override, from_dict
            cfg = from_dict(self.cfg.to_dict())
            for e in extra:
                apply_override(cfg, e)
        self.episode_max_steps = o.get("max_steps", self.max_steps)
        self.world = World(town, cfg, seed=wseed, training=self.training,
                           route_mode=o.get("route_mode", self.route_mode),
                           weather=o.get("weather"))
        self.renderer = _renderer(town, self.grid.size_px, self.grid.px_per_m,
                                  cfg.sim.light_range_m)
        self.steps = 0
        self.still_steps = 0
        self.prev_steer = 0.0
        self.prev_abs_lat = abs(route_frame(self.world)[1])
        self.history.reset()
        if self.expert:
            from bevkit.data.autopilot import Autopilot
            self._pilot = Autopilot(cfg)
        obs = self._observe()
        return obs, self._info([], "", {})

    def step(self, action):
        w = self.world
        control = action_to_control(action)
        events = w.step(control)
        self.steps += 1
        frame = route_frame(w)
        obs = self._observe()
        reason = self._termination(events, frame)
        terms = reward_terms(w, control.steer, self.prev_steer, reason, frame,
                             self.cfg.reward.junction_hazard)
        self.prev_steer = control.steer
        self.prev_abs_lat = abs(frame[1])
        reward = (terms["r_speed"] + terms["r_position"] + terms["r_rotation"]
                  + terms["r_action"] + terms["r_terminal"])
        terminated = bool(reason) and reason != "timeout"
        truncated = reason == "timeout"
        return obs, float(reward), terminated, truncated, self._info(events, reason, terms)

    def render(self):
        if self._layers is None:
            return None
        ego = self.world.ego
        return colourise(self._layers, self.grid, (ego.LENGTH, ego.WIDTH))[..., ::-1].copy()

    def observe(self) -> dict:
        """The observation of the world's current state, for a caller that steps `world`
        itself (`bevkit.data.drivers.AgentDriver`, an agent driving `bevkit collect`). It pushes
        one frame of layer history: call it once per world step."""
        return self._observe()

    # -- internals -----------------------------------------------------------------------------
    def _observe(self) -> dict:
        snap = self.world.snapshot()
        self._snap = snap
        layers = self.renderer.layers(snap)
        self._layers = layers
        self.history.push(layers)
        if self.pipeline.spec == "privileged" and self.perception is None:
            # the stack as is: built in uint8 straight away (the same bytes as the float path
            # below, a fraction of the cost)
            return {"bev": self.history.stack_u8(), "measurements": measurements(self.world)}
        stack = self.history.stack()
        if self.perception is not None:
            self.perception.new_frame(self.world, snap)
        bev, meas = self.pipeline(stack, measurements(self.world), self)
        return {"bev": (bev * 255.0 + 0.5).astype(np.uint8), "measurements": meas}

    def _termination(self, events, frame) -> str:
        w = self.world
        types = {e["type"] for e in events}
        if self.training:
            if types & {"collision_vehicle", "collision_pedestrian", "collision_static"}:
                return "collision"
            if "red_light" in types:
                return "red_light"
            lat = abs(frame[1])
            if lat > LATERAL_LIMIT_M and lat > self.prev_abs_lat:
                return "off_route"
            self.still_steps = self.still_steps + 1 if w.ego.speed < 0.1 else 0
            if self.still_steps * w.dt >= w.cfg.sim.blocked_time_s - 1e-9:
                return "blocked"
            if (self._layers[5] & self._ego_mask).any():
                return "pedestrian_bev"
            if "route_deviation" in types:
                return "route_deviation"
        else:
            if "route_deviation" in types:
                return "route_deviation"
            if "blocked" in types:
                return "blocked"
            if w.route_mode == "route" and w.progress >= len(w.route.points) - 3:
                return "goal"
        if self.episode_max_steps is not None and self.steps >= self.episode_max_steps:
            return "timeout"
        return ""

    def _info(self, events, reason, terms) -> dict:
        w = self.world
        info = {"town": w.town.name, "reason": REASON_CODE[reason],
                "route_completed_m": float(w.progress), "driven_m": float(w.monitor.driven_m),
                "outside_m": float(w.monitor.outside_m), "speed": float(w.ego.speed)}
        if events:
            info["events"] = events
        if terms:
            info.update({k: float(v) for k, v in terms.items()})
        if self.expert:
            c = self._pilot(w)
            info["expert_action"] = np.array([c.throttle - c.brake, c.steer], np.float32)
        return info


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="bevkit.env.roach_env:RoachEnv")


def make_env(**kwargs):
    """A factory for gymnasium's vector envs: ``SyncVectorEnv([make_env(preset='tiny')] * 2)``."""
    def thunk():
        return RoachEnv(**kwargs)
    return thunk
