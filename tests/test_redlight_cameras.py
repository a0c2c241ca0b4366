"""Red-light classifier: the camera subset and the calibrated decision threshold (issue 6)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from bevkit import BevkitError
from bevkit.cli import main
from bevkit.config import get_config
from bevkit.models import redlight as rl
from bevkit.train import redlight as T
from conftest import load_tool

REPO = Path(__file__).resolve().parents[1]


def _cli(*argv):
    rc = main([str(a) for a in argv])
    assert rc == 0, f"bevkit {' '.join(map(str, argv))} returned {rc}"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """3 episodes x 3 s: 0 Town01 (train), 1 Town03 (train), 2 Town01 (val)."""
    root = tmp_path_factory.mktemp("rlc") / "tiny"
    _cli("collect", "--out", root, "--episodes", 3, "--seconds", 3, "--preset", "tiny",
         "--towns", "Town01,Town03", "--val-share", 0.34, "--seed", 0, "--workers", 1,
         "--quiet")
    split = json.loads((root / "meta.json").read_text())["counts"]["per_split"]
    assert split["train"]["frames"] == 60 and split["val"]["frames"] == 30
    return root


@pytest.fixture(scope="module")
def run2(data, tmp_path_factory):
    """The tiny preset's front + right model, one train episode held out for calibration."""
    out = tmp_path_factory.mktemp("rlruns") / "two-cam"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 6, "--calib-episodes", 1)
    return out


# -------------------------------------------------------------------------------------------------
# the model
# -------------------------------------------------------------------------------------------------
def test_two_camera_model_reads_both_cameras_through_one_backbone():
    torch.manual_seed(0)
    model = rl.build("tiny").eval()
    assert model.cfg.cameras == ("cam_front", "cam_right")
    assert rl.preset_config("paper").cameras == ("cam_front",)        # the thesis' input
    assert rl.preset_config("cpu").cameras == ("cam_front", "cam_right")   # measured better
    one = rl.build("tiny", cameras=["cam_front"])
    # shared backbone: only the head grows, by one camera's features
    assert rl.n_params(model) - rl.n_params(one) == model.net.get_classifier().in_features // 2
    x = torch.rand(3, 2, 3, 32, 64)
    with torch.no_grad():
        out = model(x)
        right = x.clone()
        right[:, 1] = 1.0 - right[:, 1]
        front = x.clone()
        front[:, 0] = 1.0 - front[:, 0]
        assert out.shape == (3,)
        assert not torch.allclose(model(right), out)       # the right camera counts
        assert not torch.allclose(model(front), out)
        assert model(x[:1]).item() == pytest.approx(out[0].item(), abs=1e-5)  # per sample
    with pytest.raises(BevkitError, match=r"expects images \(B, 2, 3, H, W\)"):
        model(torch.rand(2, 3, 32, 64))
    with pytest.raises(BevkitError, match="distinct camera names"):
        rl.RedLightConfig(cameras=["cam_front", "cam_front"])


def test_closed_loop_feeds_the_cameras_the_checkpoint_reads(run2):
    """Only cam_front and cam_right reach the model: changing cam_left changes nothing,
    changing cam_right changes the probability."""
    from bevkit.env import perception as P
    per = P.Perception(["redlight"], get_config("tiny"), {"redlight": str(run2)})
    assert per.rig.names == ("cam_front", "cam_right")
    rec = json.loads((run2 / "best.json").read_text())
    assert per.rl_threshold == rec["threshold"]
    rng = np.random.default_rng(0)
    base = {c: rng.integers(0, 255, (160, 320, 3), dtype=np.uint8)
            for c in ("cam_left", "cam_front", "cam_right")}

    def prob(**changed):
        imgs = {**base, **changed}
        per._frame = {"jpeg": {c: P.encode_camera(v) for c, v in imgs.items()}}
        per.red_light()
        return per._frame["red_p"]

    p0 = prob()
    assert prob(cam_left=np.zeros((160, 320, 3), np.uint8)) == p0
    assert prob(cam_right=np.zeros((160, 320, 3), np.uint8)) != p0
    assert per.camera_images("redlight").shape == (2, 3, 32, 64)


# -------------------------------------------------------------------------------------------------
# the threshold
# -------------------------------------------------------------------------------------------------
def test_calibrated_threshold_maximises_f1_like_a_brute_force_sweep():
    from sklearn.metrics import f1_score
    assert rl.best_threshold([1, 1, 0, 0, 1, 0], [0.9, 0.4, 0.6, 0.2, 0.7, 0.55]) == \
        pytest.approx(0.65)       # keep 0.9 and 0.7: F1 0.8 (0.75 when 0.4 is kept too)
    rng = np.random.default_rng(3)
    for trial in range(6):
        y = rng.random(300) < rng.uniform(0.05, 0.5)
        s = np.round(np.clip(0.3 * y + rng.normal(0.4, 0.2, 300), 0, 1), 2)   # with ties
        t = rl.best_threshold(y, s)
        sweep = max(f1_score(y, s >= c, zero_division=0) for c in np.unique(s))
        assert f1_score(y, s >= t, zero_division=0) == pytest.approx(sweep)
    assert rl.best_threshold([0, 0, 0], [0.2, 0.9, 0.4]) == 0.5           # no positive


