"""The ROACH environment (issue 7): spaces, reward terms on scripted states, terminations,
observation pipelines, gymnasium's checker and vector envs."""

import math

import gymnasium as gym
import numpy as np
import pytest

from bevkit import BevkitError
from bevkit.env import ENV_ID
from bevkit.env.pipelines import Pipeline, check_compatible, gaussian_heatmap
from bevkit.env.roach_env import (REASON_CODE, RoachEnv, _obstacle_distance, desired_speed,
                                  hazard_distances, hazard_speed, junction_distance,
                                  light_distance, make_env, reward_terms, route_frame)
from bevkit.sim.town import GREEN, RED, YELLOW

TINY = dict(preset="tiny", towns=["Town01"], overrides=["sim.vehicles=0", "sim.pedestrians=0"])


@pytest.fixture(scope="module")
def env():
    e = RoachEnv(**TINY)
    e.reset(seed=3)
    return e


def place(env, k, lateral=0.0, speed=6.0):
    """Put the ego on dense route point k (offset `lateral` m to the left), along the route."""
    w = env.world
    pts = w.route.points
    d = pts[k + 1] - pts[k]
    h = math.atan2(d[1], d[0])
    w.ego.position = pts[k] + lateral * np.array([-math.sin(h), math.cos(h)])
    w.ego.heading = h
    w.ego.speed = speed
    w.progress = k
    w.light_state[:] = GREEN


def first_light_index(w):
    """A dense route index 12 m before the first signalised stop line along the route."""
    li = w.town.light_of_lane[w.route.lanes]
    for j in np.flatnonzero(li >= 0):
        light = int(li[j])
        mid = np.asarray(w.town.lights[light].stop_line, float).mean(0)
        d = np.hypot(*(w.route.points - mid).T)
        k = int(d.argmin())
        if d[k] < 3 and k > 20:
            return light, k
    pytest.skip("no signalised approach on this route")


def test_spaces_and_registration():
    e = gym.make(ENV_ID, **TINY)
    obs, info = e.reset(seed=0)
    assert obs["bev"].shape == (15, 48, 48) and obs["bev"].dtype == np.uint8
    assert obs["measurements"].shape == (6,)
    assert e.observation_space.contains(obs)
    assert e.action_space.shape == (2,) and float(e.action_space.low[0]) == -1.0
    e.close()


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env
    check_env(RoachEnv(**TINY), skip_render_check=True)


def test_reward_on_route_at_desired_speed(env):
    place(env, 30)
    t = reward_terms(env.world, 0.0, 0.0)
    assert t["v_des"] == 6.0
    assert t["r_speed"] == pytest.approx(1.0)
    assert t["r_position"] == pytest.approx(0.0, abs=1e-6)
    assert t["r_rotation"] == pytest.approx(0.0, abs=1e-6)
    assert t["r_action"] == 0.0 and t["r_terminal"] == 0.0


def test_reward_one_metre_off_and_heading_error(env):
    place(env, 30, lateral=1.0)
    assert route_frame(env.world)[1] == pytest.approx(1.0, abs=1e-6)   # left is positive
    assert reward_terms(env.world, 0, 0)["r_position"] == pytest.approx(-0.5, abs=1e-6)
    place(env, 30)
    env.world.ego.heading += 0.3
    assert reward_terms(env.world, 0, 0)["r_rotation"] == pytest.approx(-0.3, abs=1e-6)
    place(env, 30, speed=3.0)
    assert reward_terms(env.world, 0, 0)["r_speed"] == pytest.approx(0.5)


def test_red_light_five_metres_ahead_means_stop(env):
    w = env.world
    light, k = first_light_index(w)
    place(env, k - 5)
    w.light_state[light] = RED
    assert light_distance(w, route_frame(w)[0]) == pytest.approx(5.0, abs=0.6)
    assert reward_terms(w, 0, 0)["v_des"] == pytest.approx(0.0, abs=0.7)
    place(env, k - 5)
    w.light_state[light] = YELLOW                 # yellow counts too
    assert desired_speed(hazard_distances(w)) < 0.7
    place(env, k - 5)                             # green: no hazard
    assert desired_speed(hazard_distances(w)) == 6.0
    place(env, k - 20)
    w.light_state[light] = RED                    # far away: full speed
    assert desired_speed(hazard_distances(w)) == 6.0


