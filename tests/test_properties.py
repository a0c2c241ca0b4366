"""Property-based tests (issue 9): the invariants of the geometry and of the dataset format.

Hypothesis draws the inputs; `derandomize=True` makes every run draw the same examples, and the
example counts keep the file within a few seconds. Tolerances are float64 rounding on the
magnitudes drawn (metres up to 10 km, angles of a few turns), far below anything bevkit uses.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bevkit.data import schema as S
from bevkit.geometry import (BEV_AREA_M, BevGrid, GeoOrigin, box_corners, boxes_overlap,
                             ego_to_world, world_to_ego, wrap_angle)
from bevkit.render.bev import LAYER_INDEX
from bevkit.render.camera import Camera, world_to_ego_3d
from bevkit.sim.sensors import compass_from_yaw, targets_in_ego, yaw_from_compass

FAST = settings(max_examples=60, deadline=None, derandomize=True, database=None)

metres = st.floats(-1e4, 1e4, allow_nan=False)
angles = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False)
xy = st.tuples(metres, metres)
points = st.lists(xy, min_size=1, max_size=8).map(np.array)
# every BEV resolution with a whole number of pixels on the fixed 38.4 m side
grids = st.sampled_from([BevGrid(int(round(BEV_AREA_M * k)), k)
                         for k in (0.625, 1.25, 2.5, 5.0, 10.0)])


# -------------------------------------------------------------------------------------------------
# frames
# -------------------------------------------------------------------------------------------------
@FAST
@given(points, xy, angles)
def test_world_ego_round_trip_and_rigidity(p, ego, yaw):
    e = world_to_ego(p, ego, yaw)
    np.testing.assert_allclose(ego_to_world(e, ego, yaw), p, atol=1e-8)
    # a rotation and a translation: distances to the ego are kept
    np.testing.assert_allclose(np.hypot(*e.T), np.hypot(*(p - ego).T), atol=1e-8)


@FAST
@given(xy, angles, st.floats(0.0, 1e3), st.floats(-1e3, 1e3))
def test_ego_axes_point_forward_and_left(ego, yaw, ahead, left):
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    lft = np.array([-math.sin(yaw), math.cos(yaw)])
    world = np.asarray(ego) + ahead * fwd + left * lft
    np.testing.assert_allclose(world_to_ego(world[None], ego, yaw)[0], [ahead, left], atol=1e-8)


@FAST
@given(angles)
def test_wrap_angle_range_and_congruence(a):
    w = float(wrap_angle(a))
    assert -math.pi <= w < math.pi
    turns = (a - w) / (2 * math.pi)
    assert abs(turns - round(turns)) < 1e-9


def test_wrap_angle_edges():
    # just below -pi the modulo alone rounds up to 2 pi (this returned +pi before issue 9)
    for x in (np.nextafter(-math.pi, -4.0), -math.pi, math.pi, 3 * math.pi, -3 * math.pi):
        assert -math.pi <= float(wrap_angle(x)) < math.pi
    assert float(wrap_angle(math.pi)) == -math.pi


@FAST
@given(angles)
def test_compass_round_trip(yaw):
    c = compass_from_yaw(yaw)
    assert 0.0 <= c < 2 * math.pi
    assert abs(float(wrap_angle(yaw_from_compass(c) - yaw))) < 1e-9


# -------------------------------------------------------------------------------------------------
# the BEV raster
# -------------------------------------------------------------------------------------------------
@FAST
@given(grids, points)
def test_bev_pixels_round_trip(g, p):
    np.testing.assert_allclose(g.px_to_ego(g.ego_to_px(p)), p, atol=1e-9)
    uv = g.ego_to_px(p)
    np.testing.assert_allclose(g.ego_to_px(g.px_to_ego(uv)), uv, atol=1e-7)


@FAST
@given(grids, st.floats(-50, 50), st.floats(-50, 50), st.floats(-20, 20), st.floats(-20, 20))
def test_bev_pixels_are_ego_metres_scaled_heading_up(g, x, y, dx, dy):
    # dx metres forward is dx * px_per_m rows up; dy metres left is dy * px_per_m columns left
    u0, v0 = g.ego_to_px(np.array([[x, y]]))[0]
    u1, v1 = g.ego_to_px(np.array([[x + dx, y + dy]]))[0]
    k = g.px_per_m
    assert u1 - u0 == pytest.approx(-dy * k, abs=1e-9) and v1 - v0 == pytest.approx(-dx * k,
                                                                                     abs=1e-9)


@FAST
@given(grids, points, xy, angles)
def test_bev_affine_is_the_frame_transform(g, p, ego, yaw):
    a = g.world_to_px_affine(ego, yaw)
    np.testing.assert_allclose(p @ a[:, :2].T + a[:, 2], g.ego_to_px(world_to_ego(p, ego, yaw)),
                               atol=1e-6)


# -------------------------------------------------------------------------------------------------
# GNSS
# -------------------------------------------------------------------------------------------------
origins = st.builds(GeoOrigin, st.floats(-70, 70), st.floats(-180, 180), st.floats(-100, 3000))


@FAST
@given(origins, points, st.floats(-50, 50))
def test_gnss_local_round_trip(geo, p, z):
    lla = geo.to_gnss(p, z)
    np.testing.assert_allclose(geo.to_local(lla), p, atol=1e-6)       # micrometres
    np.testing.assert_allclose(lla[:, 2], geo.alt0 + z, atol=1e-9)
    np.testing.assert_allclose(geo.to_gnss(geo.to_local(lla), z), lla, rtol=0, atol=1e-9)


@FAST
@given(origins, points, xy, angles)
def test_targets_from_gnss_and_compass_are_the_ego_frame(geo, targets, ego, yaw):
    got = targets_in_ego(geo, geo.to_gnss(targets), geo.to_gnss(np.asarray(ego)),
                         compass_from_yaw(yaw))
    np.testing.assert_allclose(got, world_to_ego(targets, ego, yaw), atol=1e-5)


# -------------------------------------------------------------------------------------------------
# boxes
# -------------------------------------------------------------------------------------------------
boxes = st.tuples(xy, angles, st.floats(0.1, 20), st.floats(0.1, 10))


@FAST
@given(boxes, boxes)
def test_box_corners_and_overlap(a, b):
    qa, qb = (box_corners(np.array([c]), y, ln, w) for c, y, ln, w in (a, b))
    # the corners: centred on the box, sides of its width and length in turn
    np.testing.assert_allclose(qa[0].mean(0), a[0], atol=1e-8)
    sides = np.hypot(*(np.roll(qa[0], -1, 0) - qa[0]).T)
    np.testing.assert_allclose(sides, [a[3], a[2], a[3], a[2]], rtol=1e-9, atol=1e-8)
    assert boxes_overlap(qa, qa)[0]
    assert boxes_overlap(qa, qb)[0] == boxes_overlap(qb, qa)[0]
    # centred on a's centre, b overlaps it whatever its heading and size
    qc = box_corners(np.array([a[0]]), b[1], b[2], b[3])
    assert boxes_overlap(qa, qc)[0]
    # farther apart than their half-diagonals: never overlapping
    gap = np.hypot(*np.subtract(a[0], b[0])) - math.hypot(a[2], a[3]) / 2 - math.hypot(
        b[2], b[3]) / 2
    if gap > 1e-6:
        assert not boxes_overlap(qa, qb)[0]


# -------------------------------------------------------------------------------------------------
# cameras
# -------------------------------------------------------------------------------------------------
cameras = st.builds(
    Camera, st.just("cam"), st.integers(16, 640), st.integers(16, 480), st.floats(10, 170),
    st.floats(-3, 3), st.floats(-3, 3), st.floats(0.2, 4), st.floats(-180, 180),
    st.floats(-80, 80), st.floats(-180, 180))


@FAST
@given(cameras, st.floats(0, 1), st.floats(0, 1), st.floats(0.1, 500))
def test_a_pixel_ray_reprojects_to_the_same_pixel(cam, fu, fv, depth):
    u, v = fu * cam.width - 0.5, fv * cam.height - 0.5
    pc = depth * (np.linalg.inv(cam.K) @ np.array([u, v, 1.0]))     # on the ray, at this depth
    p_ego = (cam.T_ego_from_cam @ np.append(pc, 1.0))[:3]
    uv, z = cam.project_ego(p_ego)
    np.testing.assert_allclose(uv, [u, v], atol=1e-6)
    assert z == pytest.approx(depth, rel=1e-9)
    assert cam.in_image(uv, z, margin=1e-6)


@FAST
@given(cameras, st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-20, 20)))
def test_a_point_lies_on_the_ray_of_its_pixel(cam, p):
    p = np.array(p)
    uv, z = cam.project_ego(p)
    if z <= 1e-3:             # at or behind the camera: no pixel
        if z <= 0:
            assert np.isnan(uv).all()
        return
    ray = cam.R_cam_from_ego.T @ (np.linalg.inv(cam.K) @ np.array([*uv, 1.0]))
    d = p - cam.position
    assert np.linalg.norm(np.cross(d, ray)) <= 1e-7 * np.linalg.norm(d) * np.linalg.norm(ray)
    assert d @ ray > 0


@FAST
@given(cameras, st.tuples(metres, metres, st.floats(-5, 30)), xy, angles)
def test_world_projection_matrix_is_the_frame_chain(cam, p, ego, yaw):
    p = np.array(p)
    via_matrix = cam.world_to_cam_matrix(ego, yaw) @ np.append(p, 1.0)
    np.testing.assert_allclose(via_matrix, cam.ego_to_cam(world_to_ego_3d(p, ego, yaw)),
                               atol=1e-6)


# -------------------------------------------------------------------------------------------------
# the Parquet round trip: writer -> raw reader and torch reader
# -------------------------------------------------------------------------------------------------
def _value(name: str, tp):
    """A strategy for any value of one schema column."""
    import pyarrow as pa
    f32 = st.floats(width=32)                      # NaN and infinities included
    if name == "bev_layers":                        # drawn as (seed, density): 9 x 192 x 192 bits
        return st.tuples(st.integers(0, 2 ** 32 - 1), st.sampled_from([0.0, 0.02, 0.5, 1.0]))
    if name in S.CAMERA_COLUMNS:                    # a real JPEG, so the reader can decode it
        return st.integers(0, 2 ** 32 - 1)
    if pa.types.is_fixed_size_list(tp):
        inner = f32 if tp.value_type == pa.float32() else st.floats()
        return st.lists(inner, min_size=tp.list_size, max_size=tp.list_size)
    if pa.types.is_boolean(tp):
        return st.booleans()
    if pa.types.is_string(tp):
        return st.text(max_size=40)
    if pa.types.is_integer(tp):
        bits = tp.bit_width
        return st.integers(-2 ** (bits - 1), 2 ** (bits - 1) - 1)
    return f32 if tp == pa.float32() else st.floats()


ROW = st.fixed_dictionaries({n: _value(n, tp) for n, tp, _, _ in S.FRAME_COLUMNS
                             if n not in ("episode_id", "frame")})


def _materialise(drawn: dict, frame: int) -> tuple[dict, np.ndarray]:
    """The row the writer takes (JPEG bytes, packed bits) and its BEV layers."""
    from bevkit.data.writer import encode_jpeg, pack_bev
    row = dict(drawn, episode_id=0, frame=frame)
    seed, density = drawn["bev_layers"]
    layers = np.random.default_rng(seed).random(S.BEV_SHAPE) < density
    row["bev_layers"] = pack_bev(layers)
    for c in S.CAMERA_COLUMNS:
        rng = np.random.default_rng(drawn[c])
        small = rng.integers(0, 256, (S.CAMERA_SHAPE[0] // 16, S.CAMERA_SHAPE[1] // 16, 3))
        img = cv2.resize(small.astype(np.uint8), S.CAMERA_SHAPE[1::-1],
                         interpolation=cv2.INTER_LINEAR)
        row[c] = encode_jpeg(img, 92)
    return row, layers


def _write_dataset(root: Path, rows: list[dict], row_group_max: int) -> None:
    from bevkit.config import get_config
    from bevkit.data.writer import (FrameBuffer, ShardWriter, write_episodes_atomic,
                                    write_json_atomic)
    buf = FrameBuffer()
    for r in rows:
        buf.append(r)
    w = ShardWriter(root, 0, row_group_max=row_group_max)
    n = len(rows)
    rec = w.write_episode(buf.to_table(), {
        "episode_id": 0, "town": "Town01", "split": "train", "seed": 0, "frames": n,
        "duration_s": n / 10, "vehicles": 0, "pedestrians": 0, "weather_start": "{}",
        "weather_end": "{}", "noise_lateral": False, "noise_longitudinal": False,
        "noisy_frames": 0, "outcome": "ok", "infractions": 0, "route_completed_m": 0.0})
    entry = w.close()
    write_episodes_atomic(root / S.EPISODES_FILE, [rec])
    write_json_atomic(root / S.META_FILE, {
        "format": S.FORMAT_NAME, "schema_version": S.SCHEMA_VERSION, "shards": [entry],
        "config": get_config("tiny").to_dict(), "collect": {"row_group_frames": row_group_max}})


def _same(got, want, column: str) -> None:
    """Equal values; NaN equals NaN, and -0.0 is not 0.0 (bit-exact floats)."""
    if isinstance(want, float):
        assert (math.isnan(got) and math.isnan(want)) or (
            got == want and math.copysign(1, got) == math.copysign(1, want)), (column, got, want)
    elif isinstance(want, list):
        assert len(got) == len(want), column
        for g, w in zip(got, want):
            _same(g, w, column)
    else:
        assert got == want and type(got) is type(want), (column, got, want)


def _close(tensor, want) -> None:
    np.testing.assert_array_equal(tensor.numpy(), np.asarray(want, np.float32))


@settings(max_examples=20, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.lists(ROW, min_size=1, max_size=4), st.sampled_from([1, 2, 64]))
def test_rows_round_trip_through_the_writer_and_both_readers(drawn, row_group_max):
    import torch
    from bevkit.data.dataset import BevDataset
    from bevkit.data.tools import read_frame
    from bevkit.data.writer import unpack_bev
    made = [_materialise(d, k) for k, d in enumerate(drawn)]
    rows = [r for r, _ in made]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        _write_dataset(root, rows, row_group_max)
        # the raw reader: every column, bit for bit (JPEG and BEV bytes included)
        for k, row in enumerate(rows):
            got = read_frame(root, 0, k)
            for name in S.COLUMN_NAMES:
                _same(got[name], row[name], name)
            np.testing.assert_array_equal(unpack_bev(got["bev_layers"]), made[k][1])
        # the torch reader at the recorded sizes: decoded cameras, masks, layers, labels
        ds = BevDataset(root, "train", preset="tiny", fields=(
            "cameras", "masks", "layers", "red_light", "targets", "control", "executed",
            "measurements"), camera_size=S.CAMERA_SHAPE[1::-1], bev_size=S.BEV_SHAPE[1])
        assert len(ds) == len(rows)
        torch.set_num_threads(1)
        for k, (row, layers) in enumerate(made):
            s = ds[k]
            assert int(s["episode_id"]) == 0 and int(s["frame"]) == k
            for i, c in enumerate(S.CAMERA_COLUMNS):
                bgr = cv2.imdecode(np.frombuffer(row[c], np.uint8), cv2.IMREAD_COLOR)
                np.testing.assert_array_equal(s["cameras"][i].numpy(),
                                              bgr[:, :, ::-1].transpose(2, 0, 1))
            np.testing.assert_array_equal(s["layers"].numpy(), layers)
            want = layers[[LAYER_INDEX[c] for c in ds.mask_classes]]
            np.testing.assert_array_equal(s["masks"].numpy(), want.astype(np.float32))
            _close(s["red_light"], float(row["red_light"]))
            _close(s["targets"], np.reshape(row["target_ego"], (S.N_TARGETS, 2)))
            _close(s["control"], [row["expert_steer"], row["expert_throttle"],
                                  row["expert_brake"]])
            _close(s["executed"], [row["steer"], row["throttle"], row["brake"]])
            _close(s["measurements"], [row["throttle"], row["steer"], row["brake"],
                                       row["gear"] / 5.0, row["vel_x"], row["vel_y"]])
