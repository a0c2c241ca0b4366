"""Simulator behaviour: towns, fast path vs highway-env, lights, determinism, infractions."""


import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.road.road import Road
from highway_env.road.lane import PolyLaneFixedWidth

from bevkit import BevkitError
from bevkit.config import get_config
from bevkit.sim.ego import Control
from bevkit.sim.follower import RouteFollower
from bevkit.sim.layouts import TOWNS, get_town, parse_towns
from bevkit.sim.lights import LightCycles
from bevkit.sim.town import GREEN, RED, YELLOW
from bevkit.sim.traffic import idm_acceleration
from bevkit.sim.world import World


def tiny(**over):
    return get_config("tiny", [f"sim.{k}={v}" for k, v in over.items()])


@pytest.mark.parametrize("name", TOWNS)
def test_town_is_a_connected_highway_env_network(name):
    town = get_town(name)
    s = town.summary()
    assert 300 <= max(s["area_m"]) <= 2000
    assert s["signalised_approaches"] > 0 and s["junctions"] > 0
    assert len(town.network.lanes_list()) == len(town.lanes)
    # every lane can reach every other, changing lanes where needed (no dead ends, no sinks)
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in list(town.successors[i]) + [int(town.left_of[i]), int(town.right_of[i])]:
            if j < 0:
                continue
            if j not in seen:
                seen.add(j)
                todo.append(j)
    assert len(seen) == len(town.lanes)
    assert {m.kind for m in town.markings} >= {"solid", "broken"}
    assert town.light_style == ("near" if name in ("Town01", "Town02") else "far")


def test_town_features():
    assert get_town("Town03").summary()["roundabouts"] == 1
    assert get_town("Town06").summary()["junctions"] <= 6
    assert any(len(get_town("Town05").network.graph[u][v]) == 2
               for u in get_town("Town05").network.graph for v in get_town("Town05").network.graph[u])


def test_fast_path_agrees_with_highway_env():
    town = get_town("Town03")
    T = town.lanes
    rng = np.random.default_rng(0)
    lanes = rng.integers(0, len(T), 300)
    s = rng.uniform(0, 1, 300) * T.length[lanes]
    lat = rng.uniform(-1.5, 1.5, 300)
    p, h = T.position(lanes, s, lat)
    for k in range(300):
        lane = town.network.get_lane(T.index[lanes[k]])
        # highway-env's poly lanes hold their heading per 1 m piece, so off-centre points
        # are compared on straight and circular lanes only
        if not isinstance(lane, PolyLaneFixedWidth):
            np.testing.assert_allclose(p[k], lane.position(s[k], lat[k]), atol=0.01)
        c, _ = T.position(lanes[k:k + 1], s[k:k + 1])
        np.testing.assert_allclose(c[0], lane.position(s[k], 0.0), atol=0.03)
    # closest-lane answers: same lane as highway-env's global scan, or an equally close one
    pts = p[:60] + rng.normal(0, 0.3, (60, 2))
    for k in range(60):
        ours, *_ = T.localise(pts[k], h[k])
        theirs = T.id_of[town.network.get_closest_lane_index(pts[k], h[k])]
        d_ours = town.network.get_lane(T.index[ours]).distance_with_heading(pts[k], h[k])
        d_theirs = town.network.get_lane(T.index[theirs]).distance_with_heading(pts[k], h[k])
        assert d_ours == pytest.approx(d_theirs, abs=0.05)


def test_idm_matches_highway_env():
    town = get_town("Town01")
    road = Road(network=town.network, vehicles=[], np_random=np.random.RandomState(0))
    idx = town.lanes.index[0]
    for v_ego, v_front, gap in [(5.0, 3.0, 20.0), (8.0, 8.0, 40.0), (2.0, 0.0, 6.0)]:
        ego = IDMVehicle.make_on_lane(road, idx, 10.0, v_ego)
        ego.target_speed = 8.0
        front = IDMVehicle.make_on_lane(road, idx, 10.0 + gap + 5.0, v_front)
        theirs = ego.acceleration(ego, front)
        # highway-env measures centre to centre with a 10 m wanted distance for 5 m cars;
        # bevkit feeds the same formula bumper gaps with its own standstill gap
        ours = idm_acceleration(v_ego, min(8.0, ego.lane.speed_limit), gap + 5.0,
                                v_ego - v_front, IDMVehicle.DISTANCE_WANTED)
        assert ours == pytest.approx(theirs, rel=1e-6)


