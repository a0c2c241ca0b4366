"""The whole study as one resumable plan: collect, train, evaluate, report (issue 8).

`tools/reproduce.sh --preset cpu` and `bevkit study --preset cpu` run `plan(StudyConfig)`: a
list of steps, each one bevkit command line (the same commands a user types, run as
subprocesses so a crash or interruption of one step leaves the others intact). A finished step
leaves a marker ``OUT/.study/NAME.json`` (its command, seconds and finish time) and is skipped
next time; an unfinished one is simply run again, and every bevkit command resumes from what it
had written (the collector, the supervised trainers and PPO all checkpoint). At the end each
step's time is printed and ``bevkit report`` assembles ``OUT/README.md``.

Experiments (SPEC 14), by the folder their results go to under ``OUT/drive/``:
``privileged`` (frozen privileged agents), ``pred_road_lane`` (the same agents with SimpleBEV's
roads and lanes, no fine-tuning), ``pred_route_frozen`` (the same agents with the route model's
route, no fine-tuning; not a thesis row), ``no_road_lane``, ``target_heatmap``, ``pred_route`` (one agent,
twice the PPO budget), ``gt_tl_binary``, ``pred_tl_binary`` and ``tl_flag_measurement`` (agents
trained with that pipeline), ``pred_tl_binary_frozen`` (the ``gt_tl_binary`` agents driven
with the classifier's channel, no fine-tuning; not a thesis row) and
``pred_tl_binary_finetuned`` (the ``gt_tl_binary`` agents fine-tuned by PPO with the
classifier's channel, ``--init``, the same budget again; `FINE_TUNED`).

Budgets: every agent trains ``ppo_minutes`` (the cpu preset's 60; ``pred_route`` twice that),
except ``pred_tl_binary``, which trains as many PPO steps as the ``gt_tl_binary`` run of its
seed reached (``--steps-like``, no time limit; `STEP_MATCHED`): with the classifier in the loop
a step costs about four times as much, and the thesis compares the two light channels at equal
training. Every closed-loop row drives the policy a run ships: ``agent-best/`` where the PPO
preset keeps a held-out selection (cpu, paper), else ``agent/``.

Perception models used in the loop are this study's runs (``RUNS/simplebev-2c``, ``RUNS/route``,
``RUNS/redlight``), passed as ``BEVKIT_MODELS``; with ``frozen_agents`` (the quickstart) the
frozen agents' closed-loop rows use the committed cpu-preset checkpoints instead, because a
frozen agent needs models of its own BEV size.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from bevkit import BevkitError

AGENT_EXPERIMENTS = ("no_road_lane", "target_heatmap", "pred_route", "gt_tl_binary",
                     "pred_tl_binary", "pred_tl_binary_finetuned", "tl_flag_measurement")
# experiment -> (the pipeline it trains with, the experiment whose agent of the same seed it
# starts from with --init); the others train with their own name's pipeline from scratch
FINE_TUNED = {"pred_tl_binary_finetuned": ("pred_tl_binary", "gt_tl_binary")}
# experiment -> the experiment whose run of the same seed sets its PPO steps under a time budget
# (`--steps-like`): the classifier in the loop makes each step about 4x as slow, and the thesis
# compares the two light channels at equal training, not equal minutes
STEP_MATCHED = {"pred_tl_binary": "gt_tl_binary"}
# the thesis trained one predicted-route agent (SPEC 14); every other experiment has an agent
# per study seed
ONE_AGENT = ("pred_route",)


def experiment_seeds(exp: str, seeds) -> tuple:
    """The seeds the study trains (or drives) experiment ``exp`` with."""
    return tuple(seeds)[:1] if exp in ONE_AGENT else tuple(seeds)


@dataclass
class StudyConfig:
    preset: str = "cpu"
    data: str = ""                      # dataset folder (default datasets/PRESET)
    runs: str = ""                      # run folders (default runs/study-PRESET)
    out: str = ""                       # results and report (default reports/PRESET)
    episodes: int = 60                  # dataset: episodes of episode_s seconds
    episode_s: float = 60.0
    towns: str = "Town01-Town06"
    seeds: tuple = (0, 1, 2)
    ppo_minutes: float = 60.0           # per agent (pred_route: twice); 0 = the preset's steps
    experiments: tuple = AGENT_EXPERIMENTS
    frozen_agents: tuple = ()           # use these shipped agents as the privileged ones
    suite: str = "endless-cpu"
    workers: int = 1                    # closed-loop evaluation processes
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.data = self.data or f"datasets/{self.preset}"
        self.runs = self.runs or f"runs/study-{self.preset}"
        self.out = self.out or f"reports/{self.preset}"
        for exp, base, what in ([(e, b, "fine-tunes") for e, (_, b) in FINE_TUNED.items()] +
                                [(e, b, "trains as many steps as") for e, b in
                                 STEP_MATCHED.items()]):
            if exp in self.experiments and base not in self.experiments[
                    :list(self.experiments).index(exp)]:
                raise BevkitError(f"study experiment {exp} {what} the {base} agents: list "
                                  f"{base} before it")


PRESETS = {
    "cpu": StudyConfig(preset="cpu"),
    "tiny": StudyConfig(preset="tiny", episodes=6, episode_s=20.0, towns="Town01,Town03",
                        seeds=(0,), ppo_minutes=0.0, suite="endless-tiny",
                        frozen_agents=("roach-cpu-s0",)),
    "paper": StudyConfig(preset="paper", episodes=1200, ppo_minutes=0.0, suite="endless",
                         workers=4),
}


@dataclass
class Step:
    name: str
    argv: list[str]
    stdout: str | None = None           # write the command's stdout to this file
    env: dict = field(default_factory=dict)


def plan(c: StudyConfig) -> list[Step]:
    P, data, runs, out = c.preset, c.data, c.runs, c.out
    models = f"simplebev={runs}/simplebev-2c,route={runs}/route,redlight={runs}/redlight"
    steps = [
        Step("collect", ["collect", "--out", data, "--episodes", str(c.episodes), "--seconds",
                         str(c.episode_s), "--towns", c.towns, "--preset", P, "--quiet"]),
        Step("dataset-info", ["dataset", "info", data, "--json"], stdout=f"{out}/dataset.json"),
    ]
    for k, classes in (("4c", "road,lane,vehicle,pedestrian"), ("2c", "road,lane")):
        steps += [
            Step(f"train-simplebev-{k}", ["train", "simplebev", "--data", data, "--classes",
                                          classes, "--preset", P, "--out",
                                          f"{runs}/simplebev-{k}", "--quiet"]),
            Step(f"eval-simplebev-{k}", ["eval", "iou", "--ckpt", f"{runs}/simplebev-{k}",
                                         "--data", data, "--out", f"{out}/simplebev-{k}",
                                         "--json"], stdout=f"{out}/simplebev-{k}/eval.log.json")]
    for m in ("route", "redlight"):
        steps += [
            Step(f"train-{m}", ["train", m, "--data", data, "--preset", P, "--out",
                                f"{runs}/{m}", "--quiet"]),
            Step(f"eval-{m}", ["eval", m, "--ckpt", f"{runs}/{m}", "--data", data, "--out",
                               f"{out}/{m}", "--json"], stdout=f"{out}/{m}/eval.log.json")]

    from bevkit.train.ppo import get_ppo_config

    def run_name(exp, seed):
        """Experiment ``exp``'s run folder name for ``seed``, e.g. gt-tl-binary-cpu-s0."""
        return f"{exp.replace('_', '-')}-{P}-s{seed}"

    def shipped(name):
        """The policy a run ships: its held-out selection's agent-best/ where the PPO preset
        selects (cpu, paper), else its last policy."""
        return f"{runs}/{name}/{'agent-best' if get_ppo_config(P).select_best else 'agent'}"

    def ppo(name, obs, seed, factor=1.0, init=None, steps_like=None):
        argv = ["train", "ppo", "--preset", P, "--seed", str(seed), "--obs", obs, "--out",
                f"{runs}/{name}"] + (["--init", init] if init else [])
        if c.ppo_minutes > 0 and steps_like:     # as many PPO steps as that run, however long
            argv += ["--steps-like", steps_like, "--minutes", "0"]
        elif c.ppo_minutes > 0:
            argv += ["--minutes", str(c.ppo_minutes * factor)]
        elif factor != 1.0:
            argv += ["--steps", str(int(get_ppo_config(P).total_steps * factor))]
        return Step(f"train-{name}", argv, env={"BEVKIT_MODELS": models})

    def drive(exp, agent, obs, name, env_models):
        return Step(f"drive-{exp}-{name}", ["eval", "drive", "--agent", agent, "--suite",
                                            c.suite, "--obs", obs, "--workers", str(c.workers),
                                            "--cache", f"{runs}/drive-episodes/{exp}/{name}",
                                            "--json"],
                    stdout=f"{out}/drive/{exp}/{name}.json", env={"BEVKIT_MODELS": env_models})

    if c.frozen_agents:
        privileged = [(a, a) for a in c.frozen_agents]
        frozen_models = ""      # the committed checkpoints (the perception defaults)
    else:
        privileged = []
        for s in c.seeds:
            steps.append(ppo(f"roach-{P}-s{s}", "privileged", s))
            privileged.append((shipped(f"roach-{P}-s{s}"), f"roach-{P}-s{s}"))
        frozen_models = models
    for agent, name in privileged:
        steps.append(drive("privileged", agent, "privileged", name, frozen_models))
        steps.append(drive("pred_road_lane", agent, "pred_road_lane", name, frozen_models))
        steps.append(drive("pred_route_frozen", agent, "pred_route", name, frozen_models))
    for exp in c.experiments:
        for s in experiment_seeds(exp, c.seeds):
            name = run_name(exp, s)
            obs, base = FINE_TUNED.get(exp, (exp, None))
            init = shipped(run_name(base, s)) if base else None
            matched = STEP_MATCHED.get(exp)
            like = f"{runs}/{run_name(matched, s)}" if matched else None
            steps.append(ppo(name, obs, s, 2.0 if exp == "pred_route" else 1.0, init, like))
            steps.append(drive(exp, shipped(name), obs, name, models))
            if exp == "gt_tl_binary":   # the same agent with the classifier's channel, frozen
                steps.append(drive("pred_tl_binary_frozen", shipped(name), "pred_tl_binary",
                                   name, models))
    # figures that need the simulator: a camera montage and a closed-loop frame strip of the
    # first frozen privileged agent driving on SimpleBEV's roads and lanes
    steps.append(Step("figure-cameras", ["sim", "cameras", "--town", "Town03", "--weather",
                                         "sunset", "--preset", P, "--out",
                                         f"{out}/figures/cameras.png"]))
    if privileged:
        steps.append(Step("figure-strip", ["eval", "strip", "--agent", privileged[0][0],
                                           "--obs", "pred_road_lane", "--suite", c.suite,
                                           "--frames", "4", "--every", "4", "--start", "4",
                                           "--out", f"{out}/figures/closed_loop_strip.png"],
                          env={"BEVKIT_MODELS": frozen_models}))
    steps.append(Step("report", ["report", "--preset", P, "--out", out]))
    return steps