def test_training_calibrates_on_held_out_train_episodes_and_eval_reports_both(
        data, run2, tmp_path, capsys):
    rec = json.loads((run2 / "best.json").read_text())
    assert rec["model_config"]["cameras"] == ["cam_front", "cam_right"]
    assert rec["model_spec"]["cameras"] == ["cam_front", "cam_right"]
    cal = rec["calibration"]
    assert cal["held_out"] and cal["episodes"] == [0] and cal["split"] == "train"
    assert cal["frames"] == 15                        # every 2nd frame of episode 0
    assert rec["val"]["train_frames"] == 30           # episode 0 is not trained on
    # the recorded threshold is the F1 optimum on those frames
    from bevkit.data.dataset import BevDataset
    model, _ = T.load(run2)
    ds = BevDataset(data, "train", preset="tiny", episodes=[0],
                    **T.RedLightTask("tiny", {"model": {}}).dataset_kwargs())
    y, s = T.score(model, ds, range(0, len(ds), T.CALIB_STRIDE))
    assert cal["threshold"] == pytest.approx(rl.best_threshold(y, s))
    # ... but the decision threshold stays 0.5 unless the run asks for the calibrated one
    assert rec["threshold"] == 0.5 and cal["applied"] is False
    capsys.readouterr()
    _cli("eval", "redlight", "--ckpt", run2, "--data", data, "--json", "--threads", 1,
         "--out", tmp_path, "--examples", 2)
    res = json.loads(capsys.readouterr().out)
    assert res["threshold"] == 0.5 and res["styles"]["all"]["threshold"] == 0.5
    c = res["calibrated"]
    assert c["threshold"] == pytest.approx(cal["threshold"]) and c["applied"] is False
    assert res["closed_loop_threshold"] == 0.5
    assert c["styles"]["all"]["threshold"] == pytest.approx(cal["threshold"])
    assert c["styles"]["all"]["n"] == res["styles"]["all"]["n"] == 30
    md = (tmp_path / "redlight_val.md").read_text()
    assert "Threshold 0.50 (uncalibrated)" in md and "Calibrated threshold" in md
    assert "max F1 on 15 frames of 1 held-out train episodes; not applied: the closed loop " \
           "uses 0.50" in md
    assert "cam_front, cam_right" in md


def test_training_on_two_datasets_reads_them_as_one(data, tmp_path, capsys):
    from bevkit.data.dataset import ConcatBevDataset, open_split
    other = tmp_path / "other"           # 2 Town03 train episodes, 1 Town03 val episode
    _cli("collect", "--out", other, "--episodes", 3, "--seconds", 3, "--preset", "tiny",
         "--towns", "Town03", "--val-share", 0.34, "--seed", 5, "--workers", 1, "--quiet")
    kw = T.RedLightTask("tiny", {"model": {}}).dataset_kwargs()
    both = open_split([data, other], "train", preset="tiny", **kw)
    a = open_split(data, "train", preset="tiny", **kw)
    b = open_split(other, "train", preset="tiny", **kw)
    assert isinstance(both, ConcatBevDataset) and len(both) == len(a) + len(b) == 120
    groups = np.concatenate(both.row_groups())
    assert sorted(groups.tolist()) == list(range(120))       # every frame once
    assert torch.equal(both[len(a) + 7]["cameras"], b[7]["cameras"])

    out = tmp_path / "run"
    _cli("train", "redlight", "--data", data, "--data", other, "--preset", "tiny", "--out", out,
         "--quiet", "--threads", 1, "--steps", 4, "--calib-episodes", 1)
    rec = json.loads((out / "best.json").read_text())
    assert rec["dataset"] == [str(data), str(other)]
    cal = rec["calibration"]                    # one held-out episode of each dataset
    assert cal["episodes"] == {str(data): [0], str(other): [0]} and cal["frames"] == 30
    assert rec["val"]["train_frames"] == 60     # each dataset's other train episode
    # the same two, comma-separated, resume; one of them alone is another run
    _cli("train", "redlight", "--data", f"{data},{other}", "--preset", "tiny", "--out", out,
         "--quiet", "--threads", 1, "--steps", 6, "--calib-episodes", 1)
    before = (out / "last.pt").read_bytes()
    capsys.readouterr()
    assert main(["train", "redlight", "--data", str(data), "--preset", "tiny", "--out",
                 str(out), "--quiet", "--steps", "8", "--calib-episodes", "1"]) == 2
    assert "different 'dataset_fingerprint'" in capsys.readouterr().err
    assert (out / "last.pt").read_bytes() == before
    # a dataset named twice, or one recorded with another rig, is refused before any work
    assert main(["train", "redlight", "--data", f"{data},{data}", "--preset", "tiny",
                 "--out", str(tmp_path / "twice"), "--quiet"]) == 2
    assert "given twice" in capsys.readouterr().err
    moved = tmp_path / "moved"
    shutil.copytree(other, moved)
    meta = json.loads((moved / "meta.json").read_text())
    meta["cameras"]["calibration"]["cameras"][0]["K"][0][0] += 1.0
    (moved / "meta.json").write_text(json.dumps(meta))
    assert main(["train", "redlight", "--data", str(data), "--data", str(moved), "--preset",
                 "tiny", "--out", str(tmp_path / "rig"), "--quiet"]) == 2
    assert "differ in their camera rig" in capsys.readouterr().err
    assert not (tmp_path / "twice").exists() and not (tmp_path / "rig").exists()


def test_apply_calibrated_threshold_makes_it_the_decision_threshold(data, tmp_path):
    """`--apply-calibrated-threshold`: best.json's threshold (the closed loop's) becomes the
    calibrated one, and train.json records the choice, so a resume keeps it."""
    out = tmp_path / "applied"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 2, "--calib-episodes", 1, "--apply-calibrated-threshold")
    rec = json.loads((out / "best.json").read_text())
    assert rec["calibration"]["applied"] is True
    assert rec["threshold"] == pytest.approx(rec["calibration"]["threshold"])
    assert T.task_and_config("tiny", out=out)[0].apply_calibration is True


# -------------------------------------------------------------------------------------------------
# the hold: a red decision kept for a few frames after the last red one
# -------------------------------------------------------------------------------------------------
def test_a_hold_bridges_gaps_up_to_its_frames_and_ends_that_many_after_the_last_red():
    raw = [0, 1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0]
    assert rl.held(raw, 0).tolist() == [bool(x) for x in raw]
    assert rl.held(raw, 2).astype(int).tolist() == [0, 1, 1, 1, 1, 1, 1, 0, 1, 1, 1, 0, 0]
    assert rl.held(raw, 3).astype(int).tolist() == [0] + [1] * 11 + [0]
    h = rl.HeldDecision(1)
    assert [h(x) for x in (1, 0, 0)] == [True, True, False]
    h.reset()
    assert h(False) is False                         # a new episode starts with no red
    assert rl.hold_steps(0.5, 0.1) == 5 and rl.hold_steps(0.0, 0.1) == 0
    assert rl.hold_steps(0.24, 0.1) == 2
    with pytest.raises(BevkitError, match="hold must be >= 0"):
        rl.hold_steps(-0.1, 0.1)
    from bevkit.train.redlight import RedLightTask
    with pytest.raises(BevkitError, match="--hold-s must be >= 0 s"):   # before any training
        RedLightTask("tiny", {"hold_s": -0.1})


