"""DistributedDataParallel under torchrun (issue 9): the sharded sampler, gradient averaging,
rank 0's files, and the single-process tools reading them.

One 2-process gloo run of the route trainer (tiny preset, a 40-frame train split) under
``python -m torch.distributed.run --standalone``, driven by a small worker script that records
the frames each rank trains on; the same run in one process with the global batch is the
reference. The route model's BatchNorm layers are kept in eval mode in both (frozen running
statistics; their weights still train): with batch statistics, two half batches normalise
differently from one whole batch and the exact comparison of the weights would not hold.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from bevkit import BevkitError
from bevkit.cli import main
from bevkit.data.dataset import BevDataset, RowGroupShuffleSampler
from bevkit.train.supervised import _EpochSampler

STEPS, PER_RANK, WORLD = 10, 2, 2          # 10 global batches of 4 = the 40-frame train split

WORKER = textwrap.dedent('''
    """Recorded route training; argv: DATA OUT RECORD BATCH (run under torchrun or alone).
    OUT: one step, then resumed to the end; OUT-whole: the same run uninterrupted."""
    import json, os, shutil, sys
    import torch
    from bevkit.train import route
    from bevkit.train.supervised import train

    class Recorded(route.RouteTask):
        def __init__(self, *args):
            super().__init__(*args)
            self.seen = []

        def forward(self, model, batch):
            for m in model.modules():          # frozen BatchNorm statistics (the docstring)
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.eval()
            if model.training:
                self.seen.append([[int(e), int(f)] for e, f in
                                  zip(batch["episode_id"], batch["frame"])])
            return super().forward(model, batch)

    data, out, record, batch = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    torch.set_num_threads(1)
    plain, cfg = route.task_and_config("tiny", max_steps=STEPS, val_every=5, val_frames=4,
                                       batch_size=batch, augment=False, threads=1)
    task = Recorded("tiny", plain.options)
    first = train(task, cfg, data, out, progress=False, stop_after=1)
    rank = int(os.environ.get("RANK", "0"))
    if rank == 0:
        shutil.copy(os.path.join(out, "last.pt"), os.path.join(record, "step1.pt"))
    second = train(task, cfg, data, out, progress=False)        # resumes at step 1
    train(Recorded("tiny", plain.options), cfg, data, out + "-whole", progress=False)
    with open(os.path.join(record, f"rank{rank}.json"), "w") as fh:
        json.dump({"seen": task.seen, "first": first, "second": second}, fh)
''').replace("STEPS", str(STEPS))


def _env():
    env = {k: v for k, v in os.environ.items()
           if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    return {**env, "OMP_NUM_THREADS": "1"}


# gloo's known abort at process exit (docs/ddp.md): a rank that has finished its work dies in
# std::terminate while the process group's threads are torn down
GLOO_EXIT_ABORT = "terminate called without an active exception"


def _cmd(*argv, timeout=180, retry_exit_abort=None):
    """Run argv in its own session; on a timeout kill the whole session (torchrun's workers
    included) and fail. ``retry_exit_abort``: a callable that clears the run's outputs; when
    the run fails with gloo's exit abort it is called and the run made once more."""
    p = subprocess.Popen([str(a) for a in argv], env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        pytest.fail(f"{' '.join(map(str, argv))} took over {timeout} s:\n{err[-3000:]}")
    if p.returncode != 0 and retry_exit_abort is not None and GLOO_EXIT_ABORT in out + err:
        retry_exit_abort()
        return _cmd(*argv, timeout=timeout)
    if p.returncode != 0:
        pytest.fail(f"{' '.join(map(str, argv))} exited {p.returncode}:\n{out[-3000:]}\n"
                    f"{err[-3000:]}")
    return out


@pytest.fixture(scope="module")
def data(two_town_tiny_dataset):
    return two_town_tiny_dataset


@pytest.fixture(scope="module")
def runs(data, tmp_path_factory):
    """The recorded run with 2 processes (batch 2 each) and in 1 process (batch 4)."""
    base = tmp_path_factory.mktemp("ddp-runs")
    worker = base / "worker.py"
    worker.write_text(WORKER)
    out = {}
    for name, launch, batch in (
            ("ddp", [sys.executable, "-m", "torch.distributed.run", "--standalone",
                     "--nproc_per_node", WORLD], PER_RANK),
            ("single", [sys.executable], PER_RANK * WORLD)):
        rec = base / f"{name}-record"
        rec.mkdir()

        def clear(name=name, rec=rec):
            for d in (base / name, base / f"{name}-whole", rec):
                shutil.rmtree(d, ignore_errors=True)
            rec.mkdir()
        _cmd(*launch, worker, data, base / name, rec, batch, retry_exit_abort=clear)
        out[name] = (base / name, rec)
    return out


# -------------------------------------------------------------------------------------------------
# the sampler
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("batch, world", [(2, 2), (3, 2), (2, 3)])
def test_ranks_take_disjoint_slices_of_the_single_process_order(data, batch, world):
    ds = BevDataset(data, "train", preset="tiny", fields=("targets",))
    base = RowGroupShuffleSampler(ds, seed=0, window=32)
    g = batch * world
    orders = []
    for epoch in (0, 1):
        one = list(_EpochSampler(base, epoch))
        ranks = [list(_EpochSampler(base, epoch, 0, batch, r, world)) for r in range(world)]
        kept = len(one) // g * g                   # the last partial global batch is dropped
        assert len(one) - kept < g
        for r, got in enumerate(ranks):
            # rank r's k-th batch is the r-th slice of the k-th global batch
            assert got == [one[a + r * batch + j] for a in range(0, kept, g)
                           for j in range(batch)]
            assert len(got) == len(_EpochSampler(base, epoch, 0, batch, r, world))
            # a resume after two global batches goes on where the rank was
            assert list(_EpochSampler(base, epoch, 2 * g, batch, r, world)) == got[2 * batch:]
            assert got == list(_EpochSampler(base, epoch, 0, batch, r, world))   # same seed
        flat = [i for got in ranks for i in got]
        assert len(flat) == len(set(flat)) == kept and set(flat) == set(one[:kept])
        orders.append(ranks[0])
    assert orders[0] != orders[1]                  # a new order each epoch


# -------------------------------------------------------------------------------------------------
# a 2-process run against the same run in one process
# -------------------------------------------------------------------------------------------------
def test_two_ranks_see_the_train_split_once_per_epoch_in_disjoint_halves(data, runs):
    import pyarrow.parquet as pq
    ep = pq.read_table(data / "episodes.parquet").to_pydict()
    split = dict(zip(ep["episode_id"], ep["split"]))
    n_train = sum(f for f, s in zip(ep["frames"], ep["split"]) if s == "train")
    ddp = [json.loads((runs["ddp"][1] / f"rank{r}.json").read_text()) for r in range(WORLD)]
    one = json.loads((runs["single"][1] / "rank0.json").read_text())
    assert all(len(d["seen"]) == len(one["seen"]) == STEPS for d in ddp)
    for k in range(STEPS):
        # the ranks' batches side by side are the single process's batch of the global size
        assert ddp[0]["seen"][k] + ddp[1]["seen"][k] == one["seen"][k]
    frames = [tuple(f) for d in ddp for step in d["seen"] for f in step]
    assert len(frames) == len(set(frames)) == n_train        # one epoch: each frame once
    assert {split[e] for e, _ in frames} == {"train"}
    # every rank returns rank 0's summary; a step is a global batch
    assert ddp[0]["second"] == ddp[1]["second"]
    assert ddp[0]["second"]["processes"] == 2 and ddp[0]["second"]["epochs"] == 1.0
    assert ddp[0]["second"]["best_step"] > 0


def test_ddp_gradients_are_the_average_over_the_global_batch(runs):
    """Adam on the averaged gradient of two half batches = Adam on the whole batch."""
    a = torch.load(runs["ddp"][1] / "step1.pt", weights_only=True)["model"]
    b = torch.load(runs["single"][1] / "step1.pt", weights_only=True)["model"]
    from bevkit.train import route
    torch.manual_seed(0)                                # the loop's seed before build_model
    init = route.RouteTask("tiny", {}).build_model().state_dict()
    assert a.keys() == b.keys() == init.keys()          # no 'module.' prefix
    moved = 0
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
        moved += int(not torch.equal(a[k], init[k]))
    assert moved > len(a) // 2                          # the step did change the weights
    a = torch.load(runs["ddp"][0] / "last.pt", weights_only=True)
    b = torch.load(runs["single"][0] / "last.pt", weights_only=True)
    assert a["state"]["step"] == b["state"]["step"] == STEPS
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-4, atol=1e-5, msg=k)


