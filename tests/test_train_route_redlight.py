"""Route-transformer and red-light trainers and evaluations (SPEC 3, 6, 7, 10, 11, 14)."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from bevkit import BevkitError
from bevkit.cli import main
from bevkit.config import get_config
from bevkit.data import schema as S
from bevkit.data.dataset import BevDataset
from bevkit.geometry import BevGrid, GeoOrigin, world_to_ego
from bevkit.sim.ego import Control
from bevkit.sim.sensors import Sensors, targets_in_ego
from bevkit.sim.town import GREEN, RED


def _cli(*argv, capsys=None):
    rc = main([str(a) for a in argv])
    assert rc == 0, f"bevkit {' '.join(map(str, argv))} returned {rc}"


# -------------------------------------------------------------------------------------------------
# shared tiny dataset and runs (module scope)
# -------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """2 episodes x 4 s, Town01 (val, near-side lights) and Town03 (train, far-side lights),
    noise-free GNSS so the recorded ego-frame targets can be checked exactly."""
    root = tmp_path_factory.mktemp("rr") / "tiny"
    _cli("collect", "--out", root, "--episodes", 2, "--seconds", 4, "--preset", "tiny",
         "--towns", "Town01,Town03", "--val-share", 0.5, "--seed", 1, "--workers", 1,
         "--quiet", "--set", "sim.gnss_sigma_m=0")
    meta = json.loads((root / "meta.json").read_text())
    assert meta["counts"]["per_split"]["train"]["frames"] > 0
    assert meta["counts"]["per_split"]["val"]["frames"] > 0
    return root


@pytest.fixture(scope="module")
def route_run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "route"
    _cli("train", "route", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1)
    return out


@pytest.fixture(scope="module")
def redlight_run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "redlight"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1)
    return out


# -------------------------------------------------------------------------------------------------
# (a) the waypoint frame
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw_deg, target_world, want", [
    (0.0, (10.0, 0.0), (10.0, 0.0)),        # 10 m ahead, heading east
    (90.0, (0.0, 10.0), (10.0, 0.0)),       # 10 m ahead, heading north
    (90.0, (-10.0, 0.0), (0.0, 10.0)),      # heading north, 10 m west is 10 m to the left
    (90.0, (10.0, 0.0), (0.0, -10.0)),      # ... and east is to the right
    (-135.0, (-3.0 * math.sqrt(2), -3.0 * math.sqrt(2)), (6.0, 0.0)),
])
def test_targets_in_ego_frame_from_noise_free_gnss_and_compass(yaw_deg, target_world, want):
    geo = GeoOrigin(49.0, 8.0, 100.0)
    ego = np.array([120.0, -340.0])
    sensors = Sensors(geo, 0.0, np.random.default_rng(0))
    reading = sensors.read(ego, math.radians(yaw_deg), 5.0, 0.1)
    target = geo.to_gnss(ego + np.array([target_world]))
    rel = targets_in_ego(geo, target, reading["gnss"], reading["compass"])
    np.testing.assert_allclose(rel[0], want, atol=0.1)


def test_world_next_targets_point_ahead_on_the_route_is_straight_ahead():
    from bevkit.sim.world import World
    w = World("Town01", get_config("tiny", ["sim.gnss_sigma_m=0", "sim.vehicles=0",
                                            "sim.pedestrians=0"]), seed=3)
    r = w.route
    ahead = np.flatnonzero(r.target_index > w.progress)[0]
    h = w.ego.heading
    r.targets[ahead] = w.ego.position + 10.0 * np.array([math.cos(h), math.sin(h)])
    r.targets[ahead + 1] = w.ego.position + 10.0 * np.array([-math.sin(h), math.cos(h)])
    local, gnss, rel = w.next_targets(5)
    np.testing.assert_allclose(rel[0], (10.0, 0.0), atol=0.1)
    np.testing.assert_allclose(rel[1], (0.0, 10.0), atol=0.1)     # a point to the left


def test_recorded_targets_are_the_route_targets_in_the_ego_frame(data):
    """With noise-free GNSS the collected target_ego equals the recorded local targets in the
    recorded ego pose's frame (and the reader serves exactly that column)."""
    f = sorted((data / "data").rglob("*.parquet"))[0]
    t = pq.read_table(f, columns=["ego_x", "ego_y", "ego_yaw", "target_local", "target_ego"])
    d = t.to_pydict()
    for k in range(0, t.num_rows, 7):
        local = np.asarray(d["target_local"][k]).reshape(-1, 2)
        want = world_to_ego(local, (d["ego_x"][k], d["ego_y"][k]), d["ego_yaw"][k])
        np.testing.assert_allclose(np.asarray(d["target_ego"][k]).reshape(-1, 2), want, atol=0.1)
    ds = BevDataset(data, "all", fields=("targets",), preset="tiny")
    item = ds[3]
    assert item["targets"].shape == (5, 2)
    assert item["targets"][0, 0] > 0     # the next target is ahead