def first_crossed_connector(w, unsignalised=False):
    """Dense route index of the mouth of the first junction connector on the route (past 20 m)
    that has conflicting connectors (and no light, if `unsignalised`), and one of those."""
    town = w.town
    for j in range(21, len(w.route.lanes)):
        lane, before = int(w.route.lanes[j]), int(w.route.lanes[j - 1])
        if town.is_connector[lane] and not town.is_connector[before] and \
                town.conflicts[lane].size and not (unsignalised and
                                                   town.light_of_lane[before] >= 0):
            return j, int(town.conflicts[lane][0])
    pytest.skip("no crossed junction connector on this route")


def test_junction_hazard_option(env, monkeypatch):
    w = env.world
    k, other = first_crossed_connector(w)
    held = np.zeros(len(w.town.lanes), np.int64)
    monkeypatch.setattr(w.traffic, "held_lanes", lambda: held)
    place(env, k - 6)
    s = route_frame(w)[0]
    assert junction_distance(w, s) == math.inf            # nobody holds a crossing connector
    held[other] = 1
    assert junction_distance(w, s) == pytest.approx(6.0, abs=1e-9)
    # SPEC 12's reward ignores it; the option stops the ego 5 m before the mouth, like a red light
    assert reward_terms(w, 0, 0)["v_des"] == 6.0
    assert hazard_distances(w, s)["junction"] == math.inf
    assert reward_terms(w, 0, 0, junction=True)["v_des"] == pytest.approx(1.2, abs=1e-9)
    place(env, k - 5)
    assert reward_terms(w, 0, 0, junction=True)["v_des"] == pytest.approx(0.0, abs=1e-9)
    place(env, k - 25)                                     # beyond the look-ahead: full speed
    assert reward_terms(w, 0, 0, junction=True)["v_des"] == 6.0
    place(env, k + 1)                                      # on the connector: nothing to wait for
    monkeypatch.setattr(w.ego, "lane_id", int(w.route.lanes[k + 1]))
    assert junction_distance(w, route_frame(w)[0]) == math.inf


@pytest.mark.parametrize("option", [False, True])
def test_junction_hazard_reaches_the_env_reward(option, monkeypatch):
    """Through `RoachEnv.step`: the ego 5 m before a junction whose crossing connectors are held
    is asked to stop only with ``reward.junction_hazard=true`` (set by a config override)."""
    e = RoachEnv(**{**TINY, "towns": ["Town03"], "overrides": TINY["overrides"] + [
        f"reward.junction_hazard={str(option).lower()}"]})
    e.reset(seed=0)
    assert e.cfg.reward.junction_hazard is option
    w = e.world
    k, _ = first_crossed_connector(w, unsignalised=True)   # the lights change in a step
    monkeypatch.setattr(w.traffic, "held_lanes", lambda: np.ones(len(w.town.lanes), np.int64))
    place(e, k - 5, speed=0.0)
    info = e.step(np.array([-1.0, 0.0], np.float32))[-1]
    assert info["v_des"] == (pytest.approx(0.0, abs=0.7) if option else 6.0)


def test_hazard_ramp_and_obstacles(env):
    assert hazard_speed(8.0, 8.0) == 0.0 and hazard_speed(13.0, 8.0) == 6.0
    assert hazard_speed(10.5, 8.0) == pytest.approx(3.0)
    assert hazard_speed(math.inf, 6.0) == 6.0
    place(env, 30)
    w = env.world
    car = w.route.points[40][None]
    assert _obstacle_distance(w, route_frame(w)[0], car, 2.0) == pytest.approx(10.0, abs=0.01)
    behind = w.route.points[20][None]
    assert _obstacle_distance(w, route_frame(w)[0], behind, 2.0) == math.inf


def test_action_and_terminal_terms(env):
    place(env, 30, speed=3.0)
    assert reward_terms(env.world, 0.02, 0.0)["r_action"] == -0.1
    assert reward_terms(env.world, 0.005, 0.0)["r_action"] == 0.0
    assert reward_terms(env.world, 0, 0, "collision")["r_terminal"] == pytest.approx(-4.0)
    assert reward_terms(env.world, 0, 0, "red_light")["r_terminal"] == pytest.approx(-4.0)
    assert reward_terms(env.world, 0, 0, "blocked")["r_terminal"] == -1.0
    assert reward_terms(env.world, 0, 0, "off_route")["r_terminal"] == -1.0


