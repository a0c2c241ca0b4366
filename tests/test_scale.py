"""Scale out and hold up (issue 9): the Ray backend of collect and eval drive, and collection
under faults (a killed worker, a full disk). docs/scale.md."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from bevkit.data import collect as collect_mod
from bevkit.data.collect import CollectConfig, collect
from bevkit.data.noiser import NoiseConfig
from bevkit.data.tools import validate

ROOT = Path(__file__).resolve().parents[1]
TOWNS = ["Town01", "Town02"]
EPISODES = 4
RUN_SPECIFIC = ("created", "updated")     # meta.json fields that are timestamps


def quiet(_):
    pass


def config(**kw) -> CollectConfig:
    base = dict(towns=TOWNS, episodes=EPISODES, episode_s=3.0, seed=7, preset="tiny",
                noise=NoiseConfig(lateral_share=1.0, longitudinal_share=0.5))
    base.update(kw)
    return CollectConfig(**base)


def cli_args(out, shard_mb=256.0, workers=1, *extra) -> list[str]:
    return ["collect", "--out", str(out), "--episodes", str(EPISODES), "--seconds", "3",
            "--towns", ",".join(TOWNS), "--seed", "7", "--preset", "tiny", "--noise-lateral",
            "1.0", "--noise-longitudinal", "0.5", "--shard-mb", str(shard_mb), "--quiet",
            "--workers", str(workers), *extra]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The process backend with one worker."""
    root = tmp_path_factory.mktemp("scale") / "process"
    collect(root, config(), workers=1, progress=False, log=quiet)
    return root


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance for every Ray test (start-up costs seconds); bevkit uses an
    initialised Ray as it is."""
    ray = pytest.importorskip("ray")
    import logging
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.ERROR)
    yield ray
    ray.shutdown()


def _meta(root) -> dict:
    m = json.loads((Path(root) / "meta.json").read_text())
    for k in RUN_SPECIFIC:
        m.pop(k)
    return m


def _episodes(root) -> list[dict]:
    return pq.read_table(Path(root) / "episodes.parquet").to_pylist()


def _rows(root, episode: int) -> list[dict]:
    """The decoded frame rows of one episode, wherever its shard put them."""
    e = [e for e in _episodes(root) if e["episode_id"] == episode][0]
    return pq.read_table(Path(root) / e["shard"]).slice(e["row_start"], e["row_count"]) \
        .to_pylist()


def _without_shard_fields(e: dict) -> dict:
    return {k: v for k, v in e.items() if k not in ("shard", "row_start", "row_count")}


def assert_same_episodes(a, b):
    """Every episode once in each, with the same row in episodes.parquet (bar where its shard
    put it) and the same decoded frames."""
    ea, eb = _episodes(a), _episodes(b)
    assert [e["episode_id"] for e in eb] == [e["episode_id"] for e in ea] == list(range(EPISODES))
    assert [_without_shard_fields(e) for e in ea] == [_without_shard_fields(e) for e in eb]
    for i in range(EPISODES):
        assert _rows(a, i) == _rows(b, i), f"episode {i}"


def assert_identical(a, b):
    """Byte-identical datasets: meta.json equal but for its timestamps (it lists every shard's
    sha256), episodes.parquet equal, and the decoded rows of every episode equal."""
    assert _meta(a) == _meta(b)
    assert pq.read_table(Path(a) / "episodes.parquet").equals(
        pq.read_table(Path(b) / "episodes.parquet"))
    assert_same_episodes(a, b)


def _pids(title: bytes) -> list[int]:
    """Processes whose command line starts with `title` (Ray names a busy worker
    ray::FUNCTION)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if Path(f"/proc/{d}/cmdline").read_bytes().startswith(title):
                    out.append(int(d))
            except OSError:
                pass
    return out


# ---------------------------------------------------------------------------------------------
# the Ray backend

def test_ray_collect_equals_the_process_backend(ray_local, reference, tmp_path):
    out = tmp_path / "ray"
    meta = collect(out, config(), workers=2, backend="ray", progress=False, log=quiet)
    assert meta["counts"]["complete"]
    assert validate(out)["ok"], validate(out)["problems"]
    # the driver writes in episode order, as one process does: the same shard files
    assert_identical(reference, out)


def test_ray_worker_killed_mid_episode_is_retried_without_duplicates(ray_local, reference,
                                                                     tmp_path):
    killed, stop = [], threading.Event()

    def kill_the_first_busy_worker():
        while not stop.is_set() and not killed:
            for pid in _pids(b"ray::_record_task"):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.005)

    t = threading.Thread(target=kill_the_first_busy_worker, daemon=True)
    t.start()
    out = tmp_path / "ray-killed"
    try:
        collect(out, config(), workers=2, backend="ray", progress=False, log=quiet)
    finally:
        stop.set()
        t.join()
    assert killed
    assert validate(out)["ok"], validate(out)["problems"]
    assert_identical(reference, out)