# -------------------------------------------------------------------------------------------------
# (b) the red-light label
# -------------------------------------------------------------------------------------------------
def _recorded_label(rec, spec, world) -> bool:
    """The red_light value the collector writes for the world's current state."""
    from bevkit.data.noiser import EpisodeNoiser
    snap = world.snapshot()
    layers = np.zeros(S.BEV_SHAPE, bool)
    imgs = {c: np.zeros((8, 16, 3), np.uint8) for c in S.CAMERA_COLUMNS}
    clean = Control(0.0, 0.0, 0.0)
    ex, pert = EpisodeNoiser(rec.c.noise, np.random.default_rng(0), False, False)(
        clean, float(world.ego.speed), float(world.t))
    row = rec._row(spec, 0, world, snap, layers, imgs, clean, ex, pert, [])
    return bool(row["red_light"])


def test_red_light_label_is_the_stop_zone_rule_on_scripted_approaches():
    from bevkit.data.collect import CollectConfig, EpisodeRecorder, episode_spec
    from bevkit.sim.world import World
    c = CollectConfig(towns=["Town01"], episodes=1, preset="tiny",
                      overrides=["sim.vehicles=0", "sim.pedestrians=0", "sim.gnss_sigma_m=0"])
    rec = EpisodeRecorder(c)
    spec = episode_spec(c, 0)
    w = World("Town01", rec.cfg, seed=0)
    town = w.town
    li = 0
    lane = town.lights[li].approach_lanes[0]
    L = float(town.lanes.length[lane])
    z = int(np.flatnonzero(town.stop_zone_lane == lane)[0])
    zone_len = float(town.stop_zone_s[z, 1] - town.stop_zone_s[z, 0])
    assert zone_len == pytest.approx(8.0)            # SPEC 4: 8 m back from the stop line

    def rule(s, state, reverse):
        """SPEC 4: inside the stop zone (the last 8 m of the approach lane, lane-wide) of a red
        light, on a lane it travels along."""
        return state == RED and L - zone_len <= s <= L and not reverse

    labels = []
    # one scripted approach at red, one at green, one driving the wrong way, at 1 m steps
    for state in (RED, GREEN):
        for reverse in (False, True):
            for s in np.arange(L - 19.5, L - 0.4, 1.0):
                p, h = town.lanes.position(np.array([lane]), np.array([s]))
                w.ego.position[:] = p[0]
                w.ego.heading = float(h[0] + (math.pi if reverse else 0.0))
                w.light_state = np.where(np.arange(len(town.lights)) == li, state,
                                         GREEN).astype(np.int8)
                w.reading = w.sensors.read(w.ego.position, w.ego.heading, 0.0, w.dt)
                got = _recorded_label(rec, spec, w)
                assert got == rule(s, state, reverse), (s, state, reverse)
                labels.append(got)
    assert sum(labels) >= 5 and len(labels) - sum(labels) >= 5


def test_recorded_red_light_column_equals_the_rule_on_every_frame(data):
    """The whole tiny dataset: each frame's label equals the stop-zone rule on the recorded
    pose, with the light states of the deterministic light cycles at the frame's time."""
    from bevkit.sim.infractions import InfractionMonitor
    from bevkit.sim.layouts import get_town
    from bevkit.sim.lights import LightCycles
    ep = pq.read_table(data / "episodes.parquet").to_pydict()
    town_of = dict(zip(ep["episode_id"], ep["town"]))
    n, mons = 0, {}
    for f in sorted((data / "data").rglob("*.parquet")):
        d = pq.read_table(f, columns=["episode_id", "t", "ego_x", "ego_y", "ego_yaw",
                                      "red_light"]).to_pydict()
        for k in range(len(d["t"])):
            name = town_of[d["episode_id"][k]]
            if name not in mons:
                town = get_town(name)
                mons[name] = (InfractionMonitor(town, 90.0), LightCycles(town))
            mon, cycles = mons[name]
            want = mon.affected_by_red((d["ego_x"][k], d["ego_y"][k]), d["ego_yaw"][k],
                                       cycles.state(d["t"][k]))
            assert bool(d["red_light"][k]) == bool(want)
            n += 1
    assert n == 80


