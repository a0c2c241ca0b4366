"""Collection throughput, process backend vs Ray backend (issue 9; goal: Ray within 10 %).

    python tools/bench_ray.py [--workers 2] [--episodes 6] [--seconds 30] [--towns Town01,Town02]
                              [--rounds 2] [--preset cpu] [--json]

Collects the same episodes (same seed) into temporary datasets: `bevkit collect` with `--workers
W` processes, and with `--backend ray` on a local Ray cluster of W CPUs, `--rounds` times each in
the order process, ray, ray, process, ... (so a drift of the machine's load or a warm file cache
favours neither). frames_per_s = frames / wall time of `collect()`, which for both includes
starting the workers, their imports and per-town caches; the Ray cluster's own start-up
(`ray.init`) is timed apart (`ray_start_s`), since a long collection pays it once. Each backend's
figure is the mean over its rounds. Also checked: both datasets hold the same episodes, frame for
frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GOAL_RATIO = 0.9


def _timed_collect(root: Path, c, workers: int, backend: str) -> dict:
    from bevkit.data.collect import collect
    t0 = time.perf_counter()
    meta = collect(root, c, workers=workers, backend=backend, progress=False, log=lambda s: None)
    wall = time.perf_counter() - t0
    n = meta["counts"]["frames"]
    return {"frames": n, "wall_s": round(wall, 2), "frames_per_s": round(n / wall, 1)}


def _same_episodes(a: Path, b: Path) -> bool:
    import pyarrow.parquet as pq

    def frames(root):
        out = {}
        for e in pq.read_table(root / "episodes.parquet").to_pylist():
            t = pq.read_table(root / e["shard"]).slice(e["row_start"], e["row_count"])
            out[e["episode_id"]] = t.replace_schema_metadata(None)
        return out
    fa, fb = frames(a), frames(b)
    return fa.keys() == fb.keys() and all(fa[k].equals(fb[k]) for k in fa)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=30.0, help="episode length (simulated)")
    ap.add_argument("--towns", default="Town01,Town02")
    ap.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from bevkit.data.collect import CollectConfig
    from bevkit.distributed import import_ray
    from bevkit.sim.layouts import parse_towns
    c = CollectConfig(towns=parse_towns(a.towns), episodes=a.episodes, episode_s=a.seconds,
                      seed=0, preset=a.preset)
    ray = import_ray()
    tmp = Path(tempfile.mkdtemp(prefix="bench_ray_"))
    load0 = os.getloadavg()
    runs: dict[str, list[dict]] = {"process": [], "ray": []}
    starts = []
    try:
        for k in range(a.rounds):
            for backend in ("process", "ray") if k % 2 == 0 else ("ray", "process"):
                root = tmp / f"{backend}-{k}"
                if backend == "process":
                    runs[backend].append(_timed_collect(root, c, a.workers, backend))
                    continue
                t0 = time.perf_counter()
                ray.init(num_cpus=a.workers, include_dashboard=False, log_to_driver=False,
                         logging_level=logging.ERROR)
                starts.append(time.perf_counter() - t0)
                try:
                    runs[backend].append(_timed_collect(root, c, a.workers, backend))
                finally:
                    ray.shutdown()
        same = _same_episodes(tmp / "process-0", tmp / "ray-0")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    def mean_run(rs):
        return {"frames": rs[0]["frames"],
                "wall_s": round(sum(r["wall_s"] for r in rs) / len(rs), 2),
                "frames_per_s": round(sum(r["frames_per_s"] for r in rs) / len(rs), 1),
                "rounds_frames_per_s": [r["frames_per_s"] for r in rs]}
    proc, on_ray = mean_run(runs["process"]), mean_run(runs["ray"])
    ray_start = sum(starts) / len(starts)
    ratio = on_ray["frames_per_s"] / proc["frames_per_s"]
    res = {"workers": a.workers, "episodes": a.episodes, "episode_s": a.seconds,
           "rounds": a.rounds,
           "towns": c.towns, "preset": a.preset, "process": proc, "ray": on_ray,
           "ray_start_s": round(ray_start, 2), "ray_over_process": round(ratio, 3),
           "goal": f">= {GOAL_RATIO}", "pass": ratio >= GOAL_RATIO, "same_episodes": same,
           "load_average_start": [round(x, 2) for x in load0],
           "load_average_end": [round(x, 2) for x in os.getloadavg()]}
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"process backend, {a.workers} workers: {proc['frames_per_s']:.1f} frames/s "
              f"({proc['frames']} frames in {proc['wall_s']:.1f} s, mean of {a.rounds})")
        print(f"ray backend, {a.workers} CPUs:      {on_ray['frames_per_s']:.1f} frames/s "
              f"({on_ray['frames']} frames in {on_ray['wall_s']:.1f} s, mean of {a.rounds}; "
              f"cluster start {ray_start:.1f} s apart)")
        print(f"ray / process = {ratio:.3f} (goal >= {GOAL_RATIO}: "
              f"{'PASS' if res['pass'] else 'FAIL'}); same episodes: {same}; load average "
              f"{load0[0]:.2f} at the start")
    return 0


if __name__ == "__main__":
    sys.exit(main())