def test_each_termination(env):
    place(env, 30)
    env._observe()
    frame = route_frame(env.world)
    for kind in ("collision_vehicle", "collision_pedestrian", "collision_static"):
        assert env._termination([{"type": kind}], frame) == "collision"
    assert env._termination([{"type": "red_light"}], frame) == "red_light"
    assert env._termination([{"type": "outside_route_lanes", "m": 0.5}], frame) == ""
    # lateral offset above 3.5 m and growing
    env.prev_abs_lat = 3.6
    assert env._termination([], (frame[0], 3.8, 0.0)) == "off_route"
    env.prev_abs_lat = 3.9
    assert env._termination([], (frame[0], 3.8, 0.0)) == ""
    # blocked: below 0.1 m/s for 90 s
    env.world.ego.speed = 0.0
    env.still_steps = int(env.world.cfg.sim.blocked_time_s / env.world.dt) - 2
    assert env._termination([], frame) == ""
    assert env._termination([], frame) == "blocked"
    env.still_steps = 0
    # a pedestrian box of the BEV over the ego's footprint
    env._layers = env._layers.copy()
    env._layers[5] |= env._ego_mask
    assert env._termination([], frame) == "pedestrian_bev"


def test_episode_terminates_when_leaving_the_route():
    e = RoachEnv(**TINY)
    e.reset(seed=1)
    for _ in range(200):
        obs, r, term, trunc, info = e.step(np.array([1.0, 1.0], np.float32))
        if term:
            break
    assert term and info["reason"] in (REASON_CODE["off_route"], REASON_CODE["collision"])
    assert r < -1.0


def test_eval_mode_counts_collisions_without_ending():
    e = RoachEnv(**TINY, training=False, max_steps=5)
    e.reset(seed=0)
    assert e._termination([{"type": "collision_vehicle"}], route_frame(e.world)) == ""
    for _ in range(5):
        _, _, term, trunc, info = e.step(np.zeros(2, np.float32))
    assert trunc and not term and info["reason"] == REASON_CODE["timeout"]


def test_pipelines_shapes_and_meaning(env):
    assert Pipeline("privileged").n_channels == 15
    assert Pipeline("no_road_lane").n_channels == 13
    assert Pipeline("target_heatmap").n_channels == 15
    assert Pipeline("gt_tl_binary").n_channels == 12
    p = Pipeline("tl_flag_measurement")
    assert p.n_channels == 11 and p.n_measurements == 7
    assert Pipeline("no_road_lane+gt_tl_binary").n_channels == 10
    for spec in ("no_road_lane", "target_heatmap", "gt_tl_binary", "tl_flag_measurement"):
        e = RoachEnv(**{**TINY, "overrides": ["sim.vehicles=2", "sim.pedestrians=2"]}, obs=spec)
        obs, _ = e.reset(seed=0)
        assert e.observation_space.contains(obs), spec
        obs, *_ = e.step(np.zeros(2, np.float32))
        assert e.observation_space.contains(obs), spec


def test_gt_tl_binary_and_flag_follow_the_red_light_label(env):
    stack = np.zeros((15, 48, 48), np.float32)
    meas = np.zeros(6, np.float32)
    env.world.affected_by_red = lambda: True
    try:
        bev, m = Pipeline("gt_tl_binary")(stack, meas, env)
        assert bev.shape == (12, 48, 48) and bev[11].min() == 1.0
        bev, m = Pipeline("tl_flag_measurement")(stack, meas, env)
        assert bev.shape == (11, 48, 48) and m[-1] == 1.0
    finally:
        del env.world.affected_by_red


def test_target_heatmap_peaks_at_the_target(env):
    g = env.grid
    h = gaussian_heatmap(g, (10.0, 0.0))
    v, u = np.unravel_index(h.argmax(), h.shape)
    uu, vv = g.ego_to_px(np.array([[10.0, 0.0]]))[0]
    assert abs(u - uu) <= 1 and abs(v - vv) <= 1 and h.max() <= 1.0


