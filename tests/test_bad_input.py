"""Bad input (issue 9): every command refuses it in one line with a hint, and writes nothing.

Each case runs `bevkit.cli.main(argv)` in-process against small fixtures: a tiny dataset and
broken copies of it, an empty and a foreign folder, and the committed checkpoints and frozen
agents standing in for "a model of another kind". A refusal exits 2, either as argparse's usage
error (the last line `bevkit ...: error: argument --x: ...`) or as a `BevkitError` (one line
`bevkit: error: <what was wrong>; <how to fix it>`); `dataset validate` gives its verdict on an
existing folder as `invalid: ...` lines and exit 1. Never a traceback, and every watched file
is byte-identical afterwards, with nothing added. The rule is docs/errors.md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from bevkit.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "checkpoints"
AGENTS = ROOT / "bevkit" / "agents"
# the fixed dataset config, so that collect can be pointed at the fixtures as a resume
DS_ARGS = "--episodes 2 --seconds 2 --towns Town01 --val-share 0.5 --preset tiny"
# a fix-it phrase every BevkitError line carries (what to give, run, choose ...)
HINT = re.compile(r"\b(give|use|choose|run|drop|delete|re-collect|upgrade|train|pass|resume|"
                  r"must)\b|e\.g\.", re.IGNORECASE)
ARGPARSE_ERROR = re.compile(r"^bevkit( [\w-]+)*: error: ")


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("bad-input")
    ds = base / "ds"
    assert main(["collect", "--out", str(ds), *DS_ARGS.split(), "--quiet"]) == 0
    f = {"base": base, "ds": ds, "ckpt": CKPT, "agents": AGENTS}
    f["allval"] = base / "allval"                     # an evaluation-only collection
    assert main(["collect", "--out", str(f["allval"]),
                 *DS_ARGS.replace("0.5", "1").split(), "--quiet"]) == 0

    f["empty"] = base / "empty"
    f["empty"].mkdir()
    f["foreign"] = base / "foreign"                   # random files
    f["foreign"].mkdir()
    (f["foreign"] / "notes.txt").write_text("not a dataset\n")
    (f["foreign"] / "blob.bin").write_bytes(np.random.default_rng(0).bytes(256))
    f["file"] = f["foreign"] / "notes.txt"
    f["foreignpq"] = base / "foreignpq"               # a Parquet file of another schema
    f["foreignpq"].mkdir()
    pq.write_table(pa.table({"a": [1, 2], "b": ["x", "y"]}), f["foreignpq"] / "table.parquet")

    def variant(name: str) -> Path:
        f[name] = base / name
        shutil.copytree(ds, f[name])
        return f[name]

    meta = json.loads((ds / "meta.json").read_text())
    assert meta["schema_version"] == 1 and meta["config"]["schema_version"] == 1
    (variant("newer") / "meta.json").write_text(json.dumps({**meta, "schema_version": 2}))
    newcfg = json.loads(json.dumps(meta))
    newcfg["config"]["schema_version"] = 2
    (variant("newcfg") / "meta.json").write_text(json.dumps(newcfg))
    foreign_table = pa.table({"a": [1, 2]})
    pq.write_table(foreign_table, variant("badeps") / "episodes.parquet")
    pq.write_table(foreign_table, next((variant("badshard") / "data").rglob("*.parquet")))

    # models of another kind: a PPO run, a perception run's resume state, a newer agent
    f["ppo_run"] = base / "ppo-run"
    shutil.copytree(CKPT / "roach-cpu-s0", f["ppo_run"])
    f["sb_run"] = base / "sb-run"
    f["sb_run"].mkdir()
    torch.save({"model": {}, "run": {"task": "simplebev", "preset": "tiny"}},
               f["sb_run"] / "last.pt")
    f["agent_newcfg"] = base / "agent-newcfg"
    shutil.copytree(AGENTS / "roach-cpu-s0", f["agent_newcfg"])
    am = json.loads((f["agent_newcfg"] / "agent.json").read_text())
    am["env_config"]["schema_version"] = 2
    (f["agent_newcfg"] / "agent.json").write_text(json.dumps(am))
    return f


def leaf_commands(parser: argparse.ArgumentParser, prefix=()) -> list[tuple[str, ...]]:
    """Every runnable command of the parser, e.g. ('train', 'simplebev')."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return [prefix]
    return [leaf for name, p in subs[0].choices.items()
            for leaf in leaf_commands(p, prefix + (name,))]