@pytest.fixture(scope="module")
def held_run(run2, data, tmp_path_factory):
    """run2 with ``--hold-s 0.2`` set after training: only best.json changes."""
    out = tmp_path_factory.mktemp("rlheld") / "held"
    shutil.copytree(run2, out)
    before = (out / "best.pt").read_bytes()
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 6, "--hold-s", 0.2)
    assert (out / "best.pt").read_bytes() == before
    return out


def test_hold_set_on_a_finished_run_is_recorded_and_kept_on_resume(held_run, run2):
    rec = json.loads((held_run / "best.json").read_text())
    was = json.loads((run2 / "best.json").read_text())
    assert rec["hold_s"] == 0.2 and T.hold_of(rec) == 0.2 and T.hold_of(was) == 0.0
    assert rec["threshold"] == was["threshold"] and rec["step"] == was["step"]
    assert T.task_and_config("tiny", out=held_run)[0].hold_s == 0.2
    assert T.task_and_config("tiny", out=held_run, hold_s=0.0)[0].hold_s == 0.0


def test_a_negative_hold_is_refused_before_anything_is_written(data, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "redlight", "--data", str(data), "--out", str(tmp_path / "neg"),
              "--hold-s", "-0.5"])
    assert e.value.code == 2 and not (tmp_path / "neg").exists()
    assert "-0.5" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "redlight", "--ckpt", "x", "--data", str(data), "--hold-s", "0.2,-1"])


class _World:
    """A stand-in world: the hold only needs to tell one episode's world from the next."""


def test_the_closed_loop_holds_red_for_the_checkpoints_hold(held_run, run2):
    """hold_s 0.2 at dt 0.1: red stays on 2 frames after the last raw red; a new episode
    (another world) starts with none."""
    from bevkit.env import perception as P
    per = P.Perception(["redlight"], get_config("tiny"), {"redlight": str(held_run)})
    assert per.rl_hold_s == 0.2 and per.describe()["redlight"]["hold_s"] == 0.2
    img = P.encode_camera(np.zeros((160, 320, 3), np.uint8))

    def step(world, red):
        per.new_frame(world, None)
        per._frame["jpeg"] = {c: img for c in ("cam_front", "cam_right")}
        per.rl_threshold = 0.0 if red else 1.1         # force the raw decision
        return per.red_light_raw(), per.red_light()

    w = _World()
    got = [step(w, r) for r in (0, 1, 0, 0, 0, 1)]
    assert got == [(False, False), (True, True), (False, True), (False, True), (False, False),
                   (True, True)]
    assert step(_World(), 0) == (False, False)       # a new episode: the hold is gone
    plain = P.Perception(["redlight"], get_config("tiny"), {"redlight": str(run2)})
    assert plain.rl_hold_s == 0.0


def test_eval_reports_the_decision_held_over_each_episode(held_run, data, tmp_path, capsys):
    capsys.readouterr()
    _cli("eval", "redlight", "--ckpt", held_run, "--data", data, "--json", "--threads", 1,
         "--out", tmp_path, "--examples", 0, "--hold-s", "0,0.2,1")
    res = json.loads(capsys.readouterr().out)
    assert res["closed_loop_hold_s"] == 0.2
    none, short, long = res["held"]
    assert (none["steps"], short["steps"], long["steps"]) == (0, 2, 10)
    assert none["styles"]["all"]["confusion"] == res["styles"]["all"]["confusion"]
    # a hold only turns frames red: predicted positives never fall, and rise with the hold
    pos = [sum(h["styles"]["all"]["confusion"][r][1] for r in (0, 1)) for h in res["held"]]
    assert pos[0] <= pos[1] <= pos[2]
    md = (tmp_path / "redlight_val.md").read_text()
    assert ("red held 0.2 s (2 frames) after each red frame, each episode's frames in order "
            "(the closed loop)") in md
    # the checkpoint's own hold is the default; a frame subset cannot be held
    _cli("eval", "redlight", "--ckpt", held_run, "--data", data, "--json", "--threads", 1,
         "--out", tmp_path, "--examples", 0)
    assert [h["hold_s"] for h in json.loads(capsys.readouterr().out)["held"]] == [0.2]
    assert main(["eval", "redlight", "--ckpt", str(held_run), "--data", str(data),
                 "--frames", "10", "--hold-s", "0.2", "--out", str(tmp_path)]) == 2
    assert "drop --frames" in capsys.readouterr().err


# -------------------------------------------------------------------------------------------------
# older front-only checkpoints, resume, refusals
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,backbone", [("redlight-cpu", "resnet18"),
                                           ("redlight-cpu-s25", "resnet10t")])
def test_committed_two_camera_checkpoint_loads_and_evaluates(name, backbone, data, tmp_path,
                                                             capsys):
    """The adopted checkpoint and session 25's single-run candidate (resnet10t) load, score a
    dataset and build the closed loop's perception with their recorded decision rule."""
    ckpt = REPO / "checkpoints" / name
    model, rec = T.load(ckpt)
    assert model.cfg.cameras == ("cam_front", "cam_right") and model.cfg.backbone == backbone
    threshold = rec["calibration"]["threshold"]
    assert 0.0 < threshold < 1.0
    capsys.readouterr()
    _cli("eval", "redlight", "--ckpt", ckpt, "--data", data, "--json", "--threads", 1,
         "--frames", 6, "--examples", 0, "--out", tmp_path)
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 6 and res["calibrated"]["threshold"] == threshold
    from bevkit.env import perception as P
    per = P.Perception(["redlight"], get_config("cpu"), {"redlight": str(ckpt)})
    assert per.rig.names == ("cam_front", "cam_right") and per.rl_threshold == T.threshold_of(rec)
    assert per.rl_hold_s == T.hold_of(rec) == 0.5           # the committed decision rule
    assert res["closed_loop_hold_s"] == 0.5 and res["held"] == []    # a subset is not held
    assert "measure it over whole episodes" in res["table"]


