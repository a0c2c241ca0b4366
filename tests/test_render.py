"""Camera model, weather and the CPU camera renderer (SPEC 8)."""

import math

import cv2
import numpy as np
import pytest

from bevkit import BevkitError
from bevkit.render.camera import Camera, CameraRig, default_rig
from bevkit.render.demo import add_vehicle, busy_snapshot, ego_at_light, empty_snapshot
from bevkit.render.scene import CameraRenderer, montage, red_lamp_centres
from bevkit.render.weather import PRESETS, Weather, preset, sample_weather
from bevkit.sim.ego import EGO_LENGTH
from bevkit.sim.layouts import get_town


@pytest.fixture(scope="module")
def town():
    return get_town("Town01")


@pytest.fixture(scope="module")
def renderer(town):
    return CameraRenderer(town)


def open_ground(town):
    """An ego pose on a straight lane, away from junctions, buildings and props mostly."""
    xy, yaw, _ = ego_at_light(town, 0, 45.0)
    return xy, yaw


# ---------------------------------------------------------------------------------- camera

def test_rig_matches_spec():
    rig = default_rig()
    assert rig.names == ("cam_left", "cam_front", "cam_right")
    for cam, yaw in zip(rig, (60.0, 0.0, -60.0)):
        assert (cam.width, cam.height, cam.fov_deg) == (320, 160, 100.0)
        assert (cam.x, cam.y, cam.z, cam.yaw_deg) == (1.3, 0.0, 2.3, yaw)
        d = cam.to_dict()
        assert np.allclose(d["K"], cam.K) and np.allclose(d["T_cam_from_ego"], cam.T_cam_from_ego)
        assert Camera.from_dict(d) == cam
    assert CameraRig.from_dict(rig.to_dict()) == rig
    # the left camera looks to +y (left) in the ego frame
    left = rig["cam_left"]
    fwd = left.R_cam_from_ego.T @ np.array([0, 0, 1.0])
    assert np.allclose(fwd, [math.cos(math.radians(60)), math.sin(math.radians(60)), 0])
    assert abs(rig["cam_front"].focal - 160 / math.tan(math.radians(50))) < 1e-9


def test_projection_matches_cv2():
    rng = np.random.default_rng(0)
    for cam in default_rig():
        yaw = math.radians(cam.yaw_deg)
        # points in front of the camera
        d = rng.uniform(2, 60, 200)
        az = yaw + rng.uniform(-0.8, 0.8, 200)
        pts = np.stack([cam.x + d * np.cos(az), d * np.sin(az), rng.uniform(0, 6, 200)], -1)
        uv, depth = cam.project_ego(pts)
        assert (depth > 0).all()
        rvec, tvec = cam.rvec_tvec
        ref, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, cam.K, np.zeros(5))
        assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-6
    # world projection = ego projection after the ego transform
    cam = default_rig()["cam_front"]
    ego_xy, ego_yaw = np.array([10.0, -5.0]), 0.7
    pw = np.array([[10 + 10 * math.cos(0.7), -5 + 10 * math.sin(0.7), 1.0]])
    uv, depth = cam.project_world(pw, ego_xy, ego_yaw)
    assert abs(uv[0, 0] - cam.principal_point[0]) < 1e-9 and abs(depth[0] - 8.7) < 1e-9


@pytest.mark.parametrize("kw, word", [({"fov_deg": 0}, "FOV"), ({"fov_deg": -10}, "FOV"),
                                      ({"fov_deg": 180}, "FOV"), ({"width": 0}, "width"),
                                      ({"height": -1}, "height"), ({"width": 3.5}, "width")])
def test_invalid_camera_rejected(kw, word):
    args = dict(name="cam_front", width=320, height=160, fov_deg=100.0)
    args.update(kw)
    with pytest.raises(BevkitError, match=word):
        Camera(**args)
    with pytest.raises(BevkitError):
        default_rig(**{{"fov_deg": "fov_deg", "width": "width", "height": "height"}[k]: v
                       for k, v in kw.items()})


# --------------------------------------------------------------------------------- weather

