"""Collection and loading speed (issue 4).

    python tools/bench_collect.py [--json] [--town Town03] [--seconds 30] [--samples 2000]

- frames_per_s: one worker, end to end: world step, autopilot, noiser, three cameras, the nine
  BEV layers at 192 px, JPEG encoding, bit packing, the Arrow table and the Parquet write (town
  setup excluded: a warm-up episode builds the per-town caches first).
- bytes_per_frame: shard bytes / frames.
- loader_samples_per_s: one DataLoader worker (num_workers=1, batch 32, RowGroupShuffleSampler)
  delivering SimpleBEV inputs at the cpu preset: three decoded cameras (160x80, INTER_AREA) and
  four class masks (road, lane, vehicle, pedestrian at 96 px). Also reported: the same with
  libjpeg's reduced-size decoding (`fast_decode`), in-process (num_workers=0) and with a plain
  random sampler (one row group read per sample).
Goals: 100 frames/s per core, 500 samples/s per loader worker.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def bench_collect(town: str, seconds: float, root: Path) -> dict:
    import cv2
    from bevkit.data.collect import CollectConfig, EpisodeRecorder, episode_spec
    from bevkit.data.noiser import NoiseConfig
    from bevkit.data.writer import ShardWriter
    cv2.setNumThreads(1)
    c = CollectConfig(towns=[town], episodes=2, episode_s=seconds, seed=1, preset="cpu",
                      noise=NoiseConfig(lateral_share=1.0, longitudinal_share=1.0), end_on=[])
    rec = EpisodeRecorder(c)
    warm = CollectConfig(**{**c.__dict__, "episode_s": 1.0})
    EpisodeRecorder.record(rec, episode_spec(warm, 0))           # builds the town's caches
    w = ShardWriter(root, 0)
    t0 = time.perf_counter()
    table, record = rec.record(episode_spec(c, 0))
    t1 = time.perf_counter()
    w.write_episode(table, record)
    entry = w.close()
    t2 = time.perf_counter()
    n = table.num_rows
    return {"frames": n, "frames_per_s": n / (t2 - t0), "record_ms_per_frame": 1e3 * (t1 - t0) / n,
            "write_ms_per_frame": 1e3 * (t2 - t1) / n, "bytes_per_frame": entry["bytes"] / n,
            "shard": entry}


def _meta(root: Path, entry: dict):
    """A minimal dataset around the bench shard so BevDataset can read it."""
    from bevkit.data.collect import CollectConfig, DatasetState
    from bevkit.data.writer import read_shard_episodes
    c = CollectConfig(towns=["Town03"], episodes=1, preset="cpu")
    st = DatasetState(root, c)
    eps = read_shard_episodes(root / entry["path"])
    for e in eps:
        e["split"] = "train"
    st.add_shard(entry, eps)
    st.save()


def bench_loader(root: Path, samples: int, workers: int, fast: bool, grouped: bool) -> float:
    import torch
    from bevkit.data.dataset import BevDataset, RowGroupShuffleSampler
    ds = BevDataset(root, split="train", preset="cpu", fields=("cameras", "masks"),
                    fast_decode=fast)
    sampler = RowGroupShuffleSampler(ds, seed=0) if grouped else \
        torch.utils.data.RandomSampler(ds, generator=torch.Generator().manual_seed(0))
    dl = torch.utils.data.DataLoader(ds, batch_size=32, sampler=sampler, num_workers=workers,
                                     persistent_workers=workers > 0, prefetch_factor=4
                                     if workers > 0 else None)
    n, t0, epoch = 0, None, 0
    while n < samples:
        if grouped:
            sampler.set_epoch(epoch)
        for b in dl:
            if t0 is None:          # the first batch pays for worker start-up
                t0 = time.perf_counter()
                continue
            n += len(b["cameras"])
            if n >= samples:
                break
        epoch += 1
    return n / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--town", default="Town03")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--samples", type=int, default=2000)
    a = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    root = Path(tempfile.mkdtemp(prefix="bench_collect_"))
    try:
        col = bench_collect(a.town, a.seconds, root)
        _meta(root, col.pop("shard"))
        res = {"town": a.town, **col,
               "loader_samples_per_s": bench_loader(root, a.samples, 1, False, True),
               "loader_fast_decode_samples_per_s": bench_loader(root, a.samples, 1, True, True),
               "loader_in_process_samples_per_s": bench_loader(root, a.samples, 0, False, True),
               "loader_random_sampler_samples_per_s": bench_loader(root, a.samples // 4, 1,
                                                                   False, False),
               "goals": {"frames_per_s": 100, "loader_samples_per_s": 500}}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:40s} {v:.1f}" if isinstance(v, float) else f"{k:40s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
