"""Perception in the loop (issue 8): the model-backed observation pipelines on the tiny preset
with throwaway tiny models -- stack shapes and meanings, refusals before the episode, latency,
camera preprocessing identical to the dataset reader's, and the closed-loop harness."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from bevkit import BevkitError
from bevkit.data.collect import CollectConfig, collect
from bevkit.data.dataset import BevDataset, read_meta
from bevkit.data.writer import encode_jpeg
from bevkit.env import perception as P
from bevkit.env.pipelines import Pipeline, check_compatible
from bevkit.env.roach_env import RoachEnv
from bevkit.train.supervised import train
from conftest import load_tool

TINY = dict(preset="tiny", towns=["Town01"], training=False,
            overrides=["sim.vehicles=3", "sim.pedestrians=3"])
GT_EQUIVALENT = {"pred_road_lane": "privileged", "pred_route": "privileged",
                 "pred_tl_binary": "gt_tl_binary",
                 "pred_road_lane+pred_route+pred_tl_binary": "gt_tl_binary"}
PIPES = tuple(GT_EQUIVALENT)


@pytest.fixture(autouse=True)
def _no_models_from_the_environment(monkeypatch):
    monkeypatch.delenv(P.ENV_VAR, raising=False)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("pdata") / "tiny"
    cfg = CollectConfig(towns=["Town01"], episodes=3, episode_s=3.0, preset="tiny",
                        val_share=0.5)
    collect(root, cfg, workers=1, progress=False, log=lambda s: None)
    split = read_meta(root)["counts"]["per_split"]
    assert split["train"]["frames"] > 0 and split["val"]["frames"] > 0
    return root


@pytest.fixture(scope="module")
def models(data, tmp_path_factory):
    """Throwaway tiny checkpoints: SimpleBEV road,lane (and road,vehicle), route, red light."""
    torch.set_num_threads(1)
    from bevkit.train import redlight as RL
    from bevkit.train import route as RT
    from bevkit.train import simplebev as SB
    out = tmp_path_factory.mktemp("pmodels")
    fast = dict(max_steps=2, val_every=1, val_frames=2)
    runs = {"simplebev": SB.task_and_config("tiny", classes=["road", "lane"], **fast),
            "simplebev_rv": SB.task_and_config("tiny", classes=["road", "vehicle"], **fast),
            "route": RT.task_and_config("tiny", **fast),
            "redlight": RL.task_and_config("tiny", **fast)}
    paths = {}
    for name, (task, cfg) in runs.items():
        train(task, cfg, data, out / name, progress=False)
        paths[name] = str(out / name)
    return paths


def _models(models):
    return {k: models[k] for k in P.KINDS}


# -------------------------------------------------------------------------------------------------
# the pipelines' stacks
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("spec", PIPES)
def test_model_backed_pipeline_gives_the_stack_the_agent_expects(spec, models):
    env = RoachEnv(**TINY, obs=spec, models=_models(models))
    pipe = Pipeline(spec)
    obs, _ = env.reset(seed=0)
    assert env.perception is not None and env.perception.needs == pipe.model_kinds
    assert obs["bev"].shape == (pipe.n_channels, 48, 48)
    assert env.observation_space["bev"].shape == obs["bev"].shape
    assert env.observation_space.contains(obs)
    for _ in range(2):
        obs, *_ = env.step(np.array([0.3, 0.0], np.float32))
        assert env.observation_space.contains(obs)
    names = pipe.channel_names
    check_compatible(GT_EQUIVALENT[spec], spec)          # same meanings as the ground truth
    assert names == Pipeline(GT_EQUIVALENT[spec]).channel_names
    bev = obs["bev"]
    predicted = {"pred_road_lane": ("road", "lane"), "pred_route": ("route",),
                 "pred_tl_binary": ("tl_binary",)}
    for step in spec.split("+"):
        for ch in predicted[step]:
            assert set(np.unique(bev[names.index(ch)]).tolist()) <= {0, 255}, ch
    if "pred_tl_binary" in spec:
        tl = bev[names.index("tl_binary")]
        assert tl.min() == tl.max()                        # one flag for the whole channel


def test_pred_route_alone_reads_the_ground_truth_road_and_lane(models, monkeypatch):
    env = RoachEnv(**TINY, obs="pred_route", models=_models(models))
    seen = {}
    real = env.perception.route

    def spy(road, lane):
        seen["road"], seen["lane"] = road.copy(), lane.copy()
        return real(road, lane)
    monkeypatch.setattr(env.perception, "route", spy)
    obs, _ = env.reset(seed=1)
    stack = env.history.stack()                            # the privileged 15-channel stack
    assert np.array_equal(seen["road"], stack[0]) and seen["road"].any()
    assert np.array_equal(seen["lane"], stack[2])          # 1.0 solid, 120/255 broken
    assert set(np.unique(obs["bev"][1]).tolist()) <= {0, 255}
    np.testing.assert_array_equal(obs["bev"][0], (stack[0] * 255).astype(np.uint8))


def test_check_env_passes_with_predictions(models):
    from gymnasium.utils.env_checker import check_env
    env = RoachEnv(**TINY, obs="pred_road_lane+pred_tl_binary", models=_models(models))
    check_env(env, skip_render_check=True)


# -------------------------------------------------------------------------------------------------
# refusals before the episode
# -------------------------------------------------------------------------------------------------
def test_missing_checkpoint_fails_at_construction_with_the_path(models, tmp_path):
    nope = tmp_path / "no-such-run"
    for spec, kind, cmd in (("pred_road_lane", "simplebev", "bevkit train simplebev"),
                            ("pred_route", "route", "bevkit train route"),
                            ("pred_tl_binary", "redlight", "bevkit train redlight")):
        with pytest.raises(BevkitError) as e:
            RoachEnv(**TINY, obs=spec, models={**_models(models), kind: str(nope)})
        msg = str(e.value)
        assert "\n" not in msg and str(nope) in msg and cmd in msg
        assert f"--models {kind}=PATH" in msg
        with pytest.raises(BevkitError, match="does not exist"):
            Pipeline(spec).check_available({kind: str(nope)}, "tiny")
    # a folder without a trained model, and the environment variable
    (tmp_path / "empty").mkdir()
    with pytest.raises(BevkitError, match="no best.json"):
        Pipeline("pred_road_lane").check_available({"simplebev": str(tmp_path / "empty")})
    os_env = {P.ENV_VAR: f"simplebev={nope}"}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in os_env.items():
            mp.setenv(k, v)
        with pytest.raises(BevkitError, match="no-such-run"):
            RoachEnv(**TINY, obs="pred_road_lane")
        assert P.resolve_models()["simplebev"] == str(nope)
        assert P.resolve_models({"simplebev": models["simplebev"]})["simplebev"] == \
            models["simplebev"]
    with pytest.raises(BevkitError, match="KIND=PATH"):
        P.parse_models("segmenter=x")


def test_wrong_classes_sizes_and_weights_are_refused(models, tmp_path):
    with pytest.raises(BevkitError, match=r"predicts road,vehicle, not road and lane.*"
                                          r"--classes road,lane"):
        RoachEnv(**TINY, obs="pred_road_lane", models={"simplebev": models["simplebev_rv"]})
    # tiny checkpoints in a cpu env: 48 px BEV vs 96 px, 64x32 front camera vs 160x80
    for spec, word in (("pred_road_lane", "48 px"), ("pred_route", "48 px"),
                       ("pred_tl_binary", "64x32")):
        with pytest.raises(BevkitError, match=word) as e:
            Pipeline(spec).check_available(_models(models), "cpu")
        assert "\n" not in str(e.value)
    # weights that do not load are refused at construction too
    bad = tmp_path / "bad"
    shutil.copytree(models["simplebev"], bad)
    (bad / "best.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(BevkitError, match="corrupt"):
        RoachEnv(**TINY, obs="pred_road_lane", models={"simplebev": str(bad)})
    # a pipeline step whose input an earlier step removed
    with pytest.raises(BevkitError, match="put 'pred_route' before"):
        Pipeline("no_road_lane+pred_route")
    assert Pipeline("pred_route+no_road_lane").n_channels == 13


# -------------------------------------------------------------------------------------------------
# latency and preprocessing
# -------------------------------------------------------------------------------------------------
def test_latency_is_recorded_per_step_and_model(models):
    env = RoachEnv(**TINY, obs="pred_road_lane+pred_route+pred_tl_binary",
                   models=_models(models))
    env.reset(seed=2)
    for _ in range(3):
        env.step(np.zeros(2, np.float32))
    per = env.perception
    assert per.steps == 4
    ms = per.mean_ms()
    assert set(ms) == {"render", "simplebev", "route", "redlight", "total"}
    assert all(v > 0 for v in ms.values())
    assert ms["total"] == pytest.approx(sum(v for k, v in ms.items() if k != "total"))
    assert set(P.Perception(["redlight"], env.cfg, _models(models)).mean_ms()) == \
        {"render", "redlight", "total"}
    d = per.describe()
    assert d["simplebev"]["metric"] == "miou" and d["redlight"]["metric"] == "f1"
    assert d["route"]["path"] == models["route"]


def test_in_loop_cameras_equal_the_dataset_decode_of_the_recorded_frame(models, data):
    from bevkit.render.camera import default_rig
    from bevkit.render.scene import CameraRenderer
    env = RoachEnv(**TINY, obs="pred_road_lane+pred_tl_binary", models=_models(models))
    env.reset(seed=4)
    per = env.perception
    got = per.camera_images("simplebev")                   # (3, 3, 32, 64)
    got_front = per.camera_images("redlight")              # (1, 3, 32, 64)
    # the collector's way: a fresh renderer per episode seeded with the world seed, JPEG 92
    w = env.world
    imgs = CameraRenderer(w.town, default_rig(), seed=w.seed).render(env._snap, w.weather)
    q = CollectConfig().jpeg_quality
    for size, fast_size in (((64, 32), False), ((160, 80), True)):
        ds = BevDataset(data, "all", preset="tiny", fields=("cameras",), camera_size=size,
                        fast_decode=True)
        want = np.stack([ds._decode(encode_jpeg(imgs[n], q)) for n in per.rig.names])
        mine = np.stack([P.decode_camera(encode_jpeg(imgs[n], q), size, (160, 320))
                         for n in per.rig.names])
        assert np.array_equal(mine, want)                  # full decode + INTER_AREA / reduced
        if size == (64, 32):
            assert np.array_equal(got, want.transpose(0, 3, 1, 2))
            assert np.array_equal(got_front[0], want[1].transpose(2, 0, 1))
    # and the recorded JPEG of a dataset frame decodes the same both ways
    import pyarrow.parquet as pq
    shard = sorted(data.glob("data/*/*.parquet"))[0]
    jpg = pq.read_table(shard, columns=["cam_front"]).column("cam_front")[0].as_py()
    ds = BevDataset(data, "all", preset="cpu", fields=("cameras",), fast_decode=True)
    assert np.array_equal(P.decode_camera(jpg, (160, 80), (160, 320)), ds._decode(jpg))


# -------------------------------------------------------------------------------------------------
# the harness
# -------------------------------------------------------------------------------------------------
def test_eval_drive_reports_models_and_perception_latency(models, tmp_path, monkeypatch, capsys):
    from bevkit.agents import save_agent
    from bevkit.cli import main
    from bevkit.eval import drive
    from bevkit.models.roach_policy import RoachPolicy
    torch.manual_seed(0)
    save_agent(tmp_path / "agent", RoachPolicy(15, 48, 6),
               {"name": "toy", "obs": "privileged", "preset": "tiny", "env_preset": "tiny",
                "seed": 0})
    # 1-second episodes (the episode dict travels to the worker processes)
    monkeypatch.setitem(drive._SIZES, "-tiny", (("Town01", "Town02"), 1, 1.0, (60.0, 100.0)))
    arg = ",".join(f"{k}={v}" for k, v in _models(models).items())
    rc = main(["eval", "drive", "--agent", str(tmp_path / "agent"), "--suite", "endless-tiny",
               "--obs", "pred_road_lane+pred_route", "--models", arg, "--workers", "2",
               "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res["episodes"]) == 2 and res["workers"] == 2
    assert set(res["models"]) == {"simplebev", "route"}
    assert res["models"]["simplebev"]["path"] == models["simplebev"]
    assert res["models"]["simplebev"]["metric"] == "miou"
    assert isinstance(res["models"]["route"]["value"], float)
    ms = res["perception_ms"]
    assert set(ms) == {"render", "simplebev", "route", "total"} and ms["total"] > 0
    assert all(e["perception_ms"]["simplebev"] > 0 for e in res["episodes"])
    # refused before any episode runs
    with pytest.raises(BevkitError, match="does not exist"):
        drive.evaluate(str(tmp_path / "agent"), "endless-tiny", obs="pred_road_lane",
                       models={"simplebev": str(tmp_path / "none")}, progress=False)


def test_ppo_run_records_its_perception_models_and_refuses_others_on_resume(models, tmp_path,
                                                                             monkeypatch):
    from bevkit.train.ppo import get_ppo_config
    from bevkit.train.ppo import train as train_ppo
    ppo = get_ppo_config("tiny", n_envs=1, n_steps=32, batch_size=32, total_steps=32,
                         towns=["Town01"], env_overrides=list(TINY["overrides"]))
    monkeypatch.setenv(P.ENV_VAR, f"redlight={models['redlight']}")
    out = tmp_path / "run"
    train_ppo(ppo, obs="pred_tl_binary", seed=0, out=out, progress=False)
    rec = json.loads((out / "train.json").read_text())["models"]
    assert set(rec) == {"redlight"} and rec["redlight"]["path"] == models["redlight"]
    assert rec["redlight"]["threshold"] == 0.5 and rec["redlight"]["hold_s"] == 0.0
    assert json.loads((out / "agent" / "agent.json").read_text())["models"] == rec
    # a resume that would drive with another classifier is refused, the state left as it was
    other = tmp_path / "other"
    shutil.copytree(models["redlight"], other)
    best = json.loads((other / "best.json").read_text())
    best["step"] = 999
    (other / "best.json").write_text(json.dumps(best))
    monkeypatch.setenv(P.ENV_VAR, f"redlight={other}")
    before = (out / "last.pt").read_bytes()
    ppo.total_steps = 64
    with pytest.raises(BevkitError, match=r"trained with the perception models redlight=.*"
                                          r"step 999"):
        train_ppo(ppo, obs="pred_tl_binary", seed=0, out=out, progress=False)
    assert (out / "last.pt").read_bytes() == before
    monkeypatch.setenv(P.ENV_VAR, f"redlight={models['redlight']}")
    assert train_ppo(ppo, obs="pred_tl_binary", seed=0, out=out,
                     progress=False)["global_step"] == 64


def test_an_agent_is_driven_with_the_checkpoints_it_was_trained_with(tmp_path, monkeypatch):
    """`bevkit eval drive` feeds a frozen agent the perception checkpoints its agent.json names
    when it drives its own pipeline, so moving the committed defaults on does not change what
    it sees; $BEVKIT_MODELS or --models still win (with a note), and a swap onto another
    pipeline (a privileged agent on pred_*) takes the defaults."""
    from types import SimpleNamespace

    from bevkit.eval.drive import models_for_agent
    monkeypatch.delenv(P.ENV_VAR, raising=False)
    agent = SimpleNamespace(name="toy", pipeline="pred_tl_binary", meta={
        "obs": "pred_tl_binary", "models": {"redlight": {"path": "runs/old-redlight"}}})
    root = P.repo_root()
    as_trained = models_for_agent(agent, "pred_tl_binary")
    assert as_trained["redlight"] == str(root / "runs/old-redlight")
    assert as_trained["simplebev"] == str(root / P.DEFAULT_MODELS["simplebev"])
    notes = []
    other = models_for_agent(agent, "pred_tl_binary", {"redlight": str(tmp_path)}, notes.append)
    assert other["redlight"] == str(tmp_path) and len(notes) == 1
    assert "runs/old-redlight" in notes[0] and "toy" in notes[0]
    monkeypatch.setenv(P.ENV_VAR, f"redlight={tmp_path}")
    assert models_for_agent(agent, "pred_tl_binary")["redlight"] == str(tmp_path)
    monkeypatch.delenv(P.ENV_VAR)
    privileged = SimpleNamespace(name="roach", pipeline="privileged", meta={"obs": "privileged"})
    assert models_for_agent(privileged, "pred_tl_binary")["redlight"] == \
        str(root / P.DEFAULT_MODELS["redlight"])
    # an agent from before agent.json recorded its models: the defaults
    old = SimpleNamespace(name="old", pipeline="pred_tl_binary", meta={"obs": "pred_tl_binary"})
    assert models_for_agent(old, "pred_tl_binary") == P.resolve_models()


def test_collision_trace_compares_the_seen_route_with_the_true_one(models, tmp_path):
    from bevkit.agents import save_agent
    from bevkit.models.roach_policy import RoachPolicy
    torch.manual_seed(0)
    save_agent(tmp_path / "agent", RoachPolicy(15, 48, 6),
               {"name": "toy", "obs": "privileged", "preset": "tiny", "env_preset": "tiny",
                "seed": 0})
    tool = load_tool("collision_trace")
    gt = tool.trace_episode(str(tmp_path / "agent"), "privileged", "endless-tiny", 0,
                            max_steps=5)
    assert [r["step"] for r in gt["steps"]] == [1, 2, 3, 4, 5]
    assert all(r["route_iou"] == 1.0 for r in gt["steps"])      # the channel is the route
    pred = tool.trace_episode(str(tmp_path / "agent"), "pred_route", "endless-tiny", 0,
                              models={"route": models["route"]}, max_steps=5)
    assert all(0.0 <= r["route_iou"] <= 1.0 for r in pred["steps"])
    assert all(r["acc_seen"] == r["acc"] for r in pred["steps"])   # it drives on what it sees
    # driven on the truth: the same trajectory as the privileged run, the swap only asked
    both = tool.trace_episode(str(tmp_path / "agent"), "pred_route", "endless-tiny", 0,
                              models={"route": models["route"]}, max_steps=5,
                              drive_on_truth=True)
    assert [r["speed"] for r in both["steps"]] == [r["speed"] for r in gt["steps"]]
    assert [r["acc"] for r in both["steps"]] == [r["acc"] for r in gt["steps"]]
    # the summary of a hand-made trace: a collision at step 4 with a 2-step window
    rows = [{"step": i + 1, "t": 0.1 * (i + 1), "speed": 4.0 - i, "acc": 0.5 - 0.25 * i,
             "route_iou": 1.0 - 0.1 * i, "ped_d": [None, 9.0, 6.0, 3.0][i], "v_des": 6.0 - i,
             "ped_near": int(i > 0), "near_on_seen_route": int(i == 3),
             "near_on_true_route": int(i > 0), "acc_seen": 0.5} for i in range(4)]
    tr = {"agent": "a", "obs": "pred_route", "episode": 0, "town": "Town01", "seed": 1,
          "dt": 0.1, "steps": rows,
          "collisions": [{"step": 4, "t": 0.4, "ped": 0, "ego_frame_xy": [1.5, 0.2],
                          "ped_on_road": True, "speed": 1.0, "on_seen_route": 0.333,
                          "on_true_route": 1.0}]}
    s = tool.summarise(tr, window_s=0.2)
    c, = s["pedestrian_collisions"]
    assert c["speed_at_window_start"] == 3.0 and c["min_ped_d"] == 3.0
    assert c["mean_route_iou"] == 0.8 and c["near_on_seen_route"] == 0.333
    assert c["near_on_true_route"] == 1.0 and c["min_v_des"] == 3.0
    assert s["encounters"] == {"steps": 3, "mean_speed": 2.0, "mean_route_iou": 0.8,
                               "seen_on_route": 0.333}
    # braking at step 4 only (acc -0.25), where the swapped action (0.5) does not
    assert s["actions"] == {"mean_abs_acc_change": 0.375, "encounter_mean_acc": 0.0,
                            "encounter_mean_acc_seen": 0.5, "encounter_brakes": 1,
                            "brakes_kept": 0.0}


def test_route_left_offset_is_the_mean_column_shift_in_metres():
    from bevkit.geometry import BevGrid
    tool = load_tool("collision_trace")
    grid = BevGrid(48, 48 / 38.4)                  # the tiny raster: 1.25 px per m
    true = np.zeros((48, 48), bool)
    true[:, 20:24] = True                          # a straight route
    seen = np.roll(true, -5, axis=1)               # drawn 5 px to the left
    assert tool.route_left_offset_m(seen, true, grid) == 4.0
    assert tool.route_left_offset_m(true, true, grid) == 0.0
    assert tool.route_left_offset_m(np.zeros_like(true), true, grid) is None


# -------------------------------------------------------------------------------------------------
# agents driving `bevkit collect` (DAgger-style data)
# -------------------------------------------------------------------------------------------------
def _toy_agent(folder, seed: int):
    from bevkit.agents import save_agent
    from bevkit.models.roach_policy import RoachPolicy
    torch.manual_seed(seed)
    save_agent(folder, RoachPolicy(15, 48, 6),
               {"name": f"toy{seed}", "obs": "privileged", "preset": "tiny",
                "env_preset": "tiny", "seed": seed})
    return str(folder)


def test_collect_driven_by_agents_on_a_predicted_route(models, tmp_path):
    from bevkit.agents import load_agent
    from bevkit.data.collect import episode_spec
    from bevkit.data.drivers import resolve_drivers
    from bevkit.data.tools import validate
    from bevkit.env.roach_env import action_to_control
    import pyarrow.parquet as pq
    a, b = _toy_agent(tmp_path / "a", 1), _toy_agent(tmp_path / "b", 2)
    chosen = {"route": models["route"]}
    c = CollectConfig(towns=["Town01"], episodes=2, episode_s=2.0, preset="tiny",
                      val_share=0.5, drivers=[a, b], driver_obs="pred_route",
                      noise={"lateral_share": 0.0, "longitudinal_share": 0.0})
    c.driver_models = resolve_drivers(c.drivers, c.driver_obs, chosen, c.sim_config())
    assert set(c.driver_models) == {a, b}
    assert {k for m in c.driver_models.values() for k in m} == {"route"}
    root = tmp_path / "dagger"
    collect(root, c, workers=1, progress=False, log=lambda s: None)
    assert validate(root)["ok"]
    meta = read_meta(root)
    assert meta["collect"]["drivers"] == [a, b]
    assert meta["collect"]["driver_obs"] == "pred_route"
    from bevkit.data.tools import info
    drivers = info(root)["drivers"]
    assert sorted(drivers) == sorted([a, b])
    assert all(d["episodes"] == 1 and d["frames"] == 20 for d in drivers.values())
    eps = pq.read_table(root / "episodes.parquet").to_pylist()
    # episode i is driven by drivers[i % 2] (one town): its first executed action is that
    # agent's action on the pipeline's first observation, and differs from the autopilot label
    for e in eps:
        spec = episode_spec(c, e["episode_id"])
        assert spec.driver == (a, b)[e["episode_id"]]
        frames = pq.read_table(root / e["shard"]).slice(e["row_start"], e["row_count"])
        env = RoachEnv(preset="tiny", obs="pred_route", training=True, models=chosen)
        obs, _ = env.reset(options={"town": spec.town, "seed": spec.seed})
        want = action_to_control(load_agent(spec.driver).act(obs))
        row = frames.slice(0, 1).to_pylist()[0]
        assert row["steer"] == pytest.approx(want.steer, abs=1e-6)
        assert row["throttle"] == pytest.approx(want.throttle, abs=1e-6)
        assert row["brake"] == pytest.approx(want.brake, abs=1e-6)
        assert not any(frames.column("noisy").to_pylist())
        exe = np.array([frames.column(k).to_numpy() for k in ("steer", "throttle", "brake")])
        lab = np.array([frames.column(f"expert_{k}").to_numpy()
                        for k in ("steer", "throttle", "brake")])
        assert np.abs(exe - lab).max() > 0.05
    # the same episode recorded again is the same bytes (deterministic with an agent driver)
    from bevkit.data.collect import EpisodeRecorder
    table, _ = EpisodeRecorder(c).record(episode_spec(c, 1))
    e1 = [e for e in eps if e["episode_id"] == 1][0]
    got = pq.read_table(root / e1["shard"]).slice(e1["row_start"], e1["row_count"])
    assert got.equals(table.replace_schema_metadata(got.schema.metadata))
    # resuming with other drivers is refused, nothing is touched
    before = (root / "meta.json").read_bytes()
    other = CollectConfig(**{**c.__dict__, "drivers": [a], "episodes": 3})
    with pytest.raises(BevkitError, match="different config.*drivers"):
        collect(root, other, workers=1, progress=False, log=lambda s: None)
    assert (root / "meta.json").read_bytes() == before


def test_collect_refuses_bad_drivers_before_any_episode(models, tmp_path, capsys):
    from bevkit.cli import main
    a = _toy_agent(tmp_path / "a", 1)
    base = ["collect", "--out", str(tmp_path / "d"), "--episodes", "1", "--seconds", "1",
            "--towns", "Town01", "--preset", "tiny", "--quiet"]
    for extra, msg in (
            (["--driver", str(tmp_path / "nobody")], "no agent"),
            (["--driver", a, "--driver-obs", "no_road_lane"], "no_road_lane"),
            (["--driver", a, "--driver-obs", "pred_route", "--models",
              f"route={tmp_path / 'missing'}"], "route-generation transformer"),
            (["--driver", f"{a},"], "at least one name"),
            (["--driver-obs", "pred_route"], "--driver-obs")):
        assert main(base + extra) != 0
        assert msg in capsys.readouterr().err
        assert not (tmp_path / "d").exists()
    assert main([x if x != "tiny" else "cpu" for x in base] + ["--driver", a]) != 0
    assert "env preset" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_collect_mixes_the_autopilot_and_an_agent(tmp_path):
    """The DAgger aggregate: episode 0 by the autopilot (the same bytes as an autopilot-only
    collection), episode 1 by the agent (its executed actions are not the labels)."""
    from bevkit.data.collect import EpisodeRecorder, episode_spec
    a = _toy_agent(tmp_path / "a", 3)
    quiet = {"lateral_share": 0.0, "longitudinal_share": 0.0}
    mixed = CollectConfig(towns=["Town01"], episodes=2, episode_s=1.0, preset="tiny",
                          drivers=["autopilot", a], noise=quiet)
    alone = CollectConfig(towns=["Town01"], episodes=2, episode_s=1.0, preset="tiny",
                          noise=quiet)
    assert [episode_spec(mixed, i).driver for i in (0, 1, 2)] == ["autopilot", a, "autopilot"]
    # a driver named twice takes twice the episodes (the expert's share of the aggregate)
    weighted = CollectConfig(towns=["Town01"], drivers=["autopilot", "autopilot", a])
    assert [episode_spec(weighted, i).driver for i in range(6)] == ["autopilot", "autopilot", a] * 2
    rec = EpisodeRecorder(mixed)
    t0, _ = rec.record(episode_spec(mixed, 0))
    t1, _ = rec.record(episode_spec(mixed, 1))
    assert t0.equals(EpisodeRecorder(alone).record(episode_spec(alone, 0))[0])
    for t, same in ((t0, True), (t1, False)):
        exe = np.array([t.column(k).to_numpy() for k in ("steer", "throttle", "brake")])
        lab = np.array([t.column(f"expert_{k}").to_numpy() for k in ("steer", "throttle", "brake")])
        assert np.array_equal(exe, lab) == same