def test_light_cycle():
    town = get_town("Town01")
    lc = LightCycles(town)
    states = np.array([lc.state(t) for t in np.arange(0, 120, 0.1)])
    j0 = [i for i, lt in enumerate(town.lights) if lt.junction == town.lights[0].junction]
    groups = [town.lights[i].group for i in j0]
    for t_states in states:
        greenish = {g for i, g in zip(j0, groups) if t_states[i] != RED}
        assert len(greenish) <= 1  # conflicting groups are never green or yellow together
    runs = np.diff(np.flatnonzero(np.diff(states[:, 0] == YELLOW) != 0))
    assert np.isclose(runs[::2] if states[0, 0] != YELLOW else runs[1::2], 30).any()  # 3 s
    assert set(np.unique(states)) == {GREEN, YELLOW, RED}
    # the kernel against the numpy formulation it replaced
    for t in np.arange(0, 120, 0.1):
        phase = np.mod(t + lc.offset, lc.cycle) - lc.group * lc.period
        want = np.full(len(phase), RED, np.int8)
        want[(phase >= 0) & (phase < lc.green)] = GREEN
        want[(phase >= lc.green) & (phase < lc.green + 3.0)] = YELLOW
        assert np.array_equal(lc.state(t), want)
    offsets = {town.junctions[k].offset_s for k in range(len(town.junctions))}
    assert len(offsets) > 1


def test_same_seed_same_state_hash():
    def run(seed):
        w = World("Town02", tiny(), seed=seed)
        f = RouteFollower()
        for _ in range(300):
            w.step(f(w))
        return w.state_hash()
    assert run(3) == run(3)
    assert run(3) != run(4)


def test_bad_inputs():
    with pytest.raises(BevkitError, match="unknown town"):
        World("Town99", tiny())
    with pytest.raises(BevkitError, match="at most"):
        World("Town02", tiny(vehicles=100000))
    with pytest.raises(BevkitError, match=">= 0"):
        World("Town02", tiny(vehicles=-5))
    with pytest.raises(BevkitError, match="unknown town"):
        parse_towns("Town01-Town09")
    assert parse_towns("Town02-Town04") == ["Town02", "Town03", "Town04"]


def test_before_light_start_meets_a_random_light_at_a_random_phase():
    town = get_town("Town03")
    zones, phases, stops = set(), set(), 0
    for seed in range(10):
        w = World("Town03", tiny(start="before_light", vehicles=0, pedestrians=0), seed=seed)
        z = np.flatnonzero(town.stop_zone_lane == w.ego.lane_id)
        assert z.size, "the ego starts on a signalised approach lane"
        _, s, _, _ = town.lanes.localise(w.ego.position, w.ego.heading)
        assert 25.0 - 1e-6 <= town.stop_zone_s[z[0], 1] - s <= 60.0 + 1e-6
        assert w.route.lanes[0] == w.ego.lane_id
        zones.add(int(z[0]))
        phases.add(int(w.light_state[town.stop_zone_light[z[0]]]))
        f, stopped = RouteFollower(), False
        for _ in range(200):
            w.step(f(w))
            stopped |= w.affected_by_red()
        stops += stopped
    assert len(zones) >= 8 and {GREEN, RED} <= phases
    assert stops >= 3     # 20 s from the start, many of the approaches end at a red light
    with pytest.raises(BevkitError, match="sim.start"):
        World("Town03", tiny(start="nowhere"))


def _drive_until(world, control_fn, steps):
    events = []
    for _ in range(steps):
        events += world.step(control_fn(world))
    return events


def test_scripted_vehicle_collision_detected_once():
    w = World("Town06", tiny(vehicles=1, pedestrians=0), seed=1)
    tr = w.traffic
    # park the NPC 15 m ahead of the ego on the ego's lane and freeze it there
    lane, s, _, _ = w.town.lanes.localise(w.ego.position, w.ego.heading)
    tr.lane[0], tr.s[0], tr.speed[0], tr.v0[0] = lane, min(s + 15, w.town.lanes.length[lane] - 1), 0, 0
    tr.update_pose()
    events = _drive_until(w, lambda _: Control(0.0, 0.6, 0.0), 40)
    hits = [e for e in events if e["type"] == "collision_vehicle"]
    assert len(hits) == 1