def test_a_front_only_run_from_before_the_cameras_field_resumes_front_only(data, tmp_path):
    from bevkit.train.supervised import train
    out = tmp_path / "old"
    task, cfg = T.task_and_config("tiny", cameras=["cam_front"], calib_episodes=0,
                                  max_steps=4, val_every=2, val_frames=4, threads=1)
    train(task, cfg, data, out, progress=False, stop_after=2)
    # make the folder look like one written before 'cameras' and calibration existed
    saved = torch.load(out / "last.pt", weights_only=False)
    recorded = json.loads((out / "train.json").read_text())
    for run in (saved["run"], recorded):
        del run["model_config"]["cameras"]
        del run["train"]["options"]["calib_episodes"]
    torch.save(saved, out / "last.pt")
    (out / "train.json").write_text(json.dumps(recorded))
    task, cfg = T.task_and_config("tiny", out=out, max_steps=4, val_every=2, val_frames=4,
                                  threads=1)      # the tiny preset alone would read 2 cameras
    assert task.cfg.cameras == ("cam_front",) and task.calib_episodes == 0
    summary = train(task, cfg, data, out, progress=False)
    assert summary["step"] == 4
    rec = json.loads((out / "best.json").read_text())
    assert rec["model_spec"]["cameras"] == ["cam_front"] and "threshold" in rec
    assert rec["calibration"]["held_out"] is False
    # asking for other cameras in that folder is refused
    task, cfg = T.task_and_config("tiny", out=out, cameras=["cam_front", "cam_right"],
                                  max_steps=4, threads=1)
    with pytest.raises(BevkitError, match="different 'model_config'"):
        train(task, cfg, data, out, progress=False)


def test_cameras_the_dataset_or_rig_lacks_are_refused(data, run2, tmp_path, capsys):
    no_right = {"cameras": {"names": ["cam_left", "cam_front"]}}
    with pytest.raises(BevkitError, match=r"reads the camera\(s\) \['cam_right'\], which the "
                                          r"dataset lacks"):
        T.load(run2, meta=no_right)
    with pytest.raises(BevkitError, match="which the camera rig lacks"):
        T.load(run2, cameras=("cam_front",))
    with pytest.raises(BevkitError, match=r"reads the camera\(s\) \['cam_right'\]"):
        T.RedLightTask("tiny", {"model": {}}).check_data(no_right)
    # through the CLI, on a copy of the dataset whose meta lacks cam_right
    lacking = tmp_path / "lacking"
    shutil.copytree(data, lacking)
    meta = json.loads((lacking / "meta.json").read_text())
    meta["cameras"]["names"] = [c for c in meta["cameras"]["names"] if c != "cam_right"]
    (lacking / "meta.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["eval", "redlight", "--ckpt", str(run2), "--data", str(lacking),
                 "--threads", "1", "--out", str(tmp_path / "ev")]) == 2
    assert "which the dataset lacks" in capsys.readouterr().err
    assert main(["train", "redlight", "--data", str(lacking), "--preset", "tiny", "--out",
                 str(tmp_path / "r"), "--quiet", "--threads", "1"]) == 2
    assert "cam_right" in capsys.readouterr().err
    # the closed loop: a checkpoint reading a camera the env's rig does not render
    from bevkit.env import perception as P
    bad = tmp_path / "rear"
    shutil.copytree(run2, bad)
    rec = json.loads((bad / "best.json").read_text())
    rec["model_spec"]["cameras"] = rec["model_config"]["cameras"] = ["cam_front", "cam_rear"]
    (bad / "best.json").write_text(json.dumps(rec))
    with pytest.raises(BevkitError, match=r"reads the camera\(s\) \['cam_rear'\]"):
        P.check_model("redlight", bad, get_config("tiny"), "pred_tl_binary")


# -------------------------------------------------------------------------------------------------
# tools/redlight_errors.py (the diagnosis behind reports/cpu/redlight)
# -------------------------------------------------------------------------------------------------
def test_label_context_names_each_frame_by_its_place_in_the_label_sequence():
    tool = load_tool("redlight_errors")
    red = np.array([0] * 12 + [1] * 14 + [0] * 12, bool)
    speed = np.where(np.arange(38) < 20, 3.0, 0.0)          # standing from frame 20 on
    ctx = tool.label_context(red, speed)
    assert list(ctx[:2]) == ["moving"] * 2 and list(ctx[2:12]) == ["before"] * 10
    assert list(ctx[12:22]) == ["onset"] * 10
    assert list(ctx[22:26]) == ["stopped"] * 4                # red, standing, past the onset
    assert list(ctx[26:36]) == ["after"] * 10 and list(ctx[36:]) == ["stopped"] * 2


def test_errors_tool_scores_the_calibration_episodes_per_episode(data, run2, capsys):
    tool = load_tool("redlight_errors")
    out = tool.main(["--ckpt", str(run2), "--data", str(data), "--calibration", "--json"])
    assert out["split"] == "train" and out["frames"] == 30           # episode 0 only
    (ep,) = out["episodes"]
    assert ep["episode"] == 0 and ep["town"] == "Town01" and ep["frames"] == 30
    assert out["threshold"] == 0.5                                    # the decision threshold
    n = sum(v["frames"] for st in out["styles"].values() for v in st.values())
    errors = sum(v["errors"] for st in out["styles"].values() for v in st.values())
    assert n == 30 and errors == ep["errors"]
    (style, m), = out["metrics"].items()                              # Town01: near-side only
    assert style == "near" and m["n"] == 30
    assert m["confusion"][0][1] + m["confusion"][1][0] == ep["errors"]