def test_weather_presets_sample_drift():
    assert set(PRESETS) >= {"noon", "sunset", "night", "fog", "rain", "cloudy"}
    with pytest.raises(BevkitError, match="unknown weather"):
        preset("snow")
    with pytest.raises(BevkitError, match="fog_density"):
        Weather(fog_density=150.0)
    a = sample_weather(np.random.default_rng(3))
    b = sample_weather(np.random.default_rng(3))
    assert a == b and Weather.from_dict(a.to_dict()).to_dict() == a.to_dict()
    w = preset("rain")
    rng = np.random.default_rng(1)
    seq = [w]
    for _ in range(600):
        seq.append(seq[-1].drift(rng, 0.1))
    assert seq[-1] != w
    for x in seq:  # stays in range and changes slowly
        assert 0 <= x.cloudiness <= 100 and 0 <= x.fog_density <= 100
    steps = [abs(p.sun_altitude_angle - q.sun_altitude_angle) for p, q in zip(seq, seq[1:])]
    assert max(steps) < 1.0
    assert preset("night").lighting().night > 0.95 and preset("noon").lighting().night < 0.05


# -------------------------------------------------------------------------------- renderer

def test_shapes_and_determinism(town, renderer):
    snap = busy_snapshot(town, 5, 30, 40)
    a = renderer.render(snap, preset("rain"))
    b = CameraRenderer(town, seed=0).render(snap, preset("rain"))
    assert list(a) == ["cam_left", "cam_front", "cam_right"]
    for k in a:
        assert a[k].shape == (160, 320, 3) and a[k].dtype == np.uint8
        assert a[k].tobytes() == b[k].tobytes()
    m = montage(a, np.zeros((192, 192, 3), np.uint8))
    assert m.shape == (160 + 320, 960, 3)


def _diff_mask(base, img, thr=40):
    return np.abs(img.astype(int) - base.astype(int)).max(-1) > thr


def test_car_ahead_and_left(town, renderer):
    xy, yaw = open_ground(town)
    empty = empty_snapshot(xy, yaw, len(town.lights))
    base = renderer.render(empty, preset("noon"))
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    cam_xy = xy + 1.3 * fwd
    snap = empty_snapshot(xy, yaw, len(town.lights))
    add_vehicle(snap, cam_xy + 10 * fwd, yaw, 0, (30, 30, 200))
    img = renderer.render(snap, preset("noon"))
    m = _diff_mask(base["cam_front"], img["cam_front"])
    assert m.sum() > 500
    vs, us = np.nonzero(m)
    assert abs(us.mean() - 159.5) < 8
    assert not _diff_mask(base["cam_left"], img["cam_left"]).any()
    assert not _diff_mask(base["cam_right"], img["cam_right"]).any()
    # 10 m away, 60 deg to the left: in the left image (centred), not in the right one
    a = yaw + math.radians(60)
    snap = empty_snapshot(xy, yaw, len(town.lights))
    add_vehicle(snap, cam_xy + 10 * np.array([math.cos(a), math.sin(a)]), a, 0, (200, 60, 30))
    img = renderer.render(snap, preset("noon"))
    m = _diff_mask(base["cam_left"], img["cam_left"])
    assert m.sum() > 500
    assert abs(np.nonzero(m)[1].mean() - 159.5) < 12
    assert not _diff_mask(base["cam_right"], img["cam_right"]).any()


def _lamp_pixels(img):
    b, g, r = (img[..., i].astype(int) for i in range(3))
    red = (r > 180) & (r > 2 * g) & (r > 2 * b)
    green = (g > 180) & (g > 1.6 * r) & (g > 1.3 * b)
    return red, green