def test_red_light_run_and_label():
    w = World("Town01", tiny(vehicles=0, pedestrians=0), seed=0)
    town = w.town
    lt_i = 0
    lt = town.lights[lt_i]
    lane = lt.approach_lanes[0]
    L = town.lanes.length[lane]
    p, h = town.lanes.position(np.array([lane]), np.array([L - 20.0]))
    w.ego.position[:] = p[0]
    w.ego.heading = float(h[0])
    w.ego.speed = 5.0
    red = lambda t: np.where(np.arange(len(town.lights)) == lt_i, RED, GREEN).astype(np.int8)  # noqa
    w.lights.state = red
    labels, events = [], []
    for _ in range(60):
        events += w.step(Control(0.0, 0.3, 0.0))
        labels.append(w.affected_by_red())
    runs = [e for e in events if e["type"] == "red_light" and e["light"] == lt_i]
    assert len(runs) == 1
    assert any(labels) and not labels[-1]  # inside the stop zone before the line, not after


def test_leaving_route_detected_once():
    w = World("Town06", tiny(vehicles=0, pedestrians=0), seed=2)
    events = _drive_until(w, lambda _: Control(-0.5, 0.5, 0.0), 80)   # veer left off the lane
    outside = [e for e in events if e["type"] == "outside_route_lanes"]
    assert outside and w.monitor.outside_m == pytest.approx(sum(e["m"] for e in outside), abs=0.05)
    events += _drive_until(w, lambda _: Control(0.0, 0.5, 0.0), 150)   # and keep going away
    assert w.distance_to_route() > 30
    assert [e["type"] for e in events].count("route_deviation") == 1


def test_route_follower_completes_distance():
    w = World("Town01", tiny(), seed=5)
    f = RouteFollower()
    events = _drive_until(w, f, 600)
    assert w.route_completed_m > 150
    assert not [e for e in events if e["type"] in ("route_deviation",)]


@pytest.mark.slow
@pytest.mark.parametrize("name", TOWNS)
def test_no_npc_collisions_in_five_minutes(name):
    w = World(name, get_config("tiny", ["sim.gnss_sigma_m=0"]), seed=0)
    f = RouteFollower()
    for _ in range(3000):
        w.step(f(w))
    assert w.traffic.collisions == 0, f"{name}: {w.traffic.collisions} NPC-NPC collisions"
    assert (w.traffic.speed > 0.5).mean() > 0.3   # traffic flows, not gridlocked


def test_npc_passes_a_walker_beside_its_body_but_stops_for_one_ahead_or_the_ego_beside():
    """A walker beside an NPC's body is not in its path (stopping for it deadlocked: the walker
    waits for the vehicle in front of it); one just ahead of the bumper, or the ego cutting in
    beside it, still stops it."""
    from bevkit.sim.traffic import WALKER_REAR_M, Obstacles
    w = World("Town06", tiny(vehicles=1, pedestrians=0), seed=1)
    tr, T = w.traffic, w.town.lanes
    lane = int(np.flatnonzero((T.length > 80) & ~w.town.is_connector)[0])

    def accel(obstacle_s=None, walker=True):
        tr.lane[0], tr.s[0], tr.speed[0], tr.lat[0] = lane, 30.0, 5.0, 0.0
        tr.next[0] = tr._choose_next(lane)
        tr.update_pose()
        tr.step(0.1, w.light_state, Obstacles.empty() if obstacle_s is None else Obstacles(
            np.array([lane]), np.array([obstacle_s]), np.array([0.0]), np.array([walker])))
        return float(tr.accel[0])

    front = 30.0 + tr.length[0] / 2
    free = accel()                                               # nothing on the road
    assert free > 0.5
    assert accel(30.0 - WALKER_REAR_M, True) == pytest.approx(free)   # beside the body
    assert accel(front + 2.0 - WALKER_REAR_M, True) < -3.0             # just ahead: brakes
    assert accel(30.0, False) < -3.0                                  # the ego beside: brakes