def test_trace_stretches_give_the_channels_onset_lag_and_the_run_after():
    tool = load_tool("redlight_trace")
    label = [0] * 4 + [1] * 6 + [0] * 4 + [1] * 3 + [0] * 2
    chan = [1, 0, 0, 0] + [0, 0, 1, 1, 0, 1] + [0] * 4 + [0, 0, 0] + [0, 0]
    event = [0] * 10 + [1] + [0] * 8            # a run one step after the first stretch
    rows = [{"step": i + 1, "speed": 5.0 - 0.5 * i, "label": lb, "channel": c,
             "red_light_event": e} for i, (lb, c, e) in enumerate(zip(label, chan, event))]
    first, second = tool.stretches(rows)
    assert (first["start_step"], first["steps"], first["channel_lag_steps"]) == (5, 6, 2)
    assert first["channel_on_share"] == 0.5 and first["red_light_run"] is True
    assert first["channel"] == "1000|001101|00000" and first["speed_at_onset"] == 3.0
    assert (second["start_step"], second["channel_lag_steps"], second["red_light_run"]) == \
        (15, None, False)
    s = tool.summary({"agent": "a", "suite": "x", "episode": 0, "town": "Town01", "seed": 1,
                      "steps": rows})
    assert (s["label_steps"], s["missed_steps"], s["false_on_steps"], s["red_light_events"]) \
        == (9, 6, 1, 1)


def test_trace_runs_a_suite_episode_with_the_classifier_in_the_loop(run2, tmp_path):
    from bevkit.agents import save_agent
    from bevkit.models.roach_policy import RoachPolicy
    save_agent(tmp_path / "agent", RoachPolicy(12, 48, 6),
               {"name": "toy-tl", "obs": "gt_tl_binary", "preset": "tiny", "seed": 0})
    tool = load_tool("redlight_trace")
    tr = tool.trace_episode(str(tmp_path / "agent"), "endless-tiny", 0,
                            models={"redlight": str(run2)}, max_steps=4)
    assert [r["step"] for r in tr["steps"]] == [1, 2, 3, 4]
    for r in tr["steps"]:
        assert 0.0 <= r["prob"] <= 1.0 and r["channel"] == int(r["prob"] >= 0.5)
        assert r["raw"] == r["channel"]                # no hold recorded: the raw decision
        assert r["label"] in (0, 1)
    assert tr["hold_s"] == 0.0


# -------------------------------------------------------------------------------------------------
# full-resolution crops (the cpu preset's far-side light box)
# -------------------------------------------------------------------------------------------------
def test_a_crop_is_the_recorded_pixels_of_its_box_resized_to_the_input():
    torch.manual_seed(0)
    cfg = rl.preset_config("cpu")
    assert cfg.crops == (rl.FAR_LIGHT_CROP,) and cfg.n_views == 3
    assert cfg.camera_size == (320, 160)           # the recorded size: the crop needs it
    assert rl.preset_config("cpu", crops=()).camera_size == (160, 80)
    x = torch.rand(2, 2, 3, 160, 320)
    # sessions 8-9's box (0.375, 0.125, 0.5, 0.5) of 320x160 is x 120-280, y 20-100: exactly
    # 160x80, so the view is those pixels
    one = rl.RedLightClassifier(rl.preset_config("cpu", crops=(rl.FAR_LIGHT_CROP_1TO1,))).eval()
    views = one.preprocess(x).view(2, 3, 3, 80, 160)
    assert torch.equal(views[:, 2], (x[:, 0, :, 20:100, 120:280] - one.mean) / one.std)
    # the preset's (0.5, 0.2, 0.3, 0.3) is x 160-256, y 32-80 (96x48), magnified 5/3
    model = rl.RedLightClassifier(cfg).eval()
    views = model.preprocess(x).view(2, 3, 3, 80, 160)
    up = torch.nn.functional.interpolate(x[:, 0, :, 32:80, 160:256], size=(80, 160),
                                         mode="bilinear", align_corners=False)
    assert torch.allclose(views[:, 2], (up - model.mean) / model.std)
    whole = torch.nn.functional.interpolate(x[:, 1], size=(80, 160), mode="bilinear",
                                            align_corners=False, antialias=True)
    assert torch.allclose(views[:, 1], (whole - model.mean) / model.std)
    # the head reads one more view's features; the backbone is shared
    no_crop = rl.RedLightClassifier(rl.preset_config("cpu", crops=()))
    assert rl.n_params(model) - rl.n_params(no_crop) == model.net.get_classifier().in_features // 3
    with torch.no_grad():
        out = model(x)
        inside = x.clone()
        inside[:, 0, :, 40:60, 200:220] = 1.0       # only inside the box, front camera
        assert out.shape == (2,) and not torch.allclose(model(inside), out)
    spec = rl.model_spec(cfg)
    assert spec["crops"] == [list(rl.FAR_LIGHT_CROP)]
    assert rl.RedLightConfig.from_dict(cfg.to_dict()) == cfg      # JSON round trip


def test_bad_crops_are_refused_clearly():
    with pytest.raises(BevkitError, match="cuts 'cam_left', which the model does not read"):
        rl.RedLightConfig(cameras=("cam_front",), crops=(("cam_left", 0, 0, 0.5, 0.5),))
    with pytest.raises(BevkitError, match="must lie inside it"):
        rl.RedLightConfig(cameras=("cam_front",), crops=(("cam_front", 0.75, 0, 0.5, 0.5),))
    with pytest.raises(BevkitError, match=r"\(camera, x0, y0, w, h\)"):
        rl.RedLightConfig(cameras=("cam_front",), crops=(("cam_front", 0.5),))
    from bevkit.cli import _crops
    assert _crops(None) is None and _crops(["none"]) == []
    assert _crops(["cam_front:0.375,0.125,0.5,0.5"]) == [["cam_front", 0.375, 0.125, 0.5, 0.5]]
    for bad in ("cam_front", "cam_front:0.1,0.2,0.3", ":0.1,0.2,0.3,0.4", "cam_front:a,b,c,d"):
        with pytest.raises(BevkitError, match="CAM:X0,Y0,W,H"):
            _crops([bad])