@pytest.mark.parametrize("name", ["Town01", "Town03"])
def test_red_light_lamps(name):
    town = get_town(name)
    r = CameraRenderer(town)
    li = 0
    xy, yaw, _ = ego_at_light(town, li, 12.0 if town.light_style == "near" else 6.0)
    cam = "cam_front"
    snap = empty_snapshot(xy, yaw, len(town.lights))
    states = {}
    for st in (0, 2):
        snap.light_state = np.full(len(town.lights), st)
        states[st] = r.render(snap, preset("noon"))
    red_r, green_r = _lamp_pixels(states[2][cam])
    red_g, green_g = _lamp_pixels(states[0][cam])
    assert red_r.sum() >= 3, "red lamp not visible when the light is red"
    assert red_g.sum() == 0, "red lamp lit when the light is green"
    assert green_g.sum() >= 3 and green_r.sum() == 0


def test_night_darker_and_fog_contrast(town, renderer):
    snap = busy_snapshot(town, 2, 30, 40)
    noon = renderer.render(snap, preset("noon"))
    night = renderer.render(snap, preset("night"))
    for k in noon:
        assert night[k].mean() < 0.5 * noon[k].mean()
    # lit headlights / lamps: some bright pixels remain at night
    assert max(int(night[k].max()) for k in night) > 200
    # fog lowers the contrast of a car 40 m ahead against what is behind it
    xy, yaw = open_ground(town)
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    empty = empty_snapshot(xy, yaw, len(town.lights))
    car = empty_snapshot(xy, yaw, len(town.lights))
    add_vehicle(car, xy + 41.3 * fwd, yaw, 0, (25, 25, 25))
    contrast = {}
    for name, w in (("clear", Weather(35.0, 45.0, 20.0, name="clear")), ("fog", preset("fog"))):
        a = renderer.render(empty, w)["cam_front"].astype(float)
        b = renderer.render(car, w)["cam_front"].astype(float)
        contrast[name] = np.abs(a - b).max(-1)
    mask = contrast["clear"] > 20
    assert mask.sum() > 20
    assert contrast["fog"][mask].mean() < 0.5 * contrast["clear"][mask].mean()
    # wet road is darker than dry
    dry = renderer.render(snap, Weather(40.0, 300.0, 90.0, name="overcast"))
    wet = renderer.render(snap, Weather(40.0, 300.0, 90.0, wetness=90.0, name="wet"))
    assert wet["cam_front"][120:].mean() < dry["cam_front"][120:].mean()


def test_scaled_rig_and_empty_town(town):
    rig = default_rig(64, 32)
    r = CameraRenderer(town, rig)
    snap = empty_snapshot(*open_ground(town), len(town.lights))
    out = r.render(snap, preset("sunset"))
    assert all(v.shape == (32, 64, 3) for v in out.values())


@pytest.mark.parametrize("name", ["Town01", "Town02"])
def test_near_side_lamps_seen_from_the_stop_line(name):
    """A car anywhere in a near-side stop zone sees its own light's lit lamp whole, red or
    green, in the front or right camera: red and green must not render the same images there
    (reports/cpu/redlight). The ego centre stands from 0 m (the nose 2.3 m past the line: the
    autopilot overshoots that far under its perturbations) to 8 m (the zone's end) before the
    line. A 0.4 m lamp 5 m away covers about 100 px at 320x160. The session-6 lights (the head
    1.5 m higher, facing straight down the approach) showed 0 px with the centre 0.7 m before
    the line and 36-75 px at 1.0-2.0 m."""
    town = get_town(name)
    r = CameraRenderer(town)
    for li in range(len(town.lights)):
        for before_m in (0.0, 0.7, 1.5, EGO_LENGTH / 2 + 0.5, 5.0, 8.0):
            xy, yaw, _ = ego_at_light(town, li, before_m)
            snap = empty_snapshot(xy, yaw, len(town.lights))
            lit = {}                      # light state -> (red px, green px) over both cameras
            for st in (0, 2):
                snap.light_state = np.full(len(town.lights), 1)        # the others yellow
                snap.light_state[li] = st
                imgs = r.render(snap, preset("noon"))
                px = [_lamp_pixels(imgs[c]) for c in ("cam_front", "cam_right")]
                lit[st] = (sum(int(red.sum()) for red, _ in px),
                           sum(int(g.sum()) for _, g in px))
            (red_r, green_r), (red_g, green_g) = lit[2], lit[0]
            where = f"{name} light {li}, {before_m:.1f} m before the line"
            assert red_r >= 100 and green_r == 0, f"{where}: red not seen ({red_r} px)"
            assert green_g >= 100 and red_g == 0, f"{where}: green not seen ({green_g} px)"