def test_no_building_stands_on_a_light_pole():
    """Every light pole stands at least `POLE_CLEARANCE_M` from every building's footprint in
    every town (before the rule a Town05 far-side pole stood inside a building, and its head
    was invisible from its whole approach)."""
    from bevkit.sim.town import POLE_CLEARANCE_M, _box_poly
    import cv2
    for name in TOWNS:
        town = get_town(name)
        for li, lt in enumerate(town.lights):
            for x, y, length, width, yaw, _ in town.buildings:
                box = _box_poly(np.array([x, y]), yaw, length, width).astype(np.float32)
                d = cv2.pointPolygonTest(box, (float(lt.pole_xy[0]), float(lt.pole_xy[1])), True)
                assert d <= -POLE_CLEARANCE_M + 1e-6, \
                    f"{name} light {li}: a building {-d:.2f} m from its pole"


def _near_reference(T, xy, radius, cand):
    """`LaneTable.near` in plain numpy over the same candidate samples: each lane's nearest
    candidate (first on ties), projected on its sample's heading."""
    d = xy - T.pts[cand]
    dist = np.hypot(d[:, 0], d[:, 1])
    lanes = T.lane_of_sample[cand]
    order = np.lexsort((dist, lanes))
    first = order[np.r_[True, lanes[order][1:] != lanes[order][:-1]]]
    first = first[dist[first] < radius + 0.5]
    hd = T.heading[cand[first]]
    along = d[first, 0] * np.cos(hd) + d[first, 1] * np.sin(hd)
    lateral = np.cos(hd) * d[first, 1] - np.sin(hd) * d[first, 0]
    s = np.clip(T.s[cand[first]] + along, 0, T.length[lanes[first]])
    keep = np.abs(lateral) < radius
    return lanes[first][keep], s[keep], lateral[keep]


def test_lane_index_queries_match_numpy_references_bit_for_bit():
    from bevkit.geometry import wrap_angle
    T = get_town("Town03").lanes
    rng = np.random.default_rng(5)
    k = rng.integers(0, len(T.pts), 200)
    pts = T.pts[k] + rng.normal(0, 2.0, (200, 2))
    heading = rng.uniform(-np.pi, np.pi, 200)
    for p, h, radius in zip(pts, heading, rng.choice([2.5, 6.0, 11.0], 200)):
        cand = T._candidates(p, max(1, int(np.ceil(radius / 8.0))))
        for got, want in zip(T.near(p, radius), _near_reference(T, p, radius, cand)):
            assert np.array_equal(got, want)
        # localise: the lane of least |lateral| + distance past its ends + heading error
        cand = T._candidates(p, 1)
        d = p - T.pts[cand]
        best = {}
        for j in np.argsort(np.hypot(d[:, 0], d[:, 1]), kind="stable"):
            best.setdefault(int(T.lane_of_sample[cand[j]]), j)
        rows = []
        for lane in sorted(best):
            i = cand[best[lane]]
            c, sn = np.cos(T.heading[i]), np.sin(T.heading[i])
            dx, dy = d[best[lane]]
            lat, s = c * dy - sn * dx, np.clip(T.s[i] + (dx * c + dy * sn), -1e9, 1e9)
            metric = (abs(lat) + max(s - T.length[lane], 0.0) + max(-s, 0.0)
                      + abs(float(wrap_angle(h - T.heading[i]))))
            rows.append((lane, s, lat, metric))
        assert T.localise(p, h) == rows[int(np.argmin([r[3] for r in rows]))]