def test_a_crop_run_trains_records_its_box_and_gets_full_resolution_in_the_loop(data, tmp_path,
                                                                               capsys):
    out = tmp_path / "crop"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 4, "--calib-episodes", 0,
         "--crop", "cam_front:0.375,0.125,0.5,0.5")
    rec = json.loads((out / "best.json").read_text())
    assert rec["model_config"]["crops"] == [["cam_front", 0.375, 0.125, 0.5, 0.5]]
    assert rec["model_spec"]["crops"] == rec["model_config"]["crops"]
    model, _ = T.load(out)
    assert model.cfg.n_views == 3
    # a resume keeps the box; asking for none in that folder is refused
    task, _ = T.task_and_config("tiny", out=out)
    assert task.cfg.crops == model.cfg.crops
    capsys.readouterr()
    assert main(["train", "redlight", "--data", str(data), "--preset", "tiny", "--out",
                 str(out), "--quiet", "--threads", "1", "--steps", "6", "--crop", "none"]) == 2
    assert "model_config" in capsys.readouterr().err
    # the closed loop decodes the cameras at the recorded size for it
    from bevkit.env import perception as P
    per = P.Perception(["redlight"], get_config("tiny"), {"redlight": str(out)})
    rng = np.random.default_rng(0)
    per._frame = {"jpeg": {c: P.encode_camera(rng.integers(0, 255, (160, 320, 3), np.uint8))
                           for c in ("cam_left", "cam_front", "cam_right")}}
    assert per.camera_images("redlight").shape == (2, 3, 160, 320)
    per.red_light()
    assert 0.0 <= per._frame["red_p"] <= 1.0
    # a record whose spec and config disagree on the box is refused
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    rec["model_spec"]["crops"] = []
    (bad / "best.json").write_text(json.dumps(rec))
    with pytest.raises(BevkitError, match="mismatch in 'crops'"):
        T.load(bad)
    # eval reads the recorded size too
    assert main(["eval", "redlight", "--ckpt", str(out), "--data", str(data), "--threads", "1",
                 "--out", str(tmp_path / "ev")]) == 0


def test_a_jittered_crop_cuts_the_moved_box_and_stops_at_the_edge():
    torch.manual_seed(0)
    model = rl.RedLightClassifier(rl.preset_config("cpu", crops=(rl.FAR_LIGHT_CROP_1TO1,))).eval()
    x = torch.rand(3, 2, 3, 160, 320)
    base = model.preprocess(x).view(3, 3, 3, 80, 160)
    # the 1:1 box is x 120-280, y 20-100; frame 0 stays, frame 1 moves (+7, -5), frame 2 is
    # asked to move (+100, -100) and stops at the image's edge: x 160-320, y 0-80
    shift = torch.tensor([[[0, 0]], [[7, -5]], [[100, -100]]])
    views = model.preprocess(x, shift).view(3, 3, 3, 80, 160)
    assert torch.equal(views[:, :2], base[:, :2])               # the whole cameras are kept
    assert torch.equal(views[0, 2], base[0, 2])
    assert torch.equal(views[1, 2], (x[1, 0, :, 15:95, 127:287] - model.mean[0]) / model.std[0])
    assert torch.equal(views[2, 2], (x[2, 0, :, 0:80, 160:320] - model.mean[0]) / model.std[0])
    assert rl.shifted_box((120, 20, 280, 100), -200, 300, 320, 160) == (0, 80, 160, 160)
    with pytest.raises(BevkitError, match=r"crop_shift must be \(B, n_crops, 2\)"):
        model.preprocess(x, torch.zeros(3, 2, 2, dtype=torch.long))


def test_crop_jitter_draws_moves_within_its_bounds_only_in_training(tmp_path):
    task, _ = T.task_and_config("cpu", crop_jitter=[16, 8], shuffle_buffer=0, out=tmp_path)
    batch = {"frame": torch.arange(64), "red_light": torch.zeros(64),
             "cameras": torch.zeros(64, 2, 3, 160, 320, dtype=torch.uint8)}
    a = task.augment(batch, np.random.default_rng(0))["crop_shift"]
    b = task.augment(batch, np.random.default_rng(0))["crop_shift"]
    assert a.shape == (64, 1, 2) and torch.equal(a, b)          # seeded: reproducible
    assert a[..., 0].abs().max() == 16 and a[..., 1].abs().max() == 8   # reaches, never passes
    assert len(torch.unique(a[..., 0])) > 20                    # spread over the range
    assert "crop_shift" not in T.task_and_config("cpu", out=tmp_path / "n")[0].augment(
        batch, np.random.default_rng(0))                        # default: none
    for bad in ([-1, 2], [1.5, 2], ["a", "b"], [3]):
        with pytest.raises(BevkitError, match="--crop-jitter must be two non-negative"):
            T.task_and_config("cpu", crop_jitter=bad)
    with pytest.raises(BevkitError, match="this model cuts none"):
        T.task_and_config("cpu", crops=[], crop_jitter=[4, 0])


def test_a_jittered_run_records_its_jitter_and_resumes_with_it(data, tmp_path):
    out = tmp_path / "jit"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 3, "--calib-episodes", 0,
         "--crop", "cam_front:0.375,0.125,0.5,0.5", "--crop-jitter", "12,6")
    run = json.loads((out / "train.json").read_text())
    assert run["train"]["options"]["crop_jitter"] == [12, 6]
    task, _ = T.task_and_config("tiny", out=out)
    assert task.crop_jitter == (12, 6)
    assert main(["train", "redlight", "--data", str(data), "--preset", "tiny", "--out",
                 str(tmp_path / "bad"), "--quiet", "--crop-jitter", "4"]) == 2