def snapshot(*roots: Path) -> dict:
    """Every file and folder under roots: the content hash (size and mtime above 1 MB)."""
    out = {}
    for root in roots:
        for p in sorted(Path(root).rglob("*")):
            if "__pycache__" in p.parts:
                continue
            if p.is_dir():
                out[p] = "dir"
            elif p.stat().st_size < 1 << 20:
                out[p] = hashlib.sha1(p.read_bytes()).hexdigest()
            else:
                out[p] = (p.stat().st_size, p.stat().st_mtime_ns)
    return out


def refusal(argv: list[str], capsys, watched, rc: int = 2) -> str:
    """Run argv, check the refusal's form and that nothing changed; returns its reason."""
    before = snapshot(*watched)
    capsys.readouterr()
    try:
        got = main(argv)
    except SystemExit as e:       # argparse
        got = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert got == rc, f"bevkit {' '.join(argv)} exited {got}:\n{err}"
    after = snapshot(*watched)
    changed = sorted(str(p) for p in set(before) | set(after) if before.get(p) != after.get(p))
    assert not changed, f"bevkit {' '.join(argv)} wrote {changed}"
    lines = err.strip().splitlines()
    if rc == 1:                   # dataset validate's verdict
        assert lines and all(line.startswith("invalid: ") for line in lines), err
        return "\n".join(lines)
    if lines and lines[0].startswith("usage:"):
        assert ARGPARSE_ERROR.match(lines[-1]), err
        return lines[-1]
    assert len(lines) == 1 and lines[0].startswith("bevkit: error: "), err
    assert HINT.search(lines[0]), f"no hint on how to fix it: {lines[0]}"
    return lines[0]