@pytest.mark.parametrize("name", ["Town03", "Town04", "Town05", "Town06"])
def test_far_side_lamp_lies_in_the_red_light_crop(name):
    """The cpu red-light classifier's far-side crop (`FAR_LIGHT_CROP`) holds the ego's
    own far-side lamp from anywhere in the stop zone (the centre 0-8 m before the line): every
    red lamp pixel of the front camera falls inside the box, and there are at least 6 of them
    (3-4 px wide at 320x160, about 1.5 px in the 160x80 whole-image view)."""
    from bevkit.models.redlight import FAR_LIGHT_CROP
    cam, x0, y0, w, h = FAR_LIGHT_CROP
    town = get_town(name)
    r = CameraRenderer(town)
    H, W = r.rig[cam].height, r.rig[cam].width
    c0, r0, c1, r1 = round(x0 * W), round(y0 * H), round((x0 + w) * W), round((y0 + h) * H)
    for li in range(0, len(town.lights), 3):
        for before_m in (0.0, 2.0, 4.0, 6.0, 8.0):
            xy, yaw, _ = ego_at_light(town, li, before_m)
            snap = empty_snapshot(xy, yaw, len(town.lights))
            snap.light_state = np.full(len(town.lights), 1)        # the others yellow
            snap.light_state[li] = 2
            red, _ = _lamp_pixels(r.render(snap, preset("noon"))[cam])
            ys, xs = np.nonzero(red)
            where = f"{name} light {li}, {before_m:.1f} m before the line"
            assert xs.size >= 6, f"{where}: {xs.size} red px in {cam}"
            assert c0 <= xs.min() and xs.max() < c1 and r0 <= ys.min() and ys.max() < r1, \
                f"{where}: red px x {xs.min()}-{xs.max()}, y {ys.min()}-{ys.max()} outside " \
                f"the crop x {c0}-{c1}, y {r0}-{r1}"


@pytest.mark.parametrize("name", ["Town01", "Town04"])
def test_red_lamp_centre_projects_onto_the_rendered_red_lamp(name):
    """`red_lamp_centres` (what tools/redlight_stops.py projects to check the crop box against
    real stops) is where the renderer draws the red lamp: its projection lies within 1 px of the
    centroid of the lit red pixels, for several lights and distances."""
    town = get_town(name)
    r = CameraRenderer(town)
    lamps = red_lamp_centres(town)
    assert lamps.shape == (len(town.lights), 3)
    cam = "cam_front"
    for li in range(0, len(town.lights), 4):
        for before_m in (8.0, 14.0):
            xy, yaw, _ = ego_at_light(town, li, before_m)
            snap = empty_snapshot(xy, yaw, len(town.lights))
            snap.light_state = np.full(len(town.lights), 1)        # the others yellow
            snap.light_state[li] = 2
            red, _ = _lamp_pixels(r.render(snap, preset("noon"))[cam])
            (uv,), (depth,) = r.rig[cam].project_world(lamps[li][None], xy, yaw)
            ys, xs = np.nonzero(red)
            where = f"{name} light {li}, {before_m:.0f} m before the line"
            assert depth > 0 and xs.size >= 4, f"{where}: {xs.size} red px"
            assert abs(xs.mean() - uv[0]) < 1.0 and abs(ys.mean() - uv[1]) < 1.0, \
                f"{where}: red px centroid ({xs.mean():.1f}, {ys.mean():.1f}), lamp {uv}"


