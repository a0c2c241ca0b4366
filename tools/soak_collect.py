"""Memory soak of `bevkit collect` (issue 9): does a long collection hold its memory?

    python tools/soak_collect.py --minutes M [--workers W] [--out DIR] [--backend ray]
                                 [--every 5] [--warmup S] [--json]

Runs `bevkit collect` (cpu preset, Town01-Town06, 60 s episodes) as a child process for M
minutes (into a temporary dataset unless --out; up to about 2 GB of disk per worker per 10
minutes), prints the resident memory (RSS) of the collector and of every process under it (its
workers; for --backend ray the local cluster's processes too) every --every seconds, then stops
it with SIGINT (the collector drops its open shards, so --out stays a resumable dataset).

Summary: RSS after warm-up (the median over the tenth of the run that follows the first
min(2 minutes, 20 % of the run)) against RSS at the end (the median over the last tenth), the
growth in %, PASS when it is within GOAL_PCT. Medians, because a worker's RSS swings by up to
about 1 GB within an episode, while a leak lifts the level it returns to; the peak is reported
too.
RSS comes from psutil when it is installed, else /proc/PID/status (VmRSS).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOAL_PCT = 5.0          # the most RSS may grow from after warm-up to the end
WARMUP_S, WARMUP_SHARE = 120.0, 0.2
WINDOW_SHARE = 0.1      # each figure is the median of the samples over this share of the run


def _proc_rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def _proc_children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    return kids


def rss_mb(pid: int) -> tuple[float, list[float]]:
    """(RSS of `pid`, RSS of each process below it), in MB."""
    try:
        import psutil
        p = psutil.Process(pid)
        below = []
        for c in p.children(recursive=True):
            try:
                below.append(c.memory_info().rss / 2 ** 20)
            except psutil.Error:
                pass
        return p.memory_info().rss / 2 ** 20, below
    except ImportError:
        pass
    except Exception:   # noqa: BLE001 - the collector has just exited
        return 0.0, []
    kids, below, todo = _proc_children(), [], list(_proc_children().get(pid, []))
    while todo:
        c = todo.pop()
        below.append(_proc_rss_mb(c))
        todo += kids.get(c, [])
    return _proc_rss_mb(pid), below


def summarise(samples: list[dict], seconds: float, warmup_s: float | None = None) -> dict:
    warm_end = min(WARMUP_S, WARMUP_SHARE * seconds) if warmup_s is None else warmup_s
    span = WINDOW_SHARE * seconds
    warm = [s for s in samples if warm_end <= s["t"] <= warm_end + span]
    end = [s for s in samples if s["t"] >= samples[-1]["t"] - span] if samples else []
    if not warm or not end:
        raise SystemExit("soak: too few samples; run longer or sample more often (--every)")

    def median(xs, key):
        return statistics.median(x[key] for x in xs)
    w, e = median(warm, "total_mb"), median(end, "total_mb")
    growth = 100.0 * (e - w) / w
    return {"seconds": round(samples[-1]["t"], 1), "samples": len(samples),
            "warmup_s": warm_end, "window_s": span,
            "rss_after_warmup_mb": round(w, 1), "rss_end_mb": round(e, 1),
            "driver_after_warmup_mb": round(median(warm, "driver_mb"), 1),
            "driver_end_mb": round(median(end, "driver_mb"), 1),
            "peak_mb": max(s["total_mb"] for s in samples),
            "growth_pct": round(growth, 2), "goal_pct": GOAL_PCT,
            "result": "PASS" if growth <= GOAL_PCT else "FAIL"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", help="dataset folder (default: a temporary one, deleted after)")
    ap.add_argument("--backend", default="process", choices=["process", "ray"])
    ap.add_argument("--preset", default="cpu", choices=["paper", "cpu", "tiny"])
    ap.add_argument("--every", type=float, default=5.0, help="seconds between samples")
    ap.add_argument("--warmup", type=float, help="warm-up seconds (default: min(120 s, 20 %% "
                    "of the run))")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    a = ap.parse_args(argv)
    seconds = a.minutes * 60.0
    tmp = None if a.out else tempfile.mkdtemp(prefix="soak_collect_")
    out = Path(a.out) if a.out else Path(tmp) / "dataset"
    # more episodes than the run can reach: the clock, not the count, ends it
    cmd = [sys.executable, "-m", "bevkit.cli", "collect", "--out", str(out), "--episodes",
           "100000", "--towns", "Town01-Town06", "--workers", str(a.workers), "--seed", "0",
           "--preset", a.preset, "--backend", a.backend, "--quiet"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    log = sys.stderr if a.json else sys.stdout
    load0 = os.getloadavg()[0]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
    samples: list[dict] = []
    t0 = time.monotonic()
    try:
        while (t := time.monotonic() - t0) < seconds:
            if proc.poll() is not None:
                raise SystemExit(f"soak: the collector exited early (code {proc.returncode})")
            driver, below = rss_mb(proc.pid)
            s = {"t": round(t, 1), "driver_mb": round(driver, 1),
                 "below_mb": [round(x, 1) for x in below],
                 "total_mb": round(driver + sum(below), 1)}
            samples.append(s)
            print(f"t {t:7.1f} s   driver {driver:7.1f} MB   {len(below)} below: "
                  + " ".join(f"{x:.0f}" for x in below) + f" MB   total {s['total_mb']:.1f} MB",
                  file=log, flush=True)
            time.sleep(max(0.0, min(a.every, seconds - (time.monotonic() - t0))))
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)     # the collector stops cleanly
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    res = {"minutes": a.minutes, "workers": a.workers, "backend": a.backend,
           "preset": a.preset, "load_average_start": round(load0, 2),
           **summarise(samples, seconds, a.warmup)}
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"RSS after warm-up {res['rss_after_warmup_mb']:.1f} MB, at the end "
              f"{res['rss_end_mb']:.1f} MB: {res['growth_pct']:+.2f} % (goal <= {GOAL_PCT} %) "
              f"{res['result']}")
    return 0 if res["result"] == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