def _cases():
    """(argv template, expected part of the reason, exit status). {name} is a fixture path;
    {out} is a path that does not exist yet."""
    c = [
        ("towns --px-per-m abc", "invalid float value: 'abc'"),
        ("towns --map {out} --px-per-m 0", "--px-per-m: must be positive"),
        ("towns --map {file}", "is a file"),
        ("config --set nosuch.field=1", "no section 'nosuch'"),
        ("config --preset huge", "invalid choice: 'huge'"),
        ("sim video --out {out}/v.mp4 --seconds 0 --preset tiny", "--seconds: must be positive"),
        ("sim video --out {out}/v.mp4 --seconds abc", "invalid float value: 'abc'"),
        ("sim video --out {out}/v.avi --preset tiny", "must end in .mp4"),
        ("sim video --out {file}/v.mp4 --preset tiny", "lies under the file"),
        ("sim cameras --out {out}/c.txt --preset tiny", "must end in .png"),
        ("sim cameras --out {out}/c.png --warmup -1 --preset tiny", "--warmup: must be zero"),
        ("sim cameras --out {out}/c.png --town Town77 --preset tiny", "unknown town 'Town77'"),
        ("collect --out {out} --episodes abc", "invalid int value: 'abc'"),
        ("collect --out {out} --episodes 1 --seconds 0 --preset tiny",
         "--seconds (episode length) must be positive"),
        ("collect --out {out} --episodes 1 --shard-mb 0 --preset tiny",
         "--shard-mb must be positive"),
        ("collect --out {out} --episodes 1 --workers 0 --preset tiny", "--workers must be >= 1"),
        ("collect --out {out} --episodes 1 --towns Town99 --preset tiny", "unknown town"),
        ("collect --out {out} --preset tiny", "give --episodes N or --hours H"),
        ("collect --out {out} --episodes 1 --val-share 1.5 --preset tiny",
         "val share must be in [0, 1]"),
        ("collect --out {out} --episodes 1 --set sim.nope=1 --preset tiny",
         "unknown field 'nope'"),
        ("collect --out {out} --episodes 1 --backend nosuch", "invalid choice: 'nosuch'"),
        ("collect --out {foreign} --episodes 1 --preset tiny", "is not a bevkit dataset"),
        ("collect --out {foreignpq} --episodes 1 --preset tiny", "is not a bevkit dataset"),
        ("collect --out {file} --episodes 1 --preset tiny", "is a file"),
        (f"collect --out {{newer}} {DS_ARGS}", "schema version 2 is not supported"),
        (f"collect --out {{newcfg}} {DS_ARGS}", "config.schema_version: 2 -> 1"),
        (f"collect --out {{badshard}} {DS_ARGS}", "unreadable footer"),
        (f"collect --out {{ds}} {DS_ARGS.replace('0.5', '0.9')}", "val_share: 0.5 -> 0.9"),
        ("dataset info {out}", "no such folder"),
        ("dataset info {empty}", "no meta.json"),
        ("dataset info {foreignpq}", "no meta.json"),
        ("dataset info {newer}", "schema version 2 is not supported"),
        ("dataset info {newcfg}", "config schema version 2 is newer"),
        ("dataset info {badeps}", "not a bevkit episodes table"),
        ("dataset info {badshard}", "not a bevkit dataset shard"),
        ("dataset validate {out}", "is not a folder"),
        ("dataset validate {foreign}", "no meta.json", 1),
        ("dataset validate {newer}", "schema version 2 is not supported", 1),
        ("dataset validate {badshard}", "file-000.parquet", 1),
        ("dataset show {ds} --episode abc --out {out}/s.png", "invalid int value: 'abc'"),
        ("dataset show {ds} --episode 99 --out {out}/s.png", "no episode 99"),
        ("dataset show {ds} --frame 9999 --out {out}/s.png", "no frame 9999"),
        ("dataset show {ds} --out {out}/s.txt", "must end in .png"),
        ("dataset show {badshard} --out {out}/s.png", "not a bevkit dataset shard"),
        ("dataset show {foreignpq} --out {out}/s.png", "no meta.json"),
    ]
    for m in ("simplebev", "route", "redlight"):
        t = f"train {m} --preset tiny --quiet --threads 1"
        c += [
            (f"{t} --data {{out}} --out {{out}}/run", "no such folder"),
            (f"{t} --data {{allval}} --out {{out}}/run", "the train split is empty"),
            (f"{t} --data {{foreignpq}} --out {{out}}/run", "no meta.json"),
            (f"{t} --data {{newer}} --out {{out}}/run", "schema version 2 is not supported"),
            (f"{t} --data {{badshard}} --out {{out}}/run", "not a bevkit dataset shard"),
            (f"{t} --data {{ds}} --out {{ppo_run}}", "not the resume state of a perception run"),
            (f"{t} --data {{ds}} --out {{out}}/run --minutes -3", "--minutes: must be zero or"),
        ]
    t = "train simplebev --preset tiny --quiet --threads 1 --data {ds}"
    c += [
        ("train simplebev --preset tiny --data {newcfg} --out {out}/run",
         "config schema version 2 is newer"),
        ("train simplebev --preset tiny --data {badeps} --out {out}/run",
         "not a bevkit episodes table"),
        (f"{t} --out {{out}}/run --steps 0", "--steps: must be positive"),
        (f"{t} --out {{out}}/run --batch-size 0", "--batch-size: must be positive"),
        (f"{t} --out {{out}}/run --lr -1", "--lr: must be positive"),
        (f"{t} --out {{out}}/run --workers -1", "--workers: must be zero or more"),
        (f"{t} --out {{out}}/run --device nonsense", "unknown --device 'nonsense'"),
        (f"{t} --out {{out}}/run --classes ,", "names no BEV layer"),
        (f"{t} --out {{out}}/run --classes road,sky", "sky"),
        (f"{t} --out {{out}}/run --pos-weight lane:4", "CLASS=NUMBER"),
        (f"{t} --out {{file}}", "is a file"),
        ("train ppo --preset tiny --out {out}/run --minutes -3", "--minutes: must be zero or"),
        ("train ppo --preset tiny --out {out}/run --steps -5", "--steps: must be zero or more"),
        ("train ppo --preset tiny --out {out}/run --obs nonsense",
         "unknown observation pipeline 'nonsense'"),
        ("train ppo --preset tiny --out {file}", "is a file"),
        ("train ppo --preset tiny --out {ppo_run}",
         "holds a run with --obs privileged --preset cpu"),
        ("train ppo --preset tiny --out {sb_run}", "not the resume state of a PPO run"),
    ]
    t = "--threads 1 --out {out}/eval"          # --out: never write beside a committed checkpoint
    c += [
        (f"eval iou --ckpt {{out}} --data {{ds}} {t}", "no best.json"),
        (f"eval iou --ckpt {{ckpt}}/route-cpu --data {{ds}} {t}",
         "holds a 'route' model, not a 'simplebev' model"),
        (f"eval iou --ckpt {{agents}}/roach-cpu-s0 --data {{ds}} {t}", "PPO driving agent"),
        (f"eval iou --ckpt {{ckpt}}/roach-cpu-s0 --data {{ds}} {t}", "PPO driving agent"),
        (f"eval iou --ckpt {{ckpt}}/simplebev-cpu-2c --data {{empty}} {t}", "no meta.json"),
        (f"eval iou --ckpt {{ckpt}}/simplebev-cpu-2c --data {{newer}} {t}",
         "schema version 2 is not supported"),
        (f"eval iou --ckpt {{ckpt}}/simplebev-cpu-2c --data {{badshard}} {t}",
         "not a bevkit dataset shard"),
        (f"eval iou --ckpt {{ckpt}}/simplebev-cpu-2c --data {{ds}} {t} --batch-size 0",
         "--batch-size: must be positive"),
        (f"eval iou --ckpt {{ckpt}}/simplebev-cpu-2c --data {{ds}} {t} --frames -1",
         "--frames: must be zero or more"),
        (f"eval iou --ckpt {{ckpt}}/simplebev-cpu-2c --data {{ds}} {t} --device nonsense",
         "unknown --device"),
        ("eval iou --ckpt {ckpt}/simplebev-cpu-2c --data {ds} --out {file}", "is a file"),
        (f"eval route --ckpt {{ckpt}}/simplebev-cpu-2c --data {{ds}} {t}",
         "holds a 'simplebev' model, not a 'route' model"),
        (f"eval route --ckpt {{ckpt}}/route-cpu --data {{ds}} {t} --masks-from "
         "{ckpt}/redlight-cpu", "holds a 'redlight' model, not a 'simplebev' model"),
        (f"eval route --ckpt {{ckpt}}/route-cpu --data {{foreignpq}} {t}", "no meta.json"),
        (f"eval redlight --ckpt {{agents}}/roach-cpu-s0 --data {{ds}} {t}",
         "PPO driving agent"),
        (f"eval redlight --ckpt {{ckpt}}/route-cpu --data {{ds}} {t}",
         "holds a 'route' model, not a 'redlight' model"),
        (f"eval redlight --ckpt {{ckpt}}/redlight-cpu --data {{badeps}} {t}",
         "not a bevkit episodes table"),
    ]
    t = "eval drive --suite endless-tiny"
    c += [
        (f"{t} --agent nosuch", "no agent 'nosuch'"),
        (f"{t} --agent {{ckpt}}/route-cpu", "no agent"),
        (f"{t} --agent {{agent_newcfg}}", "config schema version 2 is newer"),
        ("eval drive --agent roach-cpu-s0 --suite nosuch", "unknown suite 'nosuch'"),
        (f"{t} --agent roach-cpu-s0 --obs nonsense", "unknown observation pipeline"),
        (f"{t} --agent roach-cpu-s0 --obs pred_tl_binary", "cannot run with 'pred_tl_binary'"),
        (f"{t} --agent roach-cpu-s0 --workers 0", "--workers: must be positive"),
        (f"{t} --agent roach-cpu-s0 --limit 0", "--limit: must be positive"),
        (f"{t} --agent roach-cpu-s0 --backend nosuch", "invalid choice: 'nosuch'"),
        (f"{t} --agent roach-cpu-s0 --obs pred_road_lane --models simplebev={{ckpt}}/route-cpu",
         "holds a 'route' model, not a 'simplebev' model"),
        (f"{t} --agent roach-cpu-s0 --obs pred_road_lane --models "
         "simplebev={agents}/roach-cpu-s0", "PPO driving agent"),
        (f"{t} --agent roach-cpu-s0 --obs pred_road_lane --models lidar=x",
         "unknown model kind 'lidar'"),
        (f"{t} --agent roach-cpu-s0 --obs pred_road_lane --models simplebev=",
         "--models expects KIND=PATH joined by commas"),
        (f"{t} --agent roach-cpu-s0 --video {{file}}", "is a file"),
        (f"{t} --agent roach-cpu-s0 --video {{out}} --video-episodes x", "--video-episodes"),
    ]
    t = "eval strip --suite endless-tiny"
    c += [
        (f"{t} --agent roach-cpu-s0 --episode 9 --out {{out}}/s.png",
         "--episode 9 is not in suite endless-tiny; choose one of 0-1"),
        (f"{t} --agent roach-cpu-s0 --out {{out}}/s.txt", ".png"),
        (f"{t} --agent roach-cpu-s0 --frames 0 --out {{out}}/s.png", "--frames: must be positive"),
        (f"{t} --agent roach-cpu-s0 --obs target_heatmap --out {{out}}/s.png",
         "cannot run with 'target_heatmap'"),
        (f"{t} --agent nosuch --out {{out}}/s.png", "nosuch"),
    ]
    t = "study --preset tiny --dry-run --runs {out}/runs --out {out}/results"
    c += [
        (f"{t} --seeds a,b", "--seeds must be integers"),
        (f"{t} --ppo-minutes -3", "--ppo-minutes: must be zero or more"),
        (f"{t} --workers 0", "--workers: must be positive"),
        (f"{t} --suite nosuch", "unknown suite 'nosuch'"),
        (f"{t} --only nosuchstep", "no study step starts with ['nosuchstep']"),
        (f"{t} --data {{foreign}}", "no meta.json"),
        (f"{t} --data {{newer}}", "schema version 2 is not supported"),
        ("study --preset tiny --dry-run --out {file}", "is a file"),
        ("report --out {out}", "does not exist"),
        ("report --out {empty}", "holds no study results"),
        ("report --out {foreign}", "holds no study results"),
        ("report --out {file}", "is a file, not a results folder"),
        ("quickstart --out {file} --preset tiny", "is a file"),
        ("quickstart --out {foreign} --preset tiny", "holds no quickstart run"),
        ("quickstart --out {out} --preset tiny --set sim.nope=1", "unknown field 'nope'"),
        ("quickstart --out {out} --preset huge", "invalid choice: 'huge'"),
    ]
    return [pytest.param(*(case + (2,))[:3], id=case[0].split(" --")[0] + f" #{i}")
            for i, case in enumerate(c)]