def test_turn_jitter_turns_all_of_a_frames_views_by_one_angle(data, tmp_path):
    """--turn-jitter: each frame's cameras are warped by `turn_views` with one angle drawn in
    [-DEG, DEG] from the step's rng (reproducible), the rig read from the dataset's recorded
    calibration at the fed size; bad values are refused; a run records it and resumes with it."""
    from bevkit.data.dataset import read_meta
    from bevkit.render.camera import CameraRig, turn_views
    meta = read_meta(Path(data))
    task, _ = T.task_and_config("cpu", turn_jitter=6, shuffle_buffer=0, out=tmp_path / "t")
    task.check_data(meta)
    W, H = task.cfg.camera_size
    rig = CameraRig.from_dict(meta["cameras"]["calibration"]).scaled(W, H)
    x = torch.from_numpy(np.random.default_rng(1).integers(0, 256, (5, 2, 3, H, W), np.uint8))
    got = task.turned(x, np.random.default_rng(3))
    angles = np.random.default_rng(3).uniform(-6, 6, 5)
    cams = [rig[c] for c in task.cfg.cameras]
    for k in range(5):
        assert torch.equal(got[k], torch.from_numpy(turn_views(x[k].numpy(), cams, angles[k])))
    assert not torch.equal(got, x)
    batch = {"frame": torch.arange(5), "red_light": torch.zeros(5), "cameras": x}
    a = task.augment(batch, np.random.default_rng(0))["cameras"]
    assert torch.equal(a, task.augment(batch, np.random.default_rng(0))["cameras"])
    for bad in (-1, 31, "left", float("nan")):
        with pytest.raises(BevkitError, match="--turn-jitter must be a number of degrees"):
            T.task_and_config("cpu", turn_jitter=bad)
    out = tmp_path / "turn"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 2, "--calib-episodes", 0, "--turn-jitter", "4.5")
    run = json.loads((out / "train.json").read_text())
    assert run["train"]["options"]["turn_jitter"] == 4.5
    assert T.task_and_config("tiny", out=out)[0].turn_jitter == 4.5
    assert T.task_and_config("tiny", out=tmp_path / "new")[0].turn_jitter == 0.0


def test_a_cpu_run_from_before_crops_resumes_without_one(tmp_path):
    """The cpu preset cuts the far-side crop now; a run folder whose train.json predates crops
    (`runs/redlight-cpu-x3`, the committed checkpoint's run) resumes as it was trained."""
    (tmp_path / "train.json").write_text(json.dumps(
        {"task": "redlight", "model_config": {"backbone": "resnet18",
                                              "cameras": ["cam_front", "cam_right"]},
         "train": {"options": {"calib_episodes": 6}}}))
    task, _ = T.task_and_config("cpu", out=tmp_path)
    assert task.cfg.crops == () and task.cfg.camera_size == (160, 80)
    fresh, _ = T.task_and_config("cpu", out=tmp_path / "new")
    assert fresh.cfg.crops == (rl.FAR_LIGHT_CROP,)