def test_turn_homography_is_the_rotation_about_the_camera_centre():
    """`Camera.turn_homography(d)` maps where a point projects to where it projects once the
    ego turned by d about the camera's vertical axis (exact for every camera of the rig), and a
    left turn moves a point straight ahead right by f tan(d)."""
    rng = np.random.default_rng(0)
    for cam in default_rig():
        c = cam.position
        ahead = cam.R_cam_from_ego.T @ np.array([0.0, 0.0, 1.0])
        pts = c + 20.0 * ahead + rng.normal(0.0, 4.0, (200, 3))
        for deg in (5.5, -3.0, 12.0):
            a = math.radians(deg)
            rz_inv = np.array([[math.cos(a), math.sin(a), 0], [-math.sin(a), math.cos(a), 0],
                               [0, 0, 1.0]])                # ego-frame points after a left turn
            uv, depth = cam.project_ego(pts)
            uv2, depth2 = cam.project_ego(c + (pts - c) @ rz_inv.T)
            h = np.c_[uv, np.ones(len(uv))] @ cam.turn_homography(deg).T
            ok = (depth > 1.0) & (depth2 > 1.0)
            assert ok.sum() > 150
            assert np.abs(h[ok, :2] / h[ok, 2:] - uv2[ok]).max() < 1e-9
    front = default_rig()["cam_front"]
    cx, cy = front.principal_point
    h = front.turn_homography(5.0) @ np.array([cx, cy, 1.0])
    assert h[0] / h[2] - cx == pytest.approx(front.focal * math.tan(math.radians(5.0)), abs=1e-9)
    assert h[1] / h[2] == pytest.approx(cy, abs=1e-9)
    assert np.allclose(front.turn_homography(0.0), np.eye(3))


def test_turned_views_put_the_lamp_where_a_turned_ego_sees_it():
    """`turn_views` of a rendering looks like the rendering with the ego turned: a far-side red
    lamp's centroid lands within 1 px of where the renderer draws it for the ego turned by the
    same angle about the front camera; the filled-in edge strip repeats the border pixels."""
    from bevkit.render.camera import turn_views
    town = get_town("Town05")
    r = CameraRenderer(town)
    cam = r.rig["cam_front"]
    li = 2
    xy, yaw, _ = ego_at_light(town, li, 3.0)
    cam_xy = np.asarray(xy) + cam.x * np.array([math.cos(yaw), math.sin(yaw)])

    def red_centroid(img):
        red, _ = _lamp_pixels(img)
        ys, xs = np.nonzero(red)
        assert xs.size >= 4
        return xs.mean(), ys.mean()

    def render(xy_, yaw_):
        snap = empty_snapshot(xy_, yaw_, len(town.lights))
        snap.light_state = np.full(len(town.lights), 1)
        snap.light_state[li] = 2
        return r.render(snap, preset("noon"))

    base = render(xy, yaw)
    for deg in (-5.5, 4.0):
        a = yaw + math.radians(deg)          # the ego turned about the front camera's centre
        turned = render(cam_xy - cam.x * np.array([math.cos(a), math.sin(a)]), a)
        views = turn_views(np.stack([base[n] for n in r.rig.names]), list(r.rig), deg)
        u, v = red_centroid(views[r.rig.names.index("cam_front")])
        u2, v2 = red_centroid(turned["cam_front"])
        assert abs(u - u2) < 1.0 and abs(v - v2) < 1.0, (deg, (u, v), (u2, v2))
        assert abs(u - red_centroid(base["cam_front"])[0]) > 8      # it did move
    left = turn_views(base["cam_front"][None], [cam], 10.0)[0]      # the image moves right
    # the strip brought in from outside repeats the edge column: each of its pixels is a
    # (bilinear) mix of two vertically adjacent edge pixels
    edge = base["cam_front"][:, 0].astype(float)
    a_, b_ = edge[:-1][None], edge[1:][None]
    px = left[:, :5].reshape(-1, 1, 3).astype(float)
    t = np.clip(((px - b_) * (a_ - b_)).sum(-1, keepdims=True)
                / np.maximum(((a_ - b_) ** 2).sum(-1, keepdims=True), 1e-9), 0.0, 1.0)
    assert np.abs(px - (t * a_ + (1 - t) * b_)).max(-1).min(-1).max() <= 1.5
    with pytest.raises(BevkitError, match="scale the camera"):
        turn_views(base["cam_front"][None, ::2, ::2], [cam], 1.0)