def test_npc_idm_step_matches_the_numpy_formulation_bit_for_bit():
    """`_idm_step` against the vectorised numpy it replaced, signed zeros included (numpy's
    maximum keeps its second argument on ties)."""
    from bevkit.sim.traffic import (ACC_MAX, DECEL_COMFORT, DELTA, EMERGENCY_DECEL, MIN_GAP,
                                    TIME_WANTED, _idm_step)

    def idm(v, v0, gap, dv):
        v = np.maximum(v, 0.0)
        free = ACC_MAX * (1.0 - np.power(v / np.maximum(v0, 1e-3), DELTA))
        s_star = MIN_GAP + np.maximum(0.0, v * TIME_WANTED
                                      + v * dv / (2 * np.sqrt(ACC_MAX * DECEL_COMFORT)))
        return free - ACC_MAX * np.square(s_star / np.maximum(gap, 1e-2))

    rng = np.random.default_rng(3)
    n, lanes, dt = 400, 30, 0.1
    speed = np.where(rng.random(n) < 0.2, 0.0, rng.uniform(0, 14, n))
    s, rem = rng.uniform(0, 80, n), rng.uniform(-2, 60, n)
    lat = rng.choice([0.0, -0.0, 0.05, -0.05, 2.0, -3.5], n)
    v0, cap = rng.uniform(4, 14, n), rng.uniform(3, 14, lanes)
    lane, nxt = rng.integers(0, lanes, n), rng.integers(0, lanes, n)
    gap = np.where(rng.random(n) < 0.3, 1e3, rng.uniform(-1, 40, n))
    dv = rng.uniform(-5, 5, n)
    is_connector, granted = rng.random(lanes) < 0.5, rng.random(n) < 0.5

    target = np.minimum(np.minimum(v0, cap[lane]), cap[nxt] + np.maximum(rem, 0) * 0.35)
    g_stop = np.where(is_connector[nxt] & ~granted, rem - 0.5, 1e3)
    a = np.clip(np.minimum(idm(speed, target, gap, dv), idm(speed, target, g_stop, speed)),
                -EMERGENCY_DECEL, ACC_MAX)
    want_speed = np.maximum(0.0, speed + a * dt)
    want = (a, want_speed, s + want_speed * dt,
            np.sign(lat) * np.maximum(0.0, np.abs(lat) - 1.2 * dt))
    got = _idm_step(speed, s, lat, v0, cap, lane, nxt, rem, gap, dv, is_connector, granted,
                    dt, 1.2 * dt)
    for g, w in zip(got, want):
        assert g.tobytes() == w.tobytes()
    assert np.signbit(got[3]).any()      # the -0.0 offsets of a finished lane change


def test_point_in_quads_matches_the_numpy_formulation():
    """The stop-zone test (`point_in_quads`, a kernel) against the vectorised cross products it
    replaced, about Town03's stop zones."""
    from bevkit.sim.infractions import point_in_quads, quad_edges
    q = get_town("Town03").stop_zones
    e = quad_edges(q)
    rng = np.random.default_rng(0)
    hits = 0
    for p in q[rng.integers(0, len(q), 500)].mean(1) + rng.normal(0, 3, (500, 2)):
        cross = e[..., 0] * (p[1] - q[..., 1]) - e[..., 1] * (p[0] - q[..., 0])
        want = (cross >= 0).all(-1) | (cross <= 0).all(-1)
        assert np.array_equal(point_in_quads(p, q, e), want)
        hits += int(want.any())
    assert 50 < hits < 450          # both inside and outside are exercised


def test_lane_holders_match_the_python_formulation():
    """`Traffic.held_lanes` (a kernel) against the loops it replaced, roundabout holds included,
    over a drive through Town03's traffic."""
    from bevkit.sim.traffic import RING_HOLD_M
    w = World("Town03", get_config("cpu", ["sim.vehicles=60", "sim.pedestrians=0"]), seed=0)
    tr, T, f = w.traffic, w.town.lanes, RouteFollower()
    ring_steps = 0
    for _ in range(300):
        w.step(f(w))
        held = (np.bincount(tr.lane, minlength=len(T))
                + np.bincount(tr.next[tr.granted], minlength=len(T))).astype(np.int64)
        rem = T.length[tr.lane] - tr.s
        for k in np.flatnonzero(tr._circulating[tr.lane] & (rem < RING_HOLD_M)):
            ring_steps += 1
            frontier = [(int(tr.next[k]), float(rem[k]))]
            while frontier:
                lane, ahead = frontier.pop()
                held[lane] += 1
                if tr._circulating[lane] and ahead + T.length[lane] < RING_HOLD_M:
                    frontier += [(s, ahead + T.length[lane]) for s in w.town.successors[lane]]
        assert np.array_equal(tr.held_lanes(), held)
    assert ring_steps > 50          # the roundabout hold is exercised