def run(c: StudyConfig, only: list[str] | None = None, dry_run: bool = False,
        log=print) -> list[dict]:
    """Run the plan (skipping finished steps); returns one record per step."""
    out = Path(c.out)
    marks = out / ".study"
    records = []
    steps = plan(c)
    if only:
        unknown = [o for o in only if not any(s.name.startswith(o) for s in steps)]
        if unknown:
            raise BevkitError(f"no study step starts with {unknown}; choose --only from: "
                              f"{', '.join(s.name for s in steps)}")
        steps = [s for s in steps if any(s.name.startswith(o) for o in only)]
    for s in steps:
        mark = marks / f"{s.name}.json"
        cmd = [sys.executable, "-m", "bevkit.cli", *s.argv]
        if mark.exists():
            rec = json.loads(mark.read_text())
            rec["skipped"] = True
            records.append(rec)
            log(f"[study] {s.name}: done before ({rec['seconds']:.0f} s), skipped")
            continue
        log(f"[study] {s.name}: bevkit {' '.join(s.argv)}")
        if dry_run:
            records.append({"step": s.name, "argv": s.argv, "seconds": 0.0, "dry_run": True})
            continue
        t0 = time.time()
        env = {**os.environ, **{k: v for k, v in s.env.items() if v}}
        if s.stdout:
            Path(s.stdout).parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(s.stdout + ".part")
            with open(tmp, "w") as fh:
                rc = subprocess.call(cmd, stdout=fh, env=env)
            if rc == 0:
                tmp.replace(s.stdout)
        else:
            rc = subprocess.call(cmd, env=env)
        dt = time.time() - t0
        if rc != 0:
            raise BevkitError(f"study step {s.name} failed (exit {rc}) after {dt:.0f} s; fix "
                              f"the cause and run the study again: finished steps are skipped "
                              f"and this one resumes")
        rec = {"step": s.name, "argv": s.argv, "seconds": round(dt, 1),
               "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
        marks.mkdir(parents=True, exist_ok=True)
        mark.write_text(json.dumps(rec, indent=1))
        records.append(rec)
        log(f"[study] {s.name}: {dt:.0f} s")
    log("[study] step times: " + ", ".join(
        f"{r['step']} {r['seconds']:.0f} s" + (" (before)" if r.get("skipped") else "")
        for r in records))
    return records


__all__ = ["AGENT_EXPERIMENTS", "PRESETS", "Step", "StudyConfig", "plan", "run"]
