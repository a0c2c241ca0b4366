"""``keep="last"`` (`bevkit train ... --keep last`): best.pt holds the final weights of a finished
run, best.json says so, a resume without ``--keep`` keeps the run's choice and another choice is
refused with nothing in the folder changed."""

from __future__ import annotations

import json

import pytest
import torch

from bevkit.cli import main
from bevkit.train import simplebev as SB
from bevkit.train.supervised import train

STEPS = 30            # tiny SimpleBEV validates every 10 steps


def _argv(data, out, *extra):
    return ["train", "simplebev", "--data", str(data), "--out", str(out), "--preset", "tiny",
            "--classes", "road,lane", "--steps", str(STEPS), "--threads", "1", "--quiet",
            *extra]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_keep_last_keeps_the_final_weights_and_a_resume_keeps_the_choice(
        two_town_tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    task, cfg = SB.task_and_config("tiny", classes=["road", "lane"], max_steps=STEPS,
                                   threads=1, keep="last")
    assert train(task, cfg, two_town_tiny_dataset, out, progress=False,
                 stop_after=15)["kept_step"] == 10
    assert json.loads((out / "best.json").read_text())["step"] == 10
    assert main(_argv(two_town_tiny_dataset, out)) == 0          # resumed without --keep
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["keep"] == "last" and summary["kept_step"] == STEPS
    rec = json.loads((out / "best.json").read_text())
    assert rec["keep"] == "last" and rec["step"] == STEPS
    last = torch.load(out / "last.pt", weights_only=True)["model"]
    assert _same(torch.load(out / "best.pt", weights_only=True), last)
    # the best validation is still recorded as such, apart from the kept weights
    vals = {v["step"]: v[task.metric]
            for v in torch.load(out / "last.pt", weights_only=True)["state"]["vals"]}
    assert summary["best"] == pytest.approx(max(vals.values()))
    assert summary["best_step"] == max(vals, key=vals.get)


def test_keep_best_keeps_the_best_validation_and_another_choice_on_resume_is_refused(
        two_town_tiny_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(_argv(two_town_tiny_dataset, out)) == 0          # keep defaults to best
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    state = torch.load(out / "last.pt", weights_only=True)["state"]
    rec = json.loads((out / "best.json").read_text())
    assert rec["keep"] == "best" and rec["step"] == state["best_step"] == summary["kept_step"]
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    argv = _argv(two_town_tiny_dataset, out, "--keep", "last")
    argv[argv.index("--steps") + 1] = str(STEPS + 10)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "keeps its best weights, not its last" in err and "--keep best" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