def test_stops_tool_names_the_light_of_each_red_stretch(tmp_path):
    """A red stretch with the ego at a stop zone's centre belongs to that zone's light; the
    training count is per (town, light)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from bevkit.data import schema as S
    from bevkit.render.camera import default_rig
    from bevkit.render.scene import red_lamp_centres
    from bevkit.sim.layouts import get_town
    tool = load_tool("redlight_stops")
    assert tool.stretches([0, 1, 1, 0, 1, 0, 0, 1]) == [(1, 2), (4, 4), (7, 7)]
    town = get_town("Town03")
    centres = town.stop_zones.mean(axis=1)
    zone = next(z for z in range(len(centres))            # a zone no other light's zone overlaps
                if tool.lights_at(town, centres[z]) == [int(town.stop_zone_light[z])])
    light = int(town.stop_zone_light[zone])
    heading = float(town.lights[light].heading)
    weather = json.dumps({"name": "noon"})

    def dataset(root, episodes):
        (root / "data").mkdir(parents=True)
        pq.write_table(pa.table({"episode_id": [e for e, _, _ in episodes],
                                 "town": ["Town03"] * len(episodes),
                                 "split": [s for _, s, _ in episodes],
                                 "weather_start": [weather] * len(episodes)}),
                       root / "episodes.parquet")
        rows = [(e, f, *(centres[zone] if red else (0.0, 0.0)), heading, red)
                for e, _, labels in episodes for f, red in enumerate(labels)]
        pq.write_table(pa.table(dict(zip(("episode_id", "frame", "ego_x", "ego_y", "ego_yaw",
                                          "red_light"), map(list, zip(*rows))))),
                       root / "data" / "f.parquet")
        (root / "meta.json").write_text(json.dumps({
            "format": S.FORMAT_NAME, "schema_version": S.SCHEMA_VERSION,
            "cameras": {"width": 320, "height": 160, "calibration": default_rig().to_dict()}}))
        return root

    test = dataset(tmp_path / "test", [(0, "val", [False, True, True, True, False])])
    train = dataset(tmp_path / "train", [(0, "train", [True, True, False, True]),
                                         (1, "val", [True])])           # val: not counted
    out = tool.main(["--data", str(test), "--train-data", str(train), "--json"])
    (stop,) = out["stops"]
    assert stop["lights"] == [light] and (stop["first_frame"], stop["frames"]) == (1, 3)
    assert stop["train_stops_at_light"] == 2 and out["train_stops"] == 2
    # --lamps: the light's red lamp, seen from the zone's centre facing down the approach, is
    # where the front camera projects it, and a box around that pixel holds all 3 red frames
    uv, _ = default_rig()["cam_front"].project_world(red_lamp_centres(town)[light][None],
                                                     centres[zone], heading)
    u, v = (float(c) for c in uv[0])
    box = f"{(u - 5) / 320},{(v - 5) / 160},{10 / 320},{10 / 160}"
    out = tool.main(["--data", str(test), "--lamps", "--crop", box, "--json"])
    lamps = out["lamps"]["far"]
    assert lamps["red_frames"] == 3 and lamps["in_image"] == 1.0 and lamps["in_crop"] == 1.0
    assert lamps["u_percentiles"]["50"] == round(u, 1) and out["stops"][0]["lamp_u_range"] == \
        [round(u, 1)] * 2
    off = f"{(u + 6) / 320},{(v - 5) / 160},{10 / 320},{10 / 160}"          # just to its right
    assert tool.main(["--data", str(test), "--lamps", "--crop", off, "--json"]
                     )["lamps"]["far"]["in_crop"] == 0.0


def test_ablate_tool_scores_grey_inputs_and_moved_boxes_with_the_same_weights():
    tool = load_tool("redlight_ablate")
    torch.manual_seed(0)
    model = rl.RedLightClassifier(rl.preset_config(
        "tiny", crops=(("cam_front", 0.5, 0.2, 0.3, 0.3),))).eval()
    with torch.no_grad():                 # a fresh head scores ~0.5 everywhere: sharpen it
        model.net.get_classifier().weight.mul_(200.0)
    W, H = model.cfg.camera_size
    x = torch.rand(3, 2, 3, H, W)
    grey = tool.grey_variants(model, x)
    assert set(grey) == {"as_recorded", "right_camera_grey", "front_grey_outside_the_box",
                         "both_grey_outside_the_box", "front_grey_left_of_the_box"}
    shifted = tool.box_shifts(model, x, [0.0, -0.2, -0.9])        # -0.9 clamps to the edge
    assert shifted["+0.000"] == grey["as_recorded"]
    assert shifted["-0.200"] != grey["as_recorded"]                # another box, another view
    # greying what the model never reads changes nothing: outside the box of a crop-only
    # model is all of it, so only a front-free model shows it plainly
    right_only = rl.RedLightClassifier(rl.preset_config("tiny", cameras=("cam_right",),
                                                        crops=())).eval()
    g = tool.grey_variants(right_only, x[:, 1:])
    assert set(g) == {"as_recorded", "right_camera_grey"}
    # turns: 0 degrees is the recording (bytes round-trip exactly), a turn is another view
    from bevkit.render.camera import default_rig
    x8 = torch.round(x * 255.0) / 255.0
    turned = tool.turns(model, x8, [0.0, 5.5], default_rig().to_dict())
    assert turned["+0.0"] == tool.mean_score(model, x8)
    assert turned["+5.5"] != turned["+0.0"]


def test_init_starts_a_run_from_another_runs_weights_and_refuses_another_model(data, run2,
                                                                              tmp_path):
    from bevkit.train.supervised import init_weights, load_state
    task, _ = T.task_and_config("tiny", out=tmp_path / "new")
    model = task.build_model()
    init_weights(model, run2, task, task.model_config(model))
    want = load_state(run2)
    assert all(torch.equal(v, want[k]) for k, v in model.state_dict().items())
    # a model of other cameras, or another task, is refused before anything is trained
    front, _ = T.task_and_config("tiny", cameras=["cam_front"], out=tmp_path / "front")
    m = front.build_model()
    with pytest.raises(BevkitError, match=r"model config differs from this run's in \['cameras'"):
        init_weights(m, run2, front, front.model_config(m))
    from bevkit.train import route as RT
    rt, _ = RT.task_and_config("tiny")
    with pytest.raises(BevkitError, match="not a 'route' model"):
        init_weights(rt.build_model(), run2, rt, {})
    # from the command line: the run records where it started
    out = tmp_path / "fine"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 2, "--calib-episodes", 1, "--init", run2)
    assert json.loads((out / "train.json").read_text())["train"]["init"] == str(run2)


def test_init_may_move_a_crop_box_but_not_change_the_views(data, tmp_path):
    """--init from a run whose crop box sits elsewhere loads its weights (the box only picks
    the pixels resized to the input); another count of crops, or no crop, is refused."""
    from bevkit.train.supervised import init_weights, load_state
    src = tmp_path / "box"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", src, "--quiet",
         "--threads", 1, "--steps", 1, "--calib-episodes", 0,
         "--crop", "cam_front:0.375,0.125,0.5,0.5")
    moved, _ = T.task_and_config("tiny", crops=[["cam_front", 0.3, 0.2, 0.4, 0.4]],
                                 out=tmp_path / "m")
    m = moved.build_model()
    init_weights(m, src, moved, moved.model_config(m))
    want = load_state(src)
    assert all(torch.equal(v, want[k]) for k, v in m.state_dict().items())
    for crops in ([], [["cam_front", 0.3, 0.2, 0.4, 0.4]] * 2):
        other, _ = T.task_and_config("tiny", crops=crops, out=tmp_path / f"o{len(crops)}")
        m = other.build_model()
        with pytest.raises(BevkitError, match=r"model config differs from this run's in "
                                              r"\['crops'\]"):
            init_weights(m, src, other, other.model_config(m))


def test_a_backbone_run_records_its_backbone_resumes_with_it_and_bad_names_are_refused(
        data, tmp_path, capsys):
    """--backbone picks the timm model (regnetx_002's classifier is nested, ``head.fc``: the
    views' widened head must replace it there); train.json and the checkpoint's spec record it,
    a resume without --backbone keeps it (not the preset's), and an unknown name is refused
    before anything is trained."""
    out = tmp_path / "r10t"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 2, "--calib-episodes", 0, "--backbone", "regnetx_002")
    run = json.loads((out / "train.json").read_text())
    assert run["model_config"]["backbone"] == "regnetx_002"
    assert rl.preset_config("tiny").backbone != "regnetx_002"
    task, _ = T.task_and_config("tiny", out=out)
    assert task.cfg.backbone == "regnetx_002"
    _cli("train", "redlight", "--data", data, "--preset", "tiny", "--out", out, "--quiet",
         "--threads", 1, "--steps", 3)                      # resumed, no --backbone
    model, rec = T.load(out)
    assert model.cfg.backbone == rec["model_spec"]["backbone"] == "regnetx_002"
    assert model.net.head.fc.in_features == model.cfg.n_views * model.net.num_features
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert main(["train", "redlight", "--data", str(data), "--preset", "tiny", "--out",
                 str(bad), "--quiet", "--backbone", "resnet_nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown timm backbone 'resnet_nope'" in err and "timm.list_models()" in err
    assert not (bad / "best.pt").exists() and not (bad / "last.pt").exists()
