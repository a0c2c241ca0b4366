import math

import numpy as np
import pytest

from bevkit.geometry import (BevGrid, GeoOrigin, box_corners, boxes_overlap, ego_to_world,
                             world_to_ego, wrap_angle, wrap_angle_scalar)
from bevkit.sim.sensors import compass_from_yaw, targets_in_ego, yaw_from_compass


def test_world_ego_round_trip_exact():
    rng = np.random.default_rng(0)
    p = rng.uniform(-500, 500, (100, 2))
    ego, yaw = np.array([12.5, -40.25]), 0.7
    back = ego_to_world(world_to_ego(p, ego, yaw), ego, yaw)
    assert np.abs(back - p).max() < 1e-9


def test_ego_frame_axes():
    # ego heading north: a point 10 m north is straight ahead, 3 m west is to the left
    ego, yaw = np.array([100.0, 50.0]), math.pi / 2
    np.testing.assert_allclose(world_to_ego([[100.0, 60.0]], ego, yaw), [[10.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(world_to_ego([[97.0, 50.0]], ego, yaw), [[0.0, 3.0]], atol=1e-12)


@pytest.mark.parametrize("size,ppm", [(192, 5.0), (96, 2.5), (48, 1.25)])
def test_bev_pixels_exact(size, ppm):
    g = BevGrid(size, ppm)
    # ego reference point: centred left-right (between the two middle columns), 8 m up
    u0, v0 = g.ego_to_px([[0.0, 0.0]])[0]
    assert u0 == size / 2 - 0.5 and v0 == size - 8 * ppm - 0.5
    # 10 m ahead is 10*ppm rows up, 2 m left is 2*ppm columns left
    u, v = g.ego_to_px([[10.0, 2.0]])[0]
    assert (u, v) == (u0 - 2 * ppm, v0 - 10 * ppm)
    # round trip through pixel centres
    cells = g.cell_centres_ego()
    back = g.ego_to_px(cells)
    vv, uu = np.mgrid[0:size, 0:size]
    assert np.abs(back[..., 0] - uu).max() < 1e-9 and np.abs(back[..., 1] - vv).max() < 1e-9
    # the top row sees 38.4 - 8 = 30.4 m ahead, minus half a pixel
    assert cells[0, 0, 0] == pytest.approx(30.4 - 0.5 / ppm)


def test_bev_affine_matches_frames():
    g = BevGrid(192, 5.0)
    rng = np.random.default_rng(1)
    ego, yaw = np.array([3.0, 4.0]), -2.1
    p = rng.uniform(-20, 20, (50, 2)) + ego
    a = g.world_to_px_affine(ego, yaw)
    via_affine = p @ a[:, :2].T + a[:, 2]
    via_frames = g.ego_to_px(world_to_ego(p, ego, yaw))
    assert np.abs(via_affine - via_frames).max() < 1e-9


def test_bev_grid_rejects_wrong_area():
    with pytest.raises(ValueError, match="38.4"):
        BevGrid(100, 5.0)


def test_gnss_round_trip_under_1cm():
    geo = GeoOrigin(49.0, 8.0, 100.0)
    rng = np.random.default_rng(2)
    p = rng.uniform(-2000, 2000, (1000, 2))
    back = geo.to_local(geo.to_gnss(p))
    assert np.abs(back - p).max() < 0.01
    lla = geo.to_gnss([[0.0, 111.0]])[0]
    assert lla[0] > 49.0 and lla[1] == pytest.approx(8.0)   # north raises latitude


def test_compass_and_ego_relative_targets():
    for yaw in np.linspace(-3, 3, 13):
        assert yaw_from_compass(compass_from_yaw(yaw)) == pytest.approx(yaw)
    assert compass_from_yaw(math.pi / 2) == pytest.approx(0.0)       # north
    assert compass_from_yaw(0.0) == pytest.approx(math.pi / 2)       # east
    geo = GeoOrigin(49.0, 8.0)
    ego, yaw = np.array([50.0, -20.0]), 0.4
    target = ego + 10 * np.array([math.cos(yaw), math.sin(yaw)])
    rel = targets_in_ego(geo, geo.to_gnss(target[None]), geo.to_gnss(ego), compass_from_yaw(yaw))
    np.testing.assert_allclose(rel[0], [10.0, 0.0], atol=0.01)


def test_box_overlap():
    a = box_corners([[0.0, 0.0]], [0.0], [4.0], [2.0])
    b = box_corners([[3.9, 0.0], [4.1, 0.0], [0.0, 3.0]], [0.0, 0.0, 0.3], [4.0] * 3, [2.0] * 3)
    hit = boxes_overlap(np.repeat(a, 3, 0), b)
    assert hit.tolist() == [True, False, False]


def test_box_corners_match_the_rotation_formula_bit_for_bit():
    rng = np.random.default_rng(3)
    xy, yaw = rng.normal(0, 50, (40, 2)), rng.uniform(-4, 4, 40)
    length, width = rng.uniform(0.5, 9, 40), rng.uniform(0.5, 3, 40)
    got = box_corners(xy, yaw, length, width)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    lx = (length / 2)[:, None] * np.array([1.0, 1.0, -1.0, -1.0])
    ly = (width / 2)[:, None] * np.array([1.0, -1.0, -1.0, 1.0])
    assert np.array_equal(got[..., 0], xy[:, None, 0] + c * lx - s * ly)
    assert np.array_equal(got[..., 1], xy[:, None, 1] + s * lx + c * ly)
    # one value serves every box; mismatched counts are refused
    one = box_corners(xy, 0.5, 4.0, 2.0)
    assert np.array_equal(one, box_corners(xy, [0.5] * 40, [4.0] * 40, [2.0] * 40))
    with pytest.raises(ValueError, match="do not match"):
        box_corners(xy, yaw[:3], length, width)


def test_box_overlap_agrees_with_opencv_convex_intersection():
    import cv2
    rng = np.random.default_rng(4)
    n = 400
    a = box_corners(rng.uniform(-6, 6, (n, 2)), rng.uniform(-4, 4, n), rng.uniform(1, 6, n),
                    rng.uniform(0.5, 2.5, n))
    b = box_corners(rng.uniform(-6, 6, (n, 2)), rng.uniform(-4, 4, n), rng.uniform(1, 6, n),
                    rng.uniform(0.5, 2.5, n))
    area = np.array([cv2.intersectConvexConvex(a[k].astype(np.float32),
                                               b[k].astype(np.float32))[0] for k in range(n)])
    clear = (area > 1e-3) | (area == 0)   # float32 slivers aside
    hit = boxes_overlap(a, b)
    assert 50 < hit.sum() < n - 50
    assert np.array_equal(hit[clear], area[clear] > 0)


def test_scalar_paths_match_the_array_formulas_bit_for_bit():
    """The per-step scalar shortcuts (one GNSS point, the compass, `wrap_angle_scalar`) give
    the bytes of the numpy formulas they stand for, at the wrap-around edges as well."""
    rng = np.random.default_rng(11)
    geo = GeoOrigin(48.1, 11.5, 520.0)
    for p in rng.normal(0, 400, (300, 2)):
        assert geo.to_gnss(p).tobytes() == geo.to_gnss(p[None])[0].tobytes()
    edges = [math.pi, -math.pi, math.nextafter(-math.pi, -4), math.nextafter(math.pi, 4), 0.0,
             -0.0, 2 * math.pi, -2 * math.pi, 3 * math.pi, -3 * math.pi]
    for a in np.concatenate([rng.uniform(-20, 20, 2000), edges]):
        assert np.float64(wrap_angle_scalar(a)).tobytes() == wrap_angle(a).tobytes()
        assert compass_from_yaw(a) == float(np.mod(math.pi / 2 - a, 2 * math.pi))