# -------------------------------------------------------------------------------------------------
# augmentation and the junction rule
# -------------------------------------------------------------------------------------------------
def test_mirror_maps_a_waypoint_pixel_onto_the_mirrored_waypoint():
    from bevkit.train.route import RouteTask, mirror
    grid = BevGrid(48, 1.25)
    wp = torch.tensor([[[12.0, 6.0]] * 5])
    u, v = np.round(grid.ego_to_px(wp[0, 0].numpy())).astype(int)
    masks = torch.zeros(1, 3, 48, 48)
    masks[0, 2, v, u] = 1.0
    m2, w2 = mirror(masks, wp, torch.tensor([True]))
    assert w2[0, 0].tolist() == [12.0, -6.0]
    u2, v2 = np.round(grid.ego_to_px(w2[0, 0].numpy())).astype(int)
    assert m2[0, 2, v2, u2] == 1.0 and m2.sum() == 1.0
    m3, w3 = mirror(masks, wp, torch.tensor([False]))
    assert torch.equal(m3, masks) and torch.equal(w3, wp)
    # deterministic from the rng the loop passes in
    task = RouteTask("tiny", {})
    batch = {"frame": torch.arange(16), "masks": torch.rand(16, 3, 48, 48),
             "targets": torch.randn(16, 5, 2)}
    a = task.augment(batch, np.random.default_rng([0, 5]))
    b = task.augment(batch, np.random.default_rng([0, 5]))
    assert torch.equal(a["masks"], b["masks"]) and torch.equal(a["targets"], b["targets"])
    flipped = (a["targets"][:, 0, 1] != batch["targets"][:, 0, 1])
    assert 0 < int(flipped.sum()) < 16


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2])
@pytest.mark.parametrize("shift_px", [4, -9])
def test_ego_shift_is_the_raster_seen_from_the_shifted_ego(yaw, shift_px):
    """Rendered from an ego moved sideways by whole pixels, the road, route and lane layers
    equal the shifted layers of the original pose pixel for pixel (outside the uncovered band),
    and a waypoint's pixel moves with them."""
    from bevkit.render.bev import LAYER_INDEX, BevRenderer
    from bevkit.render.demo import empty_snapshot
    from bevkit.sim.layouts import get_town
    from bevkit.train.route import ego_shift
    town, grid = get_town("Town01"), BevGrid(96, 2.5)
    renderer = BevRenderer(town, grid)
    fwd, left = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    ego = np.array([100.0, 50.0])
    route = ego + np.arange(30.0)[:, None] * fwd

    def layers(xy):
        snap = empty_snapshot(xy, yaw, n_lights=len(town.lights))
        snap.route_xy = route
        lay = renderer.layers(snap)
        return torch.from_numpy(lay[[LAYER_INDEX[k] for k in ("road", "route", "lane")]]).float()

    d = shift_px / grid.px_per_m
    here, there = layers(ego), layers(ego + d * left)
    assert here[0].sum() > 500 and here[1].sum() > 50 and here[2].sum() > 50   # a street
    wp = torch.tensor([[[12.0, 1.0]] * 5])
    m, w = ego_shift(here[None], wp, torch.tensor([shift_px]), grid.px_per_m)
    seen = slice(shift_px, None) if shift_px > 0 else slice(None, shift_px)
    assert torch.equal(m[0][..., seen], there[..., seen])
    band = slice(None, shift_px) if shift_px > 0 else slice(shift_px, None)
    assert m[0][..., band].sum() == 0                                    # uncovered: empty
    assert w[0, :, 1].tolist() == pytest.approx([1.0 - d] * 5) and w[0, 0, 0] == 12.0
    u, v = np.round(grid.ego_to_px(wp[0, 0].numpy())).astype(int)
    u2, v2 = np.round(grid.ego_to_px(w[0, 0].numpy())).astype(int)
    assert (u2 - u, v2 - v) == (shift_px, 0)
    m0, w0 = ego_shift(here[None], wp, torch.tensor([0]), grid.px_per_m)   # no shift: unchanged
    assert torch.equal(m0[0], here) and torch.equal(w0, wp)