def test_a_resumed_ddp_run_ends_with_the_weights_of_an_uninterrupted_one(runs):
    a = torch.load(runs["ddp"][0] / "last.pt", weights_only=True)
    b = torch.load(runs["ddp"][0].with_name("ddp-whole") / "last.pt", weights_only=True)
    assert a["state"]["resumes"] == 1 and b["state"]["resumes"] == 0
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_rank0_files_load_in_the_single_process_tools(data, runs, tmp_path, capsys):
    out = runs["ddp"][0]
    for name in ("train.json", "best.pt", "best.json", "last.pt", "curve.csv", "curve.png"):
        assert (out / name).is_file(), name
    assert not list(out.glob("*.tmp"))
    run = json.loads((out / "train.json").read_text())
    assert run["batch"] == {"per_process": PER_RANK, "processes": WORLD,
                            "global": PER_RANK * WORLD}
    assert run["train"]["batch_size"] == PER_RANK
    curve = (out / "curve.csv").read_text().splitlines()
    assert len(curve) == 1 + STEPS                      # one row per global step
    capsys.readouterr()
    assert main(["eval", "route", "--ckpt", str(out), "--data", str(data), "--json",
                 "--threads", "1", "--examples", "0", "--out", str(tmp_path / "ev")]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 40
    # resuming it in one process is refused, and nothing in the folder changes
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    from bevkit.train import route
    from bevkit.train.supervised import train
    task, cfg = route.task_and_config("tiny", max_steps=STEPS + 2, batch_size=PER_RANK,
                                      augment=False, threads=1)
    with pytest.raises(BevkitError, match=r"trained by 2 process\(es\), not 1; resume it "
                                          r"under torchrun with 2 processes"):
        train(task, cfg, data, out, progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_cli_train_runs_under_torchrun(data, tmp_path):
    """`torchrun -m bevkit.cli train ...`, the documented command, at 2 gloo processes."""
    out = tmp_path / "route"
    stdout = _cmd(sys.executable, "-m", "torch.distributed.run", "--standalone",
                  "--nproc_per_node", 2, "-m", "bevkit.cli", "train", "route", "--data", data,
                  "--preset", "tiny", "--steps", 3, "--threads", 1, "--quiet", "--out", out,
                  retry_exit_abort=lambda: shutil.rmtree(out, ignore_errors=True))
    lines = [json.loads(x) for x in stdout.splitlines() if x.startswith("{")]
    assert len(lines) == 1 and lines[0]["step"] == 3 and lines[0]["processes"] == 2
    assert json.loads((out / "train.json").read_text())["batch"]["global"] == 8
