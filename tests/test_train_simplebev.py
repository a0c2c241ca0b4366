"""The SimpleBEV trainer and `bevkit eval iou` (issue 5): IoU sums, resume, refusals, mirror."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from sklearn.metrics import jaccard_score, precision_score, recall_score

from bevkit import BevkitError
from bevkit.cli import main
from bevkit.data.collect import CollectConfig, collect
from bevkit.data.dataset import read_meta
from bevkit.eval.iou import IoUStats
from bevkit.render.camera import default_rig
from bevkit.train import simplebev as T
from bevkit.train.supervised import train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("sbdata") / "tiny"
    cfg = CollectConfig(towns=["Town01", "Town03"], episodes=4, episode_s=3.0, seed=3,
                        preset="tiny", val_share=0.5)
    collect(root, cfg, workers=1, progress=False, log=lambda s: None)
    split = read_meta(root)["counts"]["per_split"]
    assert split["train"]["frames"] > 0 and split["val"]["frames"] > 0
    return root


def _run(dataset, out, steps=6, classes=("road", "lane"), **kw):
    torch.set_num_threads(1)
    task, cfg = T.task_and_config("tiny", classes=list(classes), max_steps=steps, val_every=3,
                                  val_frames=6, **kw)
    return train(task, cfg, dataset, out, progress=False)


# -------------------------------------------------------------------------------------------------
# IoU statistics
# -------------------------------------------------------------------------------------------------
def test_iou_equals_sklearn_jaccard_on_random_masks():
    rng = np.random.default_rng(0)
    classes = ("road", "lane", "vehicle")
    logits = torch.from_numpy(rng.normal(size=(5, 3, 16, 16))).float()
    target = torch.from_numpy(rng.random((5, 3, 16, 16)) < [[[0.5]], [[0.1]], [[0.02]]]).float()
    res = IoUStats(classes).update(logits[:2], target[:2]).update(logits[2:], target[2:]).result()
    pred = (torch.sigmoid(logits) >= 0.5).numpy()
    gt = target.numpy() > 0.5
    for c, name in enumerate(classes):
        y, p = gt[:, c].ravel(), pred[:, c].ravel()
        assert res["classes"][name]["iou"] == pytest.approx(jaccard_score(y, p), abs=1e-12)
        assert res["classes"][name]["precision"] == pytest.approx(precision_score(y, p))
        assert res["classes"][name]["recall"] == pytest.approx(recall_score(y, p))
    assert res["frames"] == 5
    assert res["miou"] == pytest.approx(np.mean([res["classes"][c]["iou"] for c in classes]))


def test_iou_best_threshold_and_absent_class():
    # probabilities 0.4 on the positives: missed at 0.5, found at 0.35 and 0.40
    target = torch.zeros(1, 2, 4, 4)
    target[0, 0, :2] = 1
    logits = torch.full((1, 2, 4, 4), -5.0)
    logits[0, 0, :2] = float(np.log(0.4 / 0.6))
    r = IoUStats(("road", "pedestrian")).update(logits, target).result()
    assert r["classes"]["road"]["iou"] == 0.0
    assert r["classes"]["road"]["best_threshold"] == 0.35
    assert r["classes"]["road"]["best_iou"] == 1.0
    assert r["classes"]["pedestrian"]["iou"] is None          # absent and never predicted
    assert r["miou"] == 0.0                                    # mean over the present class


# -------------------------------------------------------------------------------------------------
# geometry of the mirror augmentation
# -------------------------------------------------------------------------------------------------
def test_mirrored_scene_is_seen_by_the_swapped_camera_at_the_mirrored_pixel():
    rig = default_rig(64, 32)
    assert T.mirror_symmetric(rig)
    left, right = rig["cam_left"], rig["cam_right"]
    pts = np.array([[4.0, 6.0, 0.0], [10.0, 3.0, 1.5], [2.0, 9.0, 0.5]])
    uv_l, d_l = left.project_ego(pts)
    mirrored = pts * [1.0, -1.0, 1.0]
    uv_r, d_r = right.project_ego(mirrored)
    np.testing.assert_allclose(d_l, d_r, atol=1e-9)
    np.testing.assert_allclose(uv_r[:, 0], (rig["cam_left"].width - 1) - uv_l[:, 0], atol=1e-9)
    np.testing.assert_allclose(uv_r[:, 1], uv_l[:, 1], atol=1e-9)
    # a rig with one camera moved is not mirror-symmetric
    from bevkit.render.camera import Camera, CameraRig
    moved = CameraRig((Camera("cam_left", 64, 32, 100.0, 1.3, 0.0, 2.3, 55.0),
                       rig["cam_front"], rig["cam_right"]))
    assert not T.mirror_symmetric(moved)


def test_augmentation_mirrors_images_and_masks_together():
    task, _ = T.task_and_config("tiny", classes=["road"])
    imgs = torch.zeros(1, 3, 3, 4, 6, dtype=torch.uint8)
    imgs[0, 0, :, :, 0] = 200                      # left camera, leftmost column bright
    masks = torch.zeros(1, 1, 8, 8)
    masks[0, 0, :, 0] = 1                          # road on the far left
    for seed in range(20):                         # find a draw that mirrors
        out = task.augment({"cameras": imgs, "masks": masks}, np.random.default_rng(seed))
        if out["masks"][0, 0, 0, -1] == 1:
            break
    else:
        pytest.fail("no draw mirrored in 20 tries")
    assert out["masks"][0, 0, :, -1].all() and not out["masks"][0, 0, :, 0].any()
    # the bright column is now the rightmost column of the *right* camera
    assert out["cameras"][0, 2, :, :, -1].min() > 0.3
    # (contrast jitter moves the dark pixels a little off zero)
    assert out["cameras"][0, 0].max() < 0.1 and out["cameras"][0, 2, :, :, :-1].max() < 0.1


# -------------------------------------------------------------------------------------------------
# training, resume, evaluation
# -------------------------------------------------------------------------------------------------
def test_resume_reaches_the_same_weights_as_an_uninterrupted_run(dataset, tmp_path):
    whole = _run(dataset, tmp_path / "whole", steps=6)
    part = tmp_path / "part"
    task, cfg = T.task_and_config("tiny", classes=["road", "lane"], max_steps=6, val_every=3,
                                  val_frames=6)
    first = train(task, cfg, dataset, part, progress=False, stop_after=4)
    assert first["stopped"] == "stop_after" and first["step"] == 4
    second = _run(dataset, part, steps=6)
    assert second["step"] == whole["step"] == 6
    a = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)["model"]
    b = torch.load(part / "last.pt", weights_only=True)["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    for name in ("train.json", "best.pt", "best.json", "curve.csv", "curve.png"):
        assert (part / name).is_file()


def test_train_and_eval_cli_iou_matches_sklearn(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "simplebev", "--data", str(dataset), "--out", str(out), "--preset",
                 "tiny", "--classes", "road,lane", "--steps", "4", "--threads", "1",
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", "iou", "--ckpt", str(out), "--data", str(dataset), "--json",
                 "--threads", "1", "--examples", "2"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["classes_order"] == ["road", "lane"]
    assert res["frames"] == res["frames_in_split"] > 0
    for name in ("iou_val.json", "iou_val.md", "iou_val.png"):
        assert (out / name).is_file()
    md = (out / "iou_val.md").read_text()
    assert "| road |" in md and "0.924" in md                  # thesis Table 4.2 beside ours
    # recompute with scikit-learn over the whole split
    from bevkit.data.dataset import BevDataset
    model, _ = T.load(out, read_meta(dataset))
    ds = BevDataset(dataset, "val", preset="tiny", fields=("cameras", "masks"),
                    mask_classes=("road", "lane"), camera_size=(64, 32), bev_size=48,
                    fast_decode=True)
    preds, gts = [], []
    with torch.no_grad():
        for i in range(len(ds)):
            s = ds[i]
            logit = model(s["cameras"][None].float() / 255.0)[0]
            preds.append((torch.sigmoid(logit) >= 0.5).numpy())
            gts.append(s["masks"].numpy() > 0.5)
    P, G = np.stack(preds), np.stack(gts)
    for c, name in enumerate(("road", "lane")):
        y, p = G[:, c].ravel(), P[:, c].ravel()
        got = res["classes"][name]["iou"]
        if not (y.any() or p.any()):
            assert got is None                     # undefined: absent and never predicted
        else:
            assert got == pytest.approx(jaccard_score(y, p), abs=1e-9)


def test_mismatched_checkpoints_are_refused(dataset, tmp_path):
    out = tmp_path / "run"
    _run(dataset, out, steps=3, classes=("road", "lane"))
    meta = read_meta(dataset)
    with pytest.raises(BevkitError, match="mismatch in 'classes'"):
        T.load(out, meta, classes=["road", "vehicle"])
    other = copy.deepcopy(meta)
    other["cameras"]["calibration"]["cameras"][0]["yaw_deg"] = 45.0
    with pytest.raises(BevkitError, match="calibration_hash"):
        T.load(out, other)
    other = copy.deepcopy(meta)
    other["cameras"]["names"] = ["cam_front"]
    with pytest.raises(BevkitError, match="mismatch in 'cameras'"):
        T.load(out, other)
    # resuming into the folder with other classes is refused, and nothing is overwritten
    before = (out / "last.pt").read_bytes()
    with pytest.raises(BevkitError, match="different 'model_config'"):
        _run(dataset, out, steps=6, classes=("road",))
    assert (out / "last.pt").read_bytes() == before
    # a folder that is not a SimpleBEV run, and a truncated checkpoint
    with pytest.raises(BevkitError, match="no best.json"):
        T.load(tmp_path, meta)
    rec = json.loads((out / "best.json").read_text())
    (out / "best.json").write_text(json.dumps({**rec, "task": "route"}))
    with pytest.raises(BevkitError, match="not a 'simplebev' model"):
        T.load(out, meta)
    (out / "best.json").write_text(json.dumps(rec))
    data = (out / "best.pt").read_bytes()
    (out / "best.pt").write_bytes(data[: len(data) // 3])
    with pytest.raises(BevkitError, match="truncated or corrupt"):
        T.load(out, meta)


def test_cli_refuses_bad_training_input(dataset, tmp_path, capsys):
    assert main(["train", "simplebev", "--data", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "r"), "--preset", "tiny"]) == 2
    assert "not a bevkit dataset" in capsys.readouterr().err
    assert main(["train", "simplebev", "--data", str(dataset), "--out", str(tmp_path / "r"),
                 "--preset", "tiny", "--classes", "road,sky"]) == 2
    assert "sky" in capsys.readouterr().err
    assert main(["train", "simplebev", "--data", str(dataset), "--out", str(tmp_path / "r"),
                 "--preset", "tiny", "--pos-weight", "lane:4"]) == 2
    assert "CLASS=NUMBER" in capsys.readouterr().err
    assert not (tmp_path / "r" / "last.pt").exists()


def test_one_cycle_schedule_shape():
    from bevkit.train.supervised import one_cycle
    assert one_cycle(0.0, 0.1) == pytest.approx(0.1 / 25)         # torch's div_factor
    assert one_cycle(0.1, 0.1) == pytest.approx(0.1)               # peak after the warm-up
    assert one_cycle(0.55, 0.1) == pytest.approx((0.1 + 0.1 / 25 / 1e4) / 2)   # cosine midpoint
    assert one_cycle(1.0, 0.1) == pytest.approx(0.1 / 25 / 1e4)    # final_div_factor
    assert one_cycle(2.0, 0.1) == one_cycle(1.0, 0.1)
    up = [one_cycle(p, 0.1) for p in np.linspace(0, 0.1, 11)]
    down = [one_cycle(p, 0.1) for p in np.linspace(0.1, 1, 11)]
    assert np.all(np.diff(up) > 0) and np.all(np.diff(down) < 0)


def test_windowed_sampler_mixes_row_groups_and_covers_the_epoch(dataset):
    from bevkit.data.dataset import BevDataset, RowGroupShuffleSampler
    ds = BevDataset(dataset, "all", preset="tiny", fields=("masks",))
    groups = ds.row_groups()
    assert len(groups) >= 4
    group_of = {int(i): g for g, idx in enumerate(groups) for i in idx}
    one = list(RowGroupShuffleSampler(ds, seed=3, window=1))
    many = list(RowGroupShuffleSampler(ds, seed=3, window=len(groups)))
    assert sorted(one) == sorted(many) == list(range(len(ds)))      # every frame once
    # window 1: runs of one group; a whole-epoch window: the first 8 come from several groups
    assert len({group_of[i] for i in one[:len(groups[0])]}) == 1
    assert len({group_of[i] for i in many[:8]}) >= 3
    s = RowGroupShuffleSampler(ds, seed=3, window=2)
    s.set_epoch(1)
    assert list(s) != list(RowGroupShuffleSampler(ds, seed=3, window=2))   # new epoch order