def test_ray_eval_drive_equals_one_process(ray_local, capsys):
    from bevkit.cli import main
    from bevkit.eval.drive import evaluate
    one = evaluate("roach-cpu-s0", "endless-tiny", workers=1, limit=2, progress=False)
    assert main(["eval", "drive", "--agent", "roach-cpu-s0", "--suite", "endless-tiny",
                 "--limit", "2", "--workers", "2", "--backend", "ray", "--json"]) == 0
    on_ray = json.loads(capsys.readouterr().out)
    timings = ("wall_s", "policy_ms_per_step", "perception_ms")

    def scores(res):
        return [{k: v for k, v in e.items() if k not in timings} for e in res["episodes"]]
    assert scores(on_ray) == scores(one)
    assert on_ray["mean"]["DS"] == one["mean"]["DS"] and on_ray["backend"] == "ray"
    assert on_ray["suite_hash"] == one["suite_hash"]


def test_ray_missing_or_misused_is_one_line(monkeypatch, tmp_path, capsys):
    from bevkit.cli import main
    monkeypatch.setitem(sys.modules, "ray", None)     # `import ray` raises ImportError
    assert main(cli_args(tmp_path / "x", 256.0, 1, "--backend", "ray")) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        "bevkit: error: --backend ray needs Ray: pip install 'bevkit[distributed]'"
    assert main(cli_args(tmp_path / "y", 256.0, 1, "--address", "auto")) == 2
    assert "needs --backend ray" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# faults

class _DiskFillsAfter:
    """A ShardWriter whose disk is full once `episodes` episodes are written: the next write
    opens its shard file (a half-written shard) and fails with ENOSPC."""

    def __init__(self, episodes: int):
        self.left = episodes

    def patch(self, monkeypatch):
        base = collect_mod.ShardWriter
        budget = self

        class Full(base):
            def write_episode(self, table, record):
                if budget.left == 0:
                    if self._w is None:
                        self._open()
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                budget.left -= 1
                return super().write_episode(table, record)
        monkeypatch.setattr(collect_mod, "ShardWriter", Full)


@pytest.mark.parametrize("backend", ["process", "ray"])
def test_full_disk_stops_cleanly_and_resume_completes(backend, request, reference, tmp_path,
                                                      monkeypatch, capsys):
    """The collector stops with one line (exit 2, no traceback); the shards closed before stay
    valid and listed, the half-written one is dropped; the same command resumes."""
    from bevkit.cli import main
    extra = ["--backend", "ray"] if backend == "ray" else []
    if backend == "ray":
        request.getfixturevalue("ray_local")
    out = tmp_path / "full"
    # tiny shards: one closed shard per episode, the third write hits the full disk
    args = cli_args(out, 0.01, 2 if backend == "ray" else 1, *extra)
    full = _DiskFillsAfter(2)
    full.patch(monkeypatch)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("bevkit: error: ") and "disk is full" in last \
        and "2 of 4 episodes" in last and "run the same command again" in last
    assert not list(out.rglob("*.tmp"))
    res = validate(out)
    assert len(res["problems"]) == 1 and "incomplete, 2 of 4 episodes missing" in \
        res["problems"][0], res["problems"]
    assert [e["episode_id"] for e in _episodes(out)] == [0, 1]
    monkeypatch.undo()
    assert main(args + ["--resume"]) == 0
    assert validate(out)["ok"], validate(out)["problems"]
    assert_same_episodes(reference, out)


def _worker_pids(parent: int) -> list[int]:
    """The collection worker processes (multiprocessing spawn children) of `parent`."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = Path(f"/proc/{d}/cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == parent and b"spawn_main" in cmd:
            out.append(int(d))
    return out


def test_process_worker_sigkilled_then_resume(reference, tmp_path, capsys):
    """A worker SIGKILLed mid-run stops the collection with one line; --resume then yields a
    dataset that validates, with every episode exactly once, equal to the reference."""
    from bevkit.cli import main
    out = tmp_path / "killed"
    args = cli_args(out, 0.01, 2)
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "bevkit.cli", *args], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    killed = None
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and killed is None:
        try:
            shards = json.loads((out / "meta.json").read_text())["shards"]
        except (OSError, ValueError, KeyError):
            shards = []
        workers = _worker_pids(proc.pid) if shards else []
        if workers:             # one shard closed, the workers busy with the next episodes
            killed = workers[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.02)
    assert proc.wait(timeout=60) == 2
    err = proc.stderr.read().decode()
    assert killed is not None, err[-2000:]
    assert "Traceback" not in err
    assert "bevkit: error: a collection worker died (killed by SIGKILL)" in err
    assert not list(out.rglob("*.tmp"))
    assert main(args[:-2] + ["--workers", "1", "--resume"]) == 0
    capsys.readouterr()
    assert validate(out)["ok"], validate(out)["problems"]
    assert_same_episodes(reference, out)
