"""Two sets of closed-loop results side by side: the same agents driven twice, for example by
older and newer code. For every result file (``EXPERIMENT/AGENT.json``, the layout of
``reports/cpu/drive/``) found in both folders it prints mean DS before and after, how many
episodes scored exactly the same, the largest per-episode change, and, per experiment, the mean
over agents. Files in only one folder are listed apart.

Why: an agent's episodes are deterministic, so code that changes the simulator (a pole moved, a
building shifted) changes only some episodes, and results of different code must not be paired
episode for episode. This shows which rows moved and by how much.

    python tools/compare_drives.py reports/cpu/drive runs/redrive [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise SystemExit(f"cannot read the drive result {path}: {err}") from None


def compare(old_dir: Path, new_dir: Path) -> dict:
    """Per-file and per-experiment comparison of the result files in both folders."""
    old = {p.relative_to(old_dir).as_posix() for p in old_dir.glob("*/*.json")}
    new = {p.relative_to(new_dir).as_posix() for p in new_dir.glob("*/*.json")}
    rows = []
    for rel in sorted(old & new):
        a, b = _load(old_dir / rel), _load(new_dir / rel)
        ea, eb = a["episodes"], b["episodes"]
        if [(e["town"], e["seed"]) for e in ea] != [(e["town"], e["seed"]) for e in eb]:
            raise SystemExit(f"{rel}: the two results drove different episodes "
                             f"({a['suite']} against {b['suite']}); compare the same suite")
        deltas = [y["DS"] - x["DS"] for x, y in zip(ea, eb)]
        worst = max(range(len(deltas)), key=lambda i: abs(deltas[i]))
        rows.append({"file": rel, "experiment": rel.split("/")[0], "agent": b["agent"],
                     "old_DS": a["mean"]["DS"], "new_DS": b["mean"]["DS"],
                     "delta": b["mean"]["DS"] - a["mean"]["DS"],
                     "identical_episodes": sum(abs(d) < 1e-9 for d in deltas),
                     "episodes": len(deltas),
                     "largest_change": {"town": eb[worst]["town"], "seed": eb[worst]["seed"],
                                        "old": ea[worst]["DS"], "new": eb[worst]["DS"]},
                     "new_git_revision": b.get("git_revision", "not recorded")})
    per_exp = {}
    for r in rows:
        per_exp.setdefault(r["experiment"], []).append(r)
    experiments = {k: {"agents": len(v),
                       "old_DS": sum(r["old_DS"] for r in v) / len(v),
                       "new_DS": sum(r["new_DS"] for r in v) / len(v)} for k, v in per_exp.items()}
    return {"rows": rows, "experiments": experiments,
            "only_old": sorted(old - new), "only_new": sorted(new - old)}


def markdown(res: dict) -> str:
    lines = ["| result | DS before | DS after | change | identical episodes | largest change |",
             "|---|---|---|---|---|---|"]
    for r in res["rows"]:
        w = r["largest_change"]
        lines.append(f"| {r['file']} | {r['old_DS']:.3f} | {r['new_DS']:.3f} | "
                     f"{r['delta']:+.3f} | {r['identical_episodes']}/{r['episodes']} | "
                     f"{w['town']} seed {w['seed']}: {w['old']:.3f} -> {w['new']:.3f} |")
    lines += ["", "| experiment | agents | mean DS before | mean DS after | change |",
              "|---|---|---|---|---|"]
    for k, e in res["experiments"].items():
        lines.append(f"| {k} | {e['agents']} | {e['old_DS']:.3f} | {e['new_DS']:.3f} | "
                     f"{e['new_DS'] - e['old_DS']:+.3f} |")
    for key, label in (("only_old", "only in the first folder"),
                       ("only_new", "only in the second folder")):
        if res[key]:
            lines += ["", f"{label}: " + ", ".join(res[key])]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", type=Path, help="folder of EXPERIMENT/AGENT.json results")
    ap.add_argument("new", type=Path, help="the same layout, driven again")
    ap.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    args = ap.parse_args(argv)
    for d in (args.old, args.new):
        if not d.is_dir():
            raise SystemExit(f"{d} is not a folder of drive results (EXPERIMENT/AGENT.json)")
    res = compare(args.old, args.new)
    print(json.dumps(res, indent=1) if args.json else markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
