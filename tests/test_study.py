"""The study plan (`bevkit study`, tools/reproduce.sh, the quickstart): steps and resumption."""

from __future__ import annotations

import dataclasses
import json

import pytest

from bevkit import BevkitError
from bevkit.study import AGENT_EXPERIMENTS, PRESETS, StudyConfig, plan, run


def test_cpu_plan_has_every_thesis_experiment():
    steps = {s.name: s for s in plan(PRESETS["cpu"])}
    for name in ("collect", "train-simplebev-4c", "train-simplebev-2c", "train-route",
                 "train-redlight", "report"):
        assert name in steps
    for s in (0, 1, 2):
        assert steps[f"train-roach-cpu-s{s}"].argv[-2:] == ["--minutes", "60.0"]
        assert f"drive-pred_road_lane-roach-cpu-s{s}" in steps
        assert steps[f"drive-pred_route_frozen-roach-cpu-s{s}"].argv[:8] == [
            "eval", "drive", "--agent", f"runs/study-cpu/roach-cpu-s{s}/agent-best", "--suite",
            "endless-cpu", "--obs", "pred_route"]
    for exp in AGENT_EXPERIMENTS:
        assert any(n.startswith(f"drive-{exp}-") for n in steps), exp
    # the fine-tuned light agents start from the ground-truth-channel agents of their seed
    for s in (0, 1, 2):
        ft = steps[f"train-pred-tl-binary-finetuned-cpu-s{s}"].argv
        assert ft[ft.index("--obs") + 1] == "pred_tl_binary"
        assert ft[ft.index("--init") + 1] == f"runs/study-cpu/gt-tl-binary-cpu-s{s}/agent-best"
        # the predicted-channel agents train as many PPO steps as the ground-truth-channel ones
        pt = steps[f"train-pred-tl-binary-cpu-s{s}"].argv
        assert pt[-4:] == ["--steps-like", f"runs/study-cpu/gt-tl-binary-cpu-s{s}",
                           "--minutes", "0"]
        names = list(steps)
        assert names.index(f"train-gt-tl-binary-cpu-s{s}") < names.index(
            f"train-pred-tl-binary-finetuned-cpu-s{s}")
    with pytest.raises(BevkitError, match="pred_tl_binary_finetuned fine-tunes the "
                                          "gt_tl_binary agents: list gt_tl_binary before it"):
        StudyConfig(experiments=("pred_tl_binary_finetuned", "gt_tl_binary"))
    with pytest.raises(BevkitError, match="pred_tl_binary trains as many steps as the "
                                          "gt_tl_binary agents: list gt_tl_binary before it"):
        StudyConfig(experiments=("pred_tl_binary", "gt_tl_binary"))
    # every closed-loop row drives the policy a run ships: its held-out selection's agent-best/
    assert all(s.argv[s.argv.index("--agent") + 1].endswith("/agent-best")
               for n, s in steps.items() if n.startswith("drive-"))
    # the predicted-route agent: one seed, twice the budget (Table 4.5)
    pr = [s for n, s in steps.items() if n.startswith("train-pred-route")]
    assert len(pr) == 1 and pr[0].argv[-2:] == ["--minutes", "120.0"]
    # the report's simulator figures come before the report
    names = list(steps)
    assert names.index("figure-cameras") < names.index("figure-strip") < names.index("report")
    assert steps["figure-strip"].argv[:4] == ["eval", "strip", "--agent",
                                              "runs/study-cpu/roach-cpu-s0/agent-best"]
    # closed-loop results land where `bevkit report` looks for them
    assert steps["drive-privileged-roach-cpu-s0"].stdout == "reports/cpu/drive/privileged/" \
                                                            "roach-cpu-s0.json"


def test_shortened_tiny_study_runs_reports_and_skips_finished_steps(tmp_path):
    cfg = dataclasses.replace(PRESETS["tiny"], data=str(tmp_path / "data"),
                              runs=str(tmp_path / "runs"), out=str(tmp_path / "out"),
                              episodes=6, episode_s=4.0)
    only = ["collect", "dataset-info", "train-simplebev-2c", "eval-simplebev-2c", "report"]
    logs = []
    first = run(cfg, only=only, log=logs.append)
    assert [r["step"] for r in first] == only and not any(r.get("skipped") for r in first)
    report = (tmp_path / "out" / "README.md").read_text()
    assert "Table 4.2: SimpleBEV, 2 classes" in report and "| road | 0.924 |" in report
    info = json.loads((tmp_path / "out" / "dataset.json").read_text())
    assert info["episodes"] == 6
    again = run(cfg, only=only, log=logs.append)
    assert all(r.get("skipped") for r in again)
    assert any("step times" in line for line in logs)


def test_study_config_defaults_follow_the_preset():
    c = StudyConfig(preset="tiny")
    assert (c.data, c.runs, c.out) == ("datasets/tiny", "runs/study-tiny", "reports/tiny")


def test_tiny_plan_drives_the_last_policy_and_budgets_by_the_presets_steps():
    """The tiny PPO preset keeps no held-out selection, so its runs ship agent/; with no time
    budget the predicted-channel agents train the preset's steps like every other."""
    steps = {s.name: s for s in plan(PRESETS["tiny"])}
    d = steps["drive-pred_tl_binary-pred-tl-binary-tiny-s0"].argv
    assert d[d.index("--agent") + 1] == "runs/study-tiny/pred-tl-binary-tiny-s0/agent"
    t = steps["train-pred-tl-binary-tiny-s0"].argv
    assert "--steps-like" not in t and "--minutes" not in t