def test_ego_shift_augmentation_is_reproducible_and_refuses_bad_values():
    from bevkit.train.route import task_and_config
    task, cfg = task_and_config("tiny", shift_m=3.0, shift_p=0.5)
    assert cfg.options["shift_m"] == 3.0 and cfg.options["shift_p"] == 0.5
    batch = {"frame": torch.arange(32), "masks": torch.rand(32, 3, 48, 48),
             "targets": torch.randn(32, 5, 2)}
    task.flip_p = 0.0
    a = task.augment(batch, np.random.default_rng([0, 5]))
    b = task.augment(batch, np.random.default_rng([0, 5]))
    assert torch.equal(a["masks"], b["masks"]) and torch.equal(a["targets"], b["targets"])
    dy = (a["targets"][:, 0, 1] - batch["targets"][:, 0, 1]).numpy()
    moved = np.abs(dy) > 1e-6
    assert 0 < moved.sum() < 32 and np.abs(dy).max() <= 3.0 + 0.5 / 1.25
    assert np.allclose(dy * 1.25, np.round(dy * 1.25), atol=1e-4)     # whole pixels
    assert "shift_m" not in task_and_config("tiny")[1].options        # off: options unchanged
    with pytest.raises(BevkitError, match="needs --ego-shift"):
        task_and_config("tiny", shift_p=0.3)
    with pytest.raises(BevkitError, match="probability"):
        task_and_config("tiny", shift_m=2.0, shift_p=1.5)