CASES = _cases()


def _argv(template: str, fixtures: dict, out: Path) -> list[str]:
    return template.format(out=out, **fixtures).split()


def _watched(fixtures, tmp_path):
    return (fixtures["base"], tmp_path, *(CKPT / n for n in ("route-cpu", "redlight-cpu",
                                                             "simplebev-cpu-2c", "roach-cpu-s0")),
            AGENTS / "roach-cpu-s0")


@pytest.mark.parametrize("template, reason, rc", CASES)
def test_bad_input_is_refused_in_one_line_and_writes_nothing(template, reason, rc, fixtures,
                                                             tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)           # relative default outputs would land here, watched
    got = refusal(_argv(template, fixtures, tmp_path / "new"), capsys,
                  _watched(fixtures, tmp_path), rc)
    assert reason in got


@pytest.mark.parametrize("command", [" ".join(c) for c in leaf_commands(build_parser())])
def test_every_command_has_cases_and_refuses_unknown_options(command, fixtures, tmp_path, capsys,
                                                             monkeypatch):
    # a new command without a case in the table above fails here
    assert any(p.values[0].startswith(command + " ") for p in CASES), \
        f"no bad-input case for 'bevkit {command}'"
    monkeypatch.chdir(tmp_path)
    got = refusal(command.split() + ["--no-such-option"], capsys, _watched(fixtures, tmp_path))
    assert "--no-such-option" in got or "required" in got


def test_the_installed_entry_point_refuses_without_a_traceback(fixtures, tmp_path):
    # the same rule end to end, through a fresh interpreter
    r = subprocess.run([sys.executable, "-m", "bevkit.cli", "dataset", "info",
                        str(fixtures["badshard"])], capture_output=True, text=True,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert r.stderr.startswith("bevkit: error: ") and "not a bevkit dataset shard" in r.stderr