def test_model_backed_pipelines_say_which_checkpoint():
    for name, word in (("pred_road_lane", "SimpleBEV"), ("pred_route", "route"),
                       ("pred_tl_binary", "red-light")):
        with pytest.raises(BevkitError, match=word):
            RoachEnv(preset="tiny", obs=name)
    with pytest.raises(BevkitError, match="unknown observation pipeline"):
        Pipeline("nope")


def test_compatibility_of_pipelines():
    check_compatible("privileged", "pred_road_lane")      # same meaning: allowed
    check_compatible("gt_tl_binary", "pred_tl_binary")
    with pytest.raises(BevkitError, match="trained with observation pipeline 'privileged'"):
        check_compatible("privileged", "no_road_lane")
    with pytest.raises(BevkitError):
        check_compatible("privileged", "target_heatmap")


def test_sync_and_async_vector_envs():
    from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
    for cls in (SyncVectorEnv, AsyncVectorEnv):
        kw = {"context": "fork"} if cls is AsyncVectorEnv else {}
        v = cls([make_env(**TINY)] * 2, autoreset_mode=AutoresetMode.SAME_STEP, **kw)
        obs, _ = v.reset(seed=[0, 1])
        assert obs["bev"].shape == (2, 15, 48, 48)
        for _ in range(3):
            obs, r, term, trunc, info = v.step(np.zeros((2, 2), np.float32))
        assert r.shape == (2,)
        v.close()


def test_reset_is_deterministic():
    a, b = RoachEnv(**TINY), RoachEnv(**TINY)
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    for _ in range(5):
        oa, ra, *_ = a.step(np.array([0.5, 0.1], np.float32))
        ob, rb, *_ = b.step(np.array([0.5, 0.1], np.float32))
    assert np.array_equal(oa["bev"], ob["bev"]) and ra == rb


def _route_frame_reference(pts, lo, hi, p, heading):
    """`route_frame` as numpy and Python floats (the formulation the kernel replaced)."""
    from bevkit.geometry import clip_scalar, wrap_angle
    win = pts[lo:hi]
    k = int(np.argmin(((win - p) ** 2).sum(-1)))
    best = None
    for a in (k - 1, k):
        if a < 0 or a + 1 >= len(win):
            continue
        seg = win[a + 1] - win[a]
        L2 = float(seg @ seg)
        if L2 < 1e-9:
            continue
        t = clip_scalar((p - win[a]) @ seg / L2, 0.0, 1.0)
        d = float(np.hypot(*(p - (win[a] + t * seg))))
        if best is None or d < best[0] - 1e-9:
            cross = seg[0] * (p[1] - win[a][1]) - seg[1] * (p[0] - win[a][0])
            best = (d, lo + a + t * math.sqrt(L2), math.copysign(d, cross),
                    math.atan2(seg[1], seg[0]))
    if best is None:
        return float(lo + k), float(np.hypot(*(p - win[k]))), 0.0
    return float(best[1]), float(best[2]), float(wrap_angle(heading - best[3]))


def test_route_frame_matches_the_numpy_formulation_bit_for_bit(env):
    """Random poses about a real route, plus a one-point window, a repeated point (a zero-length
    segment) and poses past either end."""
    w = env.world
    rng = np.random.default_rng(4)
    pts = w.route.points.copy()
    pts[12] = pts[11]                                          # a zero-length segment
    w.route.points = pts
    for _ in range(300):
        w.progress = int(rng.integers(0, len(pts) - 1))
        lo, hi = max(0, w.progress - 5), min(len(pts), w.progress + 40)
        w.ego.position = pts[min(w.progress, len(pts) - 1)] + rng.normal(0, 3.0, 2)
        w.ego.heading = float(rng.uniform(-4, 4))
        want = _route_frame_reference(pts, lo, hi, w.ego.position, w.ego.heading)
        assert np.array(route_frame(w)).tobytes() == np.array(want).tobytes()
    w.route.points, w.progress = pts[:1], 0                    # a one-point window
    assert route_frame(w) == _route_frame_reference(pts[:1], 0, 1, w.ego.position, 0.0)