def test_redlight_shuffle_buffer_mixes_row_groups_reproducibly():
    from bevkit.train.redlight import ShuffleBuffer

    def run():
        buf, out = ShuffleBuffer(64), []
        for step in range(40):      # batches of 16 consecutive frames, as row groups give them
            frames = torch.arange(step * 16, step * 16 + 16)
            o = buf({"frame": frames, "red_light": (frames // 64 % 2).float()},
                    np.random.default_rng([0, step]))
            assert torch.equal(o["red_light"], (o["frame"] // 64 % 2).float())   # rows intact
            out.append(o["frame"])
        return torch.stack(out)

    a, b = run(), run()
    assert torch.equal(a, b)
    assert len(buf_frames := a.reshape(-1).tolist()) == 640 and len(set(buf_frames)) > 560
    spread = (a.max(1).values - a.min(1).values).float().mean()
    assert spread > 40                 # a batch spans several of the incoming batches
    assert a.max() < 640


def test_junction_rule_area_ahead_of_the_ego():
    from bevkit.eval.route import near_junction
    discs = np.array([[20.0, 0.0, 6.0]])                   # a junction 20 m east
    xy = np.zeros((5, 2))
    yaw = np.radians([0.0, 180.0, 90.0, 0.0, 90.0])
    got = near_junction(xy, yaw, discs)
    # ahead | behind (30+ m is outside the 8 m behind the ego) | to the right, 20 m: outside
    # the 19.2 m half width by less than the radius | ahead | right
    assert got.tolist() == [True, False, True, True, True]
    far = near_junction(np.array([[-20.0, 0.0]]), np.array([0.0]), discs)   # 40 m ahead
    assert far.tolist() == [False]
    side = near_junction(np.array([[0.0, 0.0]]), np.array([math.pi / 2]),
                         np.array([[30.0, 10.0, 5.0]]))                      # 30 m right
    assert side.tolist() == [False]


# -------------------------------------------------------------------------------------------------
# (c) end to end: train, evaluate through the CLI, files
# -------------------------------------------------------------------------------------------------
def test_route_trains_and_evaluates_through_the_cli(data, route_run, tmp_path, capsys):
    for f in ("train.json", "best.pt", "best.json", "last.pt", "curve.csv", "curve.png"):
        assert (route_run / f).exists(), f
    rec = json.loads((route_run / "best.json").read_text())
    assert rec["task"] == "route" and rec["metric"] == "iou"
    assert rec["model_spec"]["model"] == "route_transformer"
    assert rec["train"]["optimizer"] == "adam" and rec["train"]["lr"] == 1e-3
    capsys.readouterr()
    out = tmp_path / "ev"
    _cli("eval", "route", "--ckpt", route_run, "--data", data, "--json", "--threads", 1,
         "--out", out, "--examples", 2)
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 40
    s = res["subsets"]
    assert s["junction"]["frames"] + s["non_junction"]["frames"] == s["all"]["frames"] == 40
    for k in ("iou", "iou_junction", "iou_non_junction"):
        assert res[k] is None or 0.0 <= res[k] <= 1.0
    for f in ("route_val.json", "route_val.md", "route_val.png"):
        assert (out / f).exists(), f
    assert "| ground truth |" in (out / "route_val.md").read_text()


def test_route_eval_with_the_ego_shifted_a_lane(data, route_run, tmp_path, capsys):
    capsys.readouterr()
    _cli("eval", "route", "--ckpt", route_run, "--data", data, "--json", "--threads", 1,
         "--out", tmp_path, "--examples", 2, "--ego-shift", 3.5)
    res = json.loads(capsys.readouterr().out)
    assert res["ego_shift_m"] == 3.2                # 4 whole pixels at the tiny 1.25 px/m
    assert res["frames"] == 40 and "ego shifted +-3.2 m" in res["inputs"]
    assert (tmp_path / "route_val_shift3.2m.json").exists()
    assert not (tmp_path / "route_val.json").exists()
    _cli("eval", "route", "--ckpt", route_run, "--data", data, "--json", "--threads", 1,
         "--out", tmp_path, "--examples", 2)
    plain = json.loads(capsys.readouterr().out)
    assert plain["ego_shift_m"] == 0.0 and plain["inputs"] == "ground truth"
    # the same frames with the route moved 3.2 m sideways: all of it still in the 38.4 m view,
    # and the example panels (masks, route) differ
    assert res["subsets"]["all"]["gt_pixels"] == plain["subsets"]["all"]["gt_pixels"] > 0
    import cv2
    a, b = (cv2.imread(str(tmp_path / f)) for f in ("route_val_shift3.2m.png", "route_val.png"))
    assert a.shape == b.shape and (a != b).any()
    rc = main(["eval", "route", "--ckpt", str(route_run), "--data", str(data), "--ego-shift",
               "3", "--masks-from", str(route_run), "--out", str(tmp_path / "refused")])
    assert rc == 2 and "--ego-shift" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()


def test_redlight_trains_and_evaluates_through_the_cli(data, redlight_run, tmp_path, capsys):
    rec = json.loads((redlight_run / "best.json").read_text())
    assert rec["task"] == "redlight" and rec["metric"] == "f1"
    assert rec["model_spec"]["input_shape"] == [3, 32, 64]
    assert rec["val"]["train_frames"] == 40 and "train_positive_share" in rec["val"]
    capsys.readouterr()
    out = tmp_path / "ev"
    _cli("eval", "redlight", "--ckpt", redlight_run, "--data", data, "--split", "all", "--json",
         "--threads", 1, "--out", out, "--examples", 2)
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 80
    st = res["styles"]
    assert st["near"]["n"] == 40 and st["far"]["n"] == 40         # Town01 and Town03
    assert st["all"]["confusion"][0][0] + st["all"]["confusion"][0][1] == st["all"]["n_neg"]
    assert res["style_of_town"] == {"Town01": "near", "Town03": "far"}
    assert res["train_balance"]["frames"] == 40
    for f in ("redlight_all.json", "redlight_all.md", "redlight_all.png"):
        assert (out / f).exists(), f


# -------------------------------------------------------------------------------------------------
# (d) resume
# -------------------------------------------------------------------------------------------------
def test_resumed_route_run_continues_from_the_saved_step(data, tmp_path):
    from bevkit.train.route import task_and_config
    from bevkit.train.supervised import train
    task, cfg = task_and_config("tiny", max_steps=8, threads=1)
    first = train(task, cfg, data, tmp_path / "r", progress=False, stop_after=3)
    assert first["step"] == 3 and first["stopped"] == "stop_after"
    task, cfg = task_and_config("tiny", max_steps=8, threads=1)
    second = train(task, cfg, data, tmp_path / "r", progress=False)
    assert second["step"] == 8 and second["stopped"] == "max_steps"
    saved = torch.load(tmp_path / "r" / "last.pt", weights_only=True)
    assert saved["state"]["resumes"] == 1
    assert [c["step"] for c in saved["state"]["curve"]] == list(range(1, 9))
    # a different config in the same folder is refused
    task, cfg = task_and_config("tiny", max_steps=8, threads=1, model={"width": 16, "heads": 2})
    with pytest.raises(BevkitError, match="different 'model_config'"):
        train(task, cfg, data, tmp_path / "r", progress=False)


# -------------------------------------------------------------------------------------------------
# (e) refusals
# -------------------------------------------------------------------------------------------------
def test_mismatched_checkpoints_are_refused(data, route_run, redlight_run, tmp_path, capsys):
    from bevkit.train import redlight as RL
    from bevkit.train import route as RT
    with pytest.raises(BevkitError, match="holds a 'route' model, not a 'redlight' model"):
        RL.load(route_run)
    with pytest.raises(BevkitError, match="holds a 'redlight' model, not a 'route' model"):
        RT.load(redlight_run)
    with pytest.raises(BevkitError, match="mismatch in 'input_shape'"):
        RL.load(redlight_run, input_shape=(3, 80, 160))
    model, rec = RL.load(redlight_run, input_shape=(3, 32, 64))
    assert model.cfg.image_size == (32, 64)
    with pytest.raises(BevkitError, match="mismatch in 'input_shape'"):
        RT.load(route_run, input_shape=(2, 96, 96))
    # through the CLI: a route run given to eval redlight
    capsys.readouterr()
    assert main(["eval", "redlight", "--ckpt", str(route_run), "--data", str(data),
                 "--threads", "1"]) == 2
    assert "not a 'redlight' model" in capsys.readouterr().err


def test_masks_from_simplebev_needs_road_and_lane(data, route_run, tmp_path, capsys):
    no_lane = tmp_path / "sb-road-vehicle"
    _cli("train", "simplebev", "--data", data, "--preset", "tiny", "--classes", "road,vehicle",
         "--steps", 2, "--out", no_lane, "--quiet", "--threads", 1)
    capsys.readouterr()
    rc = main(["eval", "route", "--ckpt", str(route_run), "--data", str(data), "--masks-from",
               str(no_lane), "--threads", "1", "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert rc == 2 and "predicts ['road', 'vehicle'], not lane" in err
    # a road+lane run works: its thresholded predictions feed the route model
    ok = tmp_path / "sb-road-lane"
    _cli("train", "simplebev", "--data", data, "--preset", "tiny", "--classes", "lane,road",
         "--steps", 2, "--out", ok, "--quiet", "--threads", 1)
    capsys.readouterr()
    _cli("eval", "route", "--ckpt", route_run, "--data", data, "--masks-from", ok, "--json",
         "--threads", 1, "--frames", 12, "--examples", 2, "--out", tmp_path / "ev")
    res = json.loads(capsys.readouterr().out)
    assert res["inputs"].startswith("SimpleBEV") and res["frames"] == 12
    assert (tmp_path / "ev" / "route_val_predmasks.json").exists()
    assert (tmp_path / "ev" / "route_val_predmasks.png").exists()


# -------------------------------------------------------------------------------------------------
# (f) red-light metrics per light style
# -------------------------------------------------------------------------------------------------
def test_per_style_metrics_equal_scikit_learn_on_each_style():
    from sklearn import metrics as skm
    from bevkit.eval.redlight import per_style_metrics
    rng = np.random.default_rng(4)
    y = rng.random(200) < 0.3
    s = np.clip(y * 0.6 + rng.normal(0.2, 0.25, 200), 0, 1)
    styles = np.where(np.arange(200) % 3 == 0, "near", "far")
    res = per_style_metrics(y, s, styles)
    for key, m in (("all", np.ones(200, bool)), ("near", styles == "near"),
                   ("far", styles == "far")):
        r, yy, ss = res[key], y[m].astype(int), s[m]
        p = (ss >= 0.5).astype(int)
        assert r["n"] == m.sum() and r["n_pos"] == yy.sum()
        assert r["accuracy"] == pytest.approx(skm.accuracy_score(yy, p))
        assert r["precision"] == pytest.approx(skm.precision_score(yy, p))
        assert r["recall"] == pytest.approx(skm.recall_score(yy, p))
        assert r["f1"] == pytest.approx(skm.f1_score(yy, p))
        assert r["balanced_accuracy"] == pytest.approx(skm.balanced_accuracy_score(yy, p))
        assert r["auroc"] == pytest.approx(skm.roc_auc_score(yy, ss))
        assert r["confusion"] == skm.confusion_matrix(yy, p, labels=[0, 1]).tolist()
    assert per_style_metrics(y[:5], s[:5], ["far"] * 5)["near"] is None
    with pytest.raises(BevkitError):
        per_style_metrics(y, s, styles[:10])
