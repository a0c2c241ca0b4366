"""Data collection, the on-disk format and the reader (issue 4; SPEC 9, 10)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from bevkit import BevkitError
from bevkit.data import schema as S
from bevkit.data.collect import (CollectConfig, EpisodeRecorder, collect, episode_spec,
                                 episodes_for_hours, split_of)
from bevkit.data.noiser import (LATERAL, LONGITUDINAL, EpisodeNoiser, NoiseConfig, Noiser,
                                episode_flags, speed_scale)
from bevkit.data.tools import info, validate
from bevkit.data.writer import FrameBuffer, ShardWriter, pack_bev, unpack_bev
from bevkit.sim.ego import Control

ROOT = Path(__file__).resolve().parents[1]
TOWNS = ["Town01", "Town02"]


def tiny_config(**kw) -> CollectConfig:
    base = dict(towns=TOWNS, episodes=3, episode_s=3.0, seed=7, preset="tiny", shard_mb=256.0,
                noise=NoiseConfig(lateral_share=1.0, longitudinal_share=0.5))
    base.update(kw)
    return CollectConfig(**base)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    collect(root, tiny_config(), workers=1, progress=False, log=lambda s: None)
    return root


def copy_of(dataset, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(dataset, dst)
    return dst


# ---------------------------------------------------------------------------------------------
# format

def _random_row(rng, ep, k):
    row = {}
    for name, tp, _, _ in S.FRAME_COLUMNS:
        if name in S.CAMERA_COLUMNS:
            row[name] = rng.bytes(int(rng.integers(10, 200)))
        elif name == "bev_layers":
            row[name] = pack_bev(rng.random(S.BEV_SHAPE) < 0.3)
        elif name in ("episode_id",):
            row[name] = ep
        elif name == "frame":
            row[name] = k
        elif name in ("target_gnss", "target_local"):
            row[name] = rng.normal(size=tp.list_size)
        elif name == "target_ego":
            row[name] = rng.normal(size=tp.list_size).astype(np.float32)
        elif str(tp) == "bool":
            row[name] = bool(rng.random() < 0.5)
        elif str(tp) == "string":
            row[name] = json.dumps([{"type": "x", "t": float(k)}]) if name == "events" else "noon"
        elif str(tp) in ("int8", "int32"):
            row[name] = int(rng.integers(0, 100))
        elif str(tp) == "float":                                     # float32
            row[name] = float(np.float32(rng.normal()))
        else:
            row[name] = float(rng.normal())
    return row


def test_write_then_read_every_column(tmp_path):
    rng = np.random.default_rng(0)
    w = ShardWriter(tmp_path, 1003)
    rows = []
    for ep, n in ((5, 70), (9, 20)):
        buf = FrameBuffer()
        for k in range(n):
            r = _random_row(rng, ep, k)
            buf.append(r)
            rows.append(r)
        w.write_episode(buf.to_table(), {"episode_id": ep})
    assert w.tmp.exists() and not w.path.exists()
    entry = w.close()
    assert not w.tmp.exists() and w.path.exists()
    assert entry["path"] == "data/chunk-001/file-003.parquet" and entry["rows"] == 90
    f = pq.ParquetFile(w.path)
    assert S.schema_mismatch(f.schema_arrow) is None
    # 70 frames -> 2 row groups of 35; 20 frames -> 1 group: row groups never span episodes
    assert [f.metadata.row_group(g).num_rows for g in range(f.metadata.num_row_groups)] == \
        [35, 35, 20]
    t = f.read().to_pydict()
    for name in S.COLUMN_NAMES:
        for k, r in enumerate(rows):
            got, want = t[name][k], r[name]
            if isinstance(want, np.ndarray):
                np.testing.assert_array_equal(np.asarray(got, want.dtype), want, err_msg=name)
            else:
                assert got == want, (name, k)
    # bits unpack to the same layers; camera columns neither compressed nor dictionary-encoded
    b = rng.random(S.BEV_SHAPE) < 0.5
    np.testing.assert_array_equal(unpack_bev(pack_bev(b)), b)
    rg = f.metadata.row_group(0)
    cols = {rg.column(i).path_in_schema: rg.column(i) for i in range(rg.num_columns)}
    assert cols["cam_front"].compression == "UNCOMPRESSED"
    assert not any("DICT" in e for e in cols["cam_front"].encodings)
    assert cols["bev_layers"].compression == "ZSTD"


def test_collected_dataset_round_trip(dataset):
    """Reader values equal the raw Parquet values; frames are consistent with the episode table."""
    from bevkit.data.dataset import BevDataset
    assert validate(dataset)["ok"], validate(dataset)["problems"]
    meta = json.loads((dataset / "meta.json").read_text())
    assert meta["bev"]["layers"] == list(__import__("bevkit.render.bev").render.bev.BEV_LAYERS)
    from bevkit.render.camera import default_rig
    assert meta["cameras"]["calibration"] == json.loads(json.dumps(default_rig().to_dict()))
    eps = pq.read_table(dataset / "episodes.parquet").to_pylist()
    assert [e["episode_id"] for e in eps] == [0, 1, 2]
    assert [e["town"] for e in eps] == ["Town01", "Town02", "Town01"]
    ds = BevDataset(dataset, split="all", preset="tiny",
                    fields=("cameras", "masks", "bev", "red_light", "targets", "control",
                            "executed", "measurements", "layers"))
    assert len(ds) == sum(e["frames"] for e in eps)
    raw = pq.read_table(dataset / eps[1]["shard"]).to_pydict()
    i = int(ds.ep_start[1]) + 17
    x = ds[i]
    r = eps[1]["row_start"] + 17
    assert int(x["episode_id"]) == 1 and int(x["frame"]) == 17
    assert tuple(x["cameras"].shape) == (3, 3, 32, 64)
    assert tuple(x["masks"].shape) == (4, 48, 48) and tuple(x["bev"].shape) == (15, 48, 48)
    np.testing.assert_allclose(x["targets"].numpy().reshape(-1), raw["target_ego"][r], rtol=1e-6)
    np.testing.assert_allclose(x["control"].numpy(), [raw["expert_steer"][r],
                                                      raw["expert_throttle"][r],
                                                      raw["expert_brake"][r]], rtol=1e-6)
    assert float(x["red_light"]) == float(raw["red_light"][r])
    layers = unpack_bev(raw["bev_layers"][r])
    road = layers[0].reshape(48, 4, 48, 4).mean(axis=(1, 3)) >= 0.5
    np.testing.assert_array_equal(x["masks"][0].numpy() > 0.5, road)
    lane = layers[2].reshape(48, 4, 48, 4).any(axis=(1, 3))
    np.testing.assert_array_equal(x["masks"][1].numpy() > 0.5, lane)
    # frames are 10 Hz and weather drifts inside the episode
    t = np.asarray(raw["t"])[eps[1]["row_start"]: eps[1]["row_start"] + eps[1]["frames"]]
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-5)
    az = raw["weather_sun_azimuth_angle"]
    assert az[eps[1]["row_start"]] != az[eps[1]["row_start"] + eps[1]["frames"] - 1]
    # clean labels: executed == expert exactly where no perturbation is on
    for k in range(len(raw["frame"])):
        same = (raw["steer"][k] == raw["expert_steer"][k]
                and raw["throttle"][k] == raw["expert_throttle"][k]
                and raw["brake"][k] == raw["expert_brake"][k])
        if not raw["noisy"][k]:
            assert same
    assert any(raw["noisy"]) or eps[1]["noisy_frames"] == 0


def test_dataloader_workers(dataset):
    import torch
    from bevkit.data.dataset import BevDataset, RowGroupShuffleSampler
    ds = BevDataset(dataset, split="all", preset="tiny", fields=("cameras", "masks"))
    sampler = RowGroupShuffleSampler(ds, seed=1)
    assert sorted(sampler) == list(range(len(ds)))
    dl = torch.utils.data.DataLoader(ds, batch_size=8, sampler=sampler, num_workers=1)
    b = next(iter(dl))
    assert tuple(b["cameras"].shape) == (8, 3, 3, 32, 64) and b["masks"].shape[1] == 4


# ---------------------------------------------------------------------------------------------
# perturbations

def _event(kind, seed=0):
    """Run a noiser until its first event ends: (times, values, duration T, intensity)."""
    n = Noiser(kind, np.random.default_rng(seed))
    ts, vs, T, intensity = [], [], None, n.intensity
    for k in range(2000):
        t = round(k * 0.1, 6)
        v, active = n.value(t)
        if active:
            if T is None:
                T = n.duration
            ts.append(t)
            vs.append(v)
        elif T is not None:
            break
    return np.array(ts), np.array(vs), T, intensity


@pytest.mark.parametrize("kind", [LATERAL, LONGITUDINAL])
def test_triangle_shape(kind):
    for seed in range(8):
        ts, vs, T, intensity = _event(kind, seed)
        assert kind.intensity - 2 <= intensity <= kind.intensity + 2
        assert kind.min_time_s + 0.5 - 1e-9 <= T <= kind.min_time_s + 2.0 + 1e-9
        tau = ts - ts[0]
        assert tau[-1] < 2 * T <= tau[-1] + 0.1 + 1e-9                # on for 2T
        mag = np.abs(vs)
        assert len(set(np.sign(vs[1:]))) == 1                          # one sign per event
        slope = kind.rate * intensity                                  # 0.03 I per second
        expect = np.minimum(kind.cap, slope * np.minimum(tau, 2 * T - tau))
        np.testing.assert_allclose(mag, expect, atol=1e-9)             # linear up, mirror down
        peak = int(np.argmax(mag))
        assert np.all(np.diff(mag[: peak + 1]) >= -1e-12)
        assert np.all(np.diff(mag[peak:]) <= 1e-12)
        assert mag.max() <= kind.cap + 1e-12


def test_cap_reached_for_long_strong_events():
    kind = LONGITUDINAL                      # 0.03 * 12 * 4 s = 1.44 > 0.55: capped
    found = False
    for seed in range(20):
        ts, vs, T, intensity = _event(kind, seed)
        if kind.rate * intensity * T > kind.cap + 0.1:
            assert np.isclose(np.abs(vs).max(), kind.cap)
            found = True
    assert found


def test_speed_scaling_and_clean_label():
    cfg = NoiseConfig()
    noiser = EpisodeNoiser(cfg, np.random.default_rng(3), lateral=True, longitudinal=True)
    clean = Control(0.1, 0.3, 0.0)
    seen_lat = seen_thr = seen_brk = False
    for k in range(3000):
        t = round(k * 0.1, 6)
        v = 2.0 + (k % 70) * 0.1
        ex, p = noiser(clean, v, t)
        assert clean == Control(0.1, 0.3, 0.0)                       # the label is untouched
        if p.lateral_on and p.steer != 0:
            raw = p.steer / speed_scale(v)
            assert np.isclose(p.steer, raw * 25 / (2.3 * v * 3.6 + 5))
            assert np.isclose(ex.steer, np.clip(0.1 + p.steer, -1, 1))
            seen_lat = True
        else:
            assert ex.steer == 0.1
        if p.longitudinal_on and p.long > 0:
            assert np.isclose(ex.throttle, min(1, 0.3 + p.long)) and ex.brake == 0
            seen_thr = True
        elif p.longitudinal_on and p.long < 0:
            assert np.isclose(ex.brake, -p.long) and ex.throttle == 0.3
            seen_brk = True
    assert seen_lat and seen_thr and seen_brk
    assert np.isclose(speed_scale(0.0), 5.0)


def test_onset_rate_and_episode_shares():
    n = Noiser(LATERAL, np.random.default_rng(0))
    onsets, checks = 0, 0
    for k in range(40000):
        t = round(k * 0.1, 6)
        was = n.start
        idle = was is None
        second = t - n.second_counter >= 1.0 - 1e-9
        n.value(t)
        if idle and second:
            checks += 1
            onsets += n.start is not None
    assert abs(onsets / checks - 25 / 61) < 0.04
    flags = np.array([episode_flags(0, i, NoiseConfig()) for i in range(3000)])
    assert abs(flags[:, 0].mean() - 0.2) < 0.03 and abs(flags[:, 1].mean() - 0.2) < 0.03
    assert abs(np.corrcoef(flags[:, 0], flags[:, 1])[0, 1]) < 0.06   # independent draws


# ---------------------------------------------------------------------------------------------
# split and reproducibility

def test_split_by_episode_deterministic():
    s = [split_of(5, i, 0.1) for i in range(1000)]
    assert s == [split_of(5, i, 0.1) for i in range(1000)]
    assert all(sum(x == "val" for x in s[b: b + 10]) == 1 for b in range(0, 1000, 10))
    assert s != [split_of(6, i, 0.1) for i in range(1000)]
    assert all(x == "train" for x in (split_of(5, i, 0.0) for i in range(50)))
    assert all(x == "val" for x in (split_of(5, i, 1.0) for i in range(50)))   # a test collection
    for bad in (-0.1, 1.5):
        with pytest.raises(BevkitError, match=r"val share must be in \[0, 1\]"):
            tiny_config(val_share=bad)
    c = tiny_config(episodes=40)
    specs = [episode_spec(c, i) for i in range(40)]
    assert [episode_spec(c, i) for i in range(40)] == specs
    assert episodes_for_hours(1.0, 60.0) == 60


def test_dataset_split_by_episode(dataset):
    from bevkit.data.dataset import BevDataset
    tr = BevDataset(dataset, split="train", preset="tiny", fields=("red_light",))
    va = BevDataset(dataset, split="val", preset="tiny", fields=("red_light",))
    assert set(tr.ep_id.tolist()).isdisjoint(va.ep_id.tolist())
    assert len(tr) + len(va) == len(BevDataset(dataset, split="all", preset="tiny",
                                               fields=("red_light",)))


# ---------------------------------------------------------------------------------------------
# kill and resume

def test_sigkill_mid_shard_then_resume(tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "bevkit.cli", "collect", "--out", str(out), "--episodes", "6",
           "--seconds", "3", "--towns", ",".join(TOWNS), "--seed", "7", "--preset", "tiny",
           "--shard-mb", "1.0", "--quiet", "--workers", "1"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.time() + 120
    killed = False
    while time.time() < deadline and proc.poll() is None:
        meta = out / "meta.json"
        if meta.exists() and list(out.rglob("*.parquet.tmp")):
            try:
                shards = json.loads(meta.read_text())["shards"]
            except ValueError:
                shards = []
            if shards:
                proc.send_signal(signal.SIGKILL)
                killed = True
                break
        time.sleep(0.02)
    proc.wait(timeout=30)
    assert killed, proc.stderr.read().decode()[-2000:]
    assert list(out.rglob("*.parquet.tmp"))                          # the open shard is left
    res = validate(out)
    assert not res["ok"]
    # resume with the same options (two worker processes this time)
    c = CollectConfig(towns=TOWNS, episodes=6, episode_s=3.0, seed=7, preset="tiny",
                      shard_mb=1.0)
    collect(out, c, workers=2, progress=False, log=lambda s: None)
    res = validate(out)
    assert res["ok"], res["problems"]
    eps = pq.read_table(out / "episodes.parquet").column("episode_id").to_pylist()
    assert eps == list(range(6))
    # episode 4 (collected in whichever process) equals a fresh single-process recording
    table, _ = EpisodeRecorder(c).record(episode_spec(c, 4))
    e4 = [e for e in pq.read_table(out / "episodes.parquet").to_pylist() if e["episode_id"] == 4][0]
    got = pq.read_table(out / e4["shard"]).slice(e4["row_start"], e4["row_count"])
    assert got.equals(table.replace_schema_metadata(got.schema.metadata))


def test_resume_refuses_other_config(dataset, tmp_path):
    root = copy_of(dataset, tmp_path)
    with pytest.raises(BevkitError, match="different config.*seed"):
        collect(root, tiny_config(seed=8), progress=False, log=lambda s: None)
    meta = collect(root, tiny_config(), progress=False, log=lambda s: None)  # same: nothing to do
    assert meta["counts"]["complete"]


# ---------------------------------------------------------------------------------------------
# validation and versions

def _shard(root) -> Path:
    return root / json.loads((root / "meta.json").read_text())["shards"][0]["path"]


def test_truncated_shard_fails_validation(dataset, tmp_path):
    from bevkit.cli import main
    root = copy_of(dataset, tmp_path)
    p = _shard(root)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    res = validate(root)
    assert not res["ok"] and any(str(p) in m for m in res["problems"])
    assert main(["dataset", "validate", str(root)]) == 1


def test_edited_shard_fails_validation(dataset, tmp_path, capsys):
    from bevkit.cli import main
    root = copy_of(dataset, tmp_path)
    p = _shard(root)
    data = bytearray(p.read_bytes())
    data[len(data) // 3] ^= 0xFF                                      # one flipped byte
    p.write_bytes(bytes(data))
    res = validate(root)
    assert not res["ok"] and any(str(p) in m and "sha256" in m for m in res["problems"])
    assert main(["dataset", "validate", str(root)]) == 1
    assert str(p) in capsys.readouterr().err


def test_unknown_schema_version_refused(dataset, tmp_path):
    from bevkit.data.dataset import BevDataset
    root = copy_of(dataset, tmp_path)
    meta = json.loads((root / "meta.json").read_text())
    meta["schema_version"] = 99
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(BevkitError, match="schema version 99 is not supported"):
        BevDataset(root)
    assert not validate(root)["ok"]


def test_info_and_show(dataset, tmp_path):
    d = info(dataset)
    assert d["episodes"] == 3 and d["by_town_split"]["all/all"]["frames"] == d["frames"]
    assert 0 <= d["noisy_frames_share"] <= 1 and d["bytes_per_hour"] > 0
    from bevkit.cli import main
    out = tmp_path / "f.png"
    assert main(["dataset", "show", str(dataset), "--episode", "1", "--frame", "5",
                 "--out", str(out)]) == 0
    import cv2
    assert cv2.imread(str(out)).shape[1] == 960


# ---------------------------------------------------------------------------------------------
# the README's snippets read a shard with no bevkit code

def test_readme_snippets_run(dataset):
    text = (ROOT / "datasets" / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    ran = 0
    for code in blocks:
        if "import bevkit" in code or "from bevkit" in code:
            continue
        for mod in ("polars", "duckdb"):
            if f"import {mod}" in code:
                pytest.importorskip(mod)
        code = code.replace("datasets/cpu-small", str(dataset))
        exec(compile(code, "README.md", "exec"), {})
        ran += 1
    assert ran >= 3


def test_a_town_named_twice_gets_twice_the_episodes():
    """`--towns Town01-Town06,Town03-Town06` (docs/collect.md): episodes cycle through the 10
    names, so the far-side towns get 8 episodes in 10 and the near-side ones 2."""
    from collections import Counter

    from bevkit.sim.layouts import parse_towns
    towns = parse_towns("Town01-Town06,Town03-Town06")
    assert towns == ["Town01", "Town02", "Town03", "Town04", "Town05", "Town06",
                     "Town03", "Town04", "Town05", "Town06"]
    c = CollectConfig(towns=towns, episodes=300)
    n = Counter(episode_spec(c, i).town for i in range(300))
    assert n == {"Town01": 30, "Town02": 30, "Town03": 60, "Town04": 60, "Town05": 60,
                 "Town06": 60}
