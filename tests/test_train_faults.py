"""Training faults (issue 9): a run killed with SIGKILL and resumed ends with the weights of an
uninterrupted run, bit for bit; truncated and corrupted checkpoints are refused on resume and
on evaluation with one line that names the file, and nothing in the run folder changes.

The kill test uses the SimpleBEV trainer, whose resume is exact. The route and red-light
trainers keep a frame-level shuffle buffer in their augmentation that is not part of
``last.pt`` (at the cpu preset it holds 4096 frames, 100-160 MB, rewritten at every
validation): a resumed run refills it and continues on other frames, so it is reproducible but
not bit-identical to an uninterrupted one. Without the buffer the route trainer resumes
exactly too (the last test), so the buffer is the only such state.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from bevkit.cli import main
from bevkit.train import simplebev as SB
from bevkit.train.supervised import train

STEPS = 30            # tiny SimpleBEV validates (and writes last.pt) every 10 steps


@pytest.fixture(scope="module")
def data(two_town_tiny_dataset):
    return two_town_tiny_dataset


@pytest.fixture(scope="module")
def whole(data, tmp_path_factory):
    """The uninterrupted run, in this process (what `bevkit train` below builds, too)."""
    out = tmp_path_factory.mktemp("whole") / "sb"
    task, cfg = SB.task_and_config("tiny", classes=["road", "lane"], max_steps=STEPS,
                                   threads=1)
    train(task, cfg, data, out, progress=False)
    return out


def _train_cmd(data, out):
    return [sys.executable, "-m", "bevkit.cli", "train", "simplebev", "--data", str(data),
            "--out", str(out), "--preset", "tiny", "--classes", "road,lane", "--steps",
            str(STEPS), "--threads", "1", "--quiet"]


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _weights(folder):
    return torch.load(folder / "last.pt", weights_only=True)


def test_sigkill_after_the_first_checkpoint_then_resume_gives_the_same_weights(data, whole,
                                                                                tmp_path):
    out = tmp_path / "sb"
    p = subprocess.Popen(_train_cmd(data, out), env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while not (out / "last.pt").exists():
            assert p.poll() is None, p.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "no last.pt after 180 s"
            time.sleep(0.02)
        p.send_signal(signal.SIGKILL)
        assert p.wait(timeout=30) == -signal.SIGKILL
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stderr.close()
    killed_at = _weights(out)["state"]["step"]
    assert 0 < killed_at < STEPS                       # killed mid-run, not after the end
    r = subprocess.run(_train_cmd(data, out), env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = _weights(whole), _weights(out)
    assert b["state"]["step"] == STEPS and b["state"]["resumes"] == 1
    assert [c["step"] for c in b["state"]["curve"]] == list(range(1, STEPS + 1))
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    best_a = torch.load(whole / "best.pt", weights_only=True)
    best_b = torch.load(out / "best.pt", weights_only=True)
    assert all(torch.equal(best_a[k], best_b[k]) for k in best_a)


def _damage(path, how):
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[:len(data) // 2])
    else:                                              # 16 bytes flipped inside the tensors
        mid = len(data) // 2
        path.write_bytes(data[:mid] + bytes(b ^ 0xFF for b in data[mid:mid + 16])
                         + data[mid + 16:])


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _copy(src, dst):
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


@pytest.mark.parametrize("how", ["truncated", "corrupted"])
def test_a_damaged_last_pt_is_refused_on_resume_and_nothing_changes(data, whole, tmp_path,
                                                                    capsys, how):
    out = _copy(whole, tmp_path / "run")
    _damage(out / "last.pt", how)
    before = _snapshot(out)
    capsys.readouterr()
    argv = _train_cmd(data, out)[3:]
    argv[argv.index("--steps") + 1] = str(STEPS + 10)  # there is something left to resume
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    assert err.startswith(f"bevkit: error: {out / 'last.pt'}: truncated or corrupt checkpoint")
    assert "delete it to start the run over" in err
    assert _snapshot(out) == before


@pytest.mark.parametrize("how", ["truncated", "corrupted"])
def test_a_damaged_best_pt_is_refused_by_eval_and_nothing_changes(data, whole, tmp_path,
                                                                  capsys, how):
    out = _copy(whole, tmp_path / "run")
    _damage(out / "best.pt", how)
    before = _snapshot(out)
    capsys.readouterr()
    assert main(["eval", "iou", "--ckpt", str(out), "--data", str(data), "--threads", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    assert err.startswith(f"bevkit: error: {out / 'best.pt'}: truncated or corrupt checkpoint")
    assert "retrain the run or restore the file" in err
    assert _snapshot(out) == before                    # and no iou_val.* was written


def test_route_resume_is_exact_without_its_shuffle_buffer(data, tmp_path):
    from bevkit.train import route

    def run(out, **kw):
        task, cfg = route.task_and_config("tiny", shuffle_buffer=0, max_steps=12, threads=1)
        return train(task, cfg, data, out, progress=False, **kw)

    run(tmp_path / "whole")
    assert run(tmp_path / "part", stop_after=7)["step"] == 7
    run(tmp_path / "part")
    a, b = _weights(tmp_path / "whole")["model"], _weights(tmp_path / "part")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_second_trainer_on_a_run_folder_in_use_is_refused_and_nothing_changes(data, whole,
                                                                                 tmp_path,
                                                                                 capsys):
    import fcntl
    out = _copy(whole, tmp_path / "run")
    before = _snapshot(out)
    fd = os.open(out, os.O_RDONLY)          # another process is training this folder
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        argv = _train_cmd(data, out)[3:]
        argv[argv.index("--steps") + 1] = str(STEPS + 10)
        capsys.readouterr()
        assert main(argv) == 2
        assert "is being trained by another process" in capsys.readouterr().err
        assert _snapshot(out) == before
    finally:
        os.close(fd)
