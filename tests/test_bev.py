"""Privileged BEV (SPEC 7): exact geometry, layer semantics and the ROACH stack."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevkit.geometry import BevGrid, ego_to_world
from bevkit.render import bev
from bevkit.render.bev import (BEV_LAYERS, LAYER_INDEX, TL_VALUES, BevRenderer, LayerHistory,
                               colourise, history_indices, labelled_layers, roach_stack)
from bevkit.sim.layouts import get_town
from bevkit.sim.state import Snapshot

PRESETS = {"paper": BevGrid(192, 5.0), "cpu": BevGrid(96, 2.5), "tiny": BevGrid(48, 1.25)}
EGO_XY, EGO_YAW = np.array([100.0, 50.0]), 0.0


@pytest.fixture(scope="module")
def town():
    return get_town("Town01")


@pytest.fixture(scope="module")
def renderers(town):
    return {k: BevRenderer(town, g) for k, g in PRESETS.items()}


N_LIGHTS = len(get_town("Town01").lights)


def snap(ego_xy=EGO_XY, ego_yaw=EGO_YAW, veh=(), ped=(), lights=None, route=None):
    """veh / ped: tuples (ego-frame x, y, yaw relative to the ego, length, width). Lights are
    off (-1, not drawn) unless given."""
    def boxes(items):
        a = np.asarray(items, float).reshape(-1, 5)
        xy = ego_to_world(a[:, :2], ego_xy, ego_yaw) if len(a) else np.zeros((0, 2))
        return xy, a[:, 2] + ego_yaw, a[:, 3:5]
    vxy, vyaw, vsize = boxes(veh)
    pxy, pyaw, psize = boxes(ped)
    nv, npd = len(vxy), len(pxy)
    return Snapshot(
        t=0.0, ego_xy=np.asarray(ego_xy, float), ego_yaw=float(ego_yaw), ego_speed=0.0,
        ego_size=np.array([4.6, 2.0]), veh_xy=vxy, veh_yaw=vyaw, veh_size=vsize,
        veh_height=np.full(nv, 1.5), veh_colour=np.zeros((nv, 3), np.uint8),
        veh_kind=np.zeros(nv, np.int64), veh_speed=np.zeros(nv),
        veh_braking=np.zeros(nv, bool), ped_xy=pxy, ped_yaw=pyaw, ped_size=psize,
        ped_height=np.full(npd, 1.7), ped_colour=np.zeros((npd, 2, 3), np.uint8),
        light_state=np.full(N_LIGHTS, -1) if lights is None else np.asarray(lights),
        route_xy=np.zeros((0, 2)) if route is None else np.asarray(route, float))


def span(mask):
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return (int(rows[0]), int(rows[-1])), (int(cols[0]), int(cols[-1]))


# hand-computed from SPEC 7: u0 = W/2 - 0.5, v0 = H - 8 * ppm - 0.5; a 4 m x 2 m box 10 m ahead
# covers ego x 8..12, y -1..1 -> u in [u0 - ppm, u0 + ppm), v in [v0 - 12 ppm, v0 - 8 ppm),
# pixels whose centre is inside with half-open ties:
#   paper: u [90.5, 100.5) -> cols 91..100; v [91.5, 111.5) -> rows 92..111 (10 x 20 px)
#   cpu:   u [45.0, 50.0)  -> cols 45..49;  v [45.5, 55.5)  -> rows 46..55  (5 x 10 px)
#   tiny:  u [22.25, 24.75)-> cols 23..24;  v [22.5, 27.5)  -> rows 23..27  (2 x 5 px)
EXPECTED_CAR = {"paper": ((92, 111), (91, 100)), "cpu": ((46, 55), (45, 49)),
                "tiny": ((23, 27), (23, 24))}


@pytest.mark.parametrize("preset", list(PRESETS))
def test_vehicle_box_exact_pixels(town, renderers, preset):
    g = PRESETS[preset]
    k = g.px_per_m
    u0, v0 = g.size_px / 2 - 0.5, g.size_px - 8 * k - 0.5
    (r0, r1), (c0, c1) = EXPECTED_CAR[preset]
    assert (c0, c1) == (math.ceil(u0 - k), math.ceil(u0 + k) - 1)
    assert (r0, r1) == (math.ceil(v0 - 12 * k), math.ceil(v0 - 8 * k) - 1)
    layers = renderers[preset].layers(snap(veh=[(10.0, 0.0, 0.0, 4.0, 2.0)]))
    veh = layers[LAYER_INDEX["vehicle"]]
    expect = np.zeros_like(veh)
    expect[r0:r1 + 1, c0:c1 + 1] = True
    assert np.array_equal(veh, expect)


@pytest.mark.parametrize("preset", ["paper", "tiny"])
def test_vehicle_box_exact_under_any_ego_pose(renderers, preset):
    (r0, r1), (c0, c1) = EXPECTED_CAR[preset]
    for xy, yaw in (((37.0, -12.5), 1.1), ((210.3, 80.1), -2.6), ((0.0, 0.0), math.pi)):
        layers = renderers[preset].layers(snap(ego_xy=xy, ego_yaw=yaw,
                                               veh=[(10.0, 0.0, 0.0, 4.0, 2.0)]))
        veh = layers[LAYER_INDEX["vehicle"]]
        assert span(veh) == ((r0, r1), (c0, c1))
        assert veh.sum() == (r1 - r0 + 1) * (c1 - c0 + 1)


def test_rotated_box_area_preserved(renderers):
    # a 4 m x 2 m car at 30 degrees: 8 m^2 = 200 px at 5 px/m, up to edge pixels
    layers = renderers["paper"].layers(snap(veh=[(10.0, 3.0, math.radians(30), 4.0, 2.0)]))
    assert abs(int(layers[LAYER_INDEX["vehicle"]].sum()) - 200) <= 8


def test_heading_up_and_left_is_left(renderers):
    g = PRESETS["paper"]
    u0, v0 = g.origin_uv
    layers = renderers["paper"].layers(snap(veh=[(12.0, 0.0, 0.0, 4.0, 2.0),
                                                 (0.0, 8.0, 0.0, 4.0, 2.0)]))
    veh = layers[LAYER_INDEX["vehicle"]]
    ahead = veh[:, int(u0) - 3:int(u0) + 4]
    rows = np.flatnonzero(ahead.any(1))
    assert rows.max() < v0                       # in front of the ego: above its row
    left = veh[int(v0) - 8:int(v0) + 9]
    cols = np.flatnonzero(left.any(0))
    assert cols.size and cols.max() < u0 - 20    # ego-left (y > 0): left of the ego column


def test_ego_not_drawn(renderers):
    for r in renderers.values():
        layers = r.layers(snap())
        for name in ("vehicle", "pedestrian", "route", "tl_green", "tl_yellow", "tl_red"):
            assert not layers[LAYER_INDEX[name]].any(), name


def test_pedestrians_scaled_with_minimum(renderers):
    r = renderers["paper"]
    # small walker 0.4 x 0.5 m -> half-extents max(0.4, 0.8), max(0.5, 0.8) -> 1.6 m square = 8 px
    m = r.layers(snap(ped=[(10.0, 0.0, 0.0, 0.4, 0.5)]))[LAYER_INDEX["pedestrian"]]
    (r0, r1), (c0, c1) = span(m)
    assert (r1 - r0 + 1, c1 - c0 + 1) == (8, 8) and m.sum() == 64
    # large one 1.0 x 1.2 m -> x2 -> 2.0 m x 2.4 m = 10 rows x 12 columns
    m = r.layers(snap(ped=[(10.0, 0.0, 0.0, 1.0, 1.2)]))[LAYER_INDEX["pedestrian"]]
    (r0, r1), (c0, c1) = span(m)
    assert (r1 - r0 + 1, c1 - c0 + 1) == (10, 12) and m.sum() == 120
    # the vehicle layer stays empty
    assert not r.layers(snap(ped=[(10.0, 0.0, 0.0, 1.0, 1.2)]))[LAYER_INDEX["vehicle"]].any()


def _zone_snapshot(town, z, state, back_m=12.0):
    lane = int(town.stop_zone_lane[z])
    s = float(town.stop_zone_s[z][0]) - back_m
    xy, yaw = town.lanes.position(np.array([lane]), np.array([max(s, 0.0)]))
    lights = np.full(len(town.lights), state, np.int64)
    return snap(ego_xy=xy[0], ego_yaw=float(yaw[0]), lights=lights)


@pytest.mark.parametrize("state", [0, 1, 2])
def test_stop_zone_layer_and_channel_value(town, renderers, state):
    layers = renderers["paper"].layers(_zone_snapshot(town, 0, state))
    tl = [layers[LAYER_INDEX[n]] for n in ("tl_green", "tl_yellow", "tl_red")]
    assert tl[state].sum() > 100                 # a 3.5 m x 8 m zone is ~700 px
    assert all(not tl[k].any() for k in range(3) if k != state)
    stack = roach_stack([layers] * 4)
    vals = np.unique(stack[11:15])
    assert np.allclose(vals, [0.0, TL_VALUES[state]])
    assert np.isclose(TL_VALUES[state], (80 / 255, 170 / 255, 1.0)[state])


def test_stop_zones_only_within_light_range(town):
    s = _zone_snapshot(town, 0, 2)
    near = BevRenderer(town, PRESETS["tiny"], light_range_m=50.0).layers(s)
    far = BevRenderer(town, PRESETS["tiny"], light_range_m=0.0).layers(s)
    assert near[LAYER_INDEX["tl_red"]].any()
    assert not far[6:9].any()


@pytest.mark.parametrize("preset,cols,rows", [("paper", (88, 103), (102, 191)),
                                              ("cpu", (44, 51), (51, 95)),
                                              ("tiny", (22, 25), (25, 47))])
def test_route_width_and_length(renderers, preset, cols, rows):
    # route from 70 m behind the ego straight ahead for 150 m: only its first 80 m are drawn,
    # i.e. up to 10 m ahead (v = v0 - 10 ppm); 3.2 m wide -> u in [u0 - 1.6 ppm, u0 + 1.6 ppm)
    route = ego_to_world(np.stack([np.arange(-70.0, 81.0), np.zeros(151)], -1), EGO_XY, EGO_YAW)
    m = renderers[preset].layers(snap(route=route))[LAYER_INDEX["route"]]
    assert span(m) == (rows, cols)
    k = PRESETS[preset].px_per_m
    assert cols[1] - cols[0] + 1 == round(3.2 * k)
    assert m.sum() == (rows[1] - rows[0] + 1) * (cols[1] - cols[0] + 1)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_layers_bool_shape_and_static_content(town, renderers, preset):
    g = PRESETS[preset]
    lane = 0
    xy, yaw = town.lanes.position(np.array([lane]), np.array([20.0]))
    layers = renderers[preset].layers(snap(ego_xy=xy[0], ego_yaw=float(yaw[0])))
    assert layers.dtype == bool and layers.shape == (len(BEV_LAYERS), g.size_px, g.size_px)
    road, lane_all, broken = (layers[LAYER_INDEX[n]] for n in ("road", "lane", "lane_broken"))
    u0, v0 = g.origin_uv
    assert road[int(v0), int(u0)]                # the ego stands on the road
    assert lane_all.any() and broken.any()
    assert not (broken & ~lane_all).any()        # broken markings are part of all markings
    assert 0.05 < road.mean() < 0.95


def test_broken_markings_are_dashed(town, renderers):
    # along a straight two-lane road the centre line is broken: 3 m paint, 3 m gap
    r = renderers["paper"]
    lane = 0
    xy, yaw = town.lanes.position(np.array([lane]), np.array([30.0]))
    layers = r.layers(snap(ego_xy=xy[0], ego_yaw=float(yaw[0])))
    broken = layers[LAYER_INDEX["lane_broken"]]
    col = broken.any(1)                          # rows covered by some dash
    frac = col.mean()
    assert 0.3 < frac < 0.7


def test_history_indices():
    assert history_indices(0) == [0, 0, 0, 0]
    assert history_indices(7) == [0, 0, 2, 7]
    assert history_indices(20) == [5, 10, 15, 20]
    assert history_indices(20, available=3) == [18, 18, 18, 20]
    assert history_indices(20, available=100) == [5, 10, 15, 20]
    with pytest.raises(ValueError):
        history_indices(3, available=0)


def test_roach_stack_values_and_order():
    h, w = 8, 8
    frames = []
    for t in range(4):
        f = np.zeros((len(BEV_LAYERS), h, w), bool)
        f[LAYER_INDEX["vehicle"], t, 0] = True
        f[LAYER_INDEX["pedestrian"], t, 1] = True
        f[LAYER_INDEX["tl_green"] + (t % 3), t, 2] = True
        frames.append(f)
    cur = frames[-1]
    cur[LAYER_INDEX["road"], 7] = True
    cur[LAYER_INDEX["route"], 6, 3] = True
    cur[LAYER_INDEX["lane"], 5, 4:6] = True
    cur[LAYER_INDEX["lane_broken"], 5, 5] = True
    s = roach_stack(frames)
    assert s.shape == (15, h, w) and s.dtype == np.float32
    assert s[0, 7].all() and s[0].sum() == w
    assert s[1, 6, 3] == 1.0 and s[1].sum() == 1
    assert s[2, 5, 4] == 1.0 and np.isclose(s[2, 5, 5], 120 / 255) and np.count_nonzero(s[2]) == 2
    for t in range(4):                           # oldest first
        assert s[3 + t, t, 0] == 1.0 and s[3 + t].sum() == 1
        assert s[7 + t, t, 1] == 1.0 and s[7 + t].sum() == 1
        assert np.isclose(s[11 + t, t, 2], TL_VALUES[t % 3])
    assert 0.0 <= s.min() and s.max() <= 1.0
    batched = roach_stack(np.stack([np.stack(frames)] * 2))
    assert batched.shape == (2, 15, h, w) and np.array_equal(batched[1], s)


def test_start_of_episode_repeats_oldest():
    hist = LayerHistory()
    f0 = np.zeros((9, 5, 5), bool)
    f0[LAYER_INDEX["vehicle"], 0, 0] = True
    hist.push(f0)
    s = hist.stack()
    assert (s[3:7, 0, 0] == 1.0).all()           # the only frame fills all four slots
    for t in range(1, 20):
        f = np.zeros((9, 5, 5), bool)
        f[LAYER_INDEX["vehicle"], t % 4, t // 4] = True
        hist.push(f)
    s = hist.stack()                             # frames 4, 9, 14, 19
    for k, t in enumerate((4, 9, 14, 19)):
        assert s[3 + k, t % 4, t // 4] == 1.0 and s[3 + k].sum() == 1


def test_pictures(renderers):
    layers = renderers["tiny"].layers(snap(veh=[(10.0, 0.0, 0.0, 4.0, 2.0)]))
    img = colourise(layers, PRESETS["tiny"], (4.6, 2.0))
    assert img.shape == (48, 48, 3) and img.dtype == np.uint8
    r, c = 25, 23
    assert tuple(img[r, c]) == bev.LAYER_BGR["vehicle"]
    pic = labelled_layers(layers, tile_px=64)
    assert pic.shape == (128, 320, 3)
    assert bev.legend().ndim == 3
