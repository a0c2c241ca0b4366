"""What PPO runs did, side by side, from their resume states (``RUN/last.pt``): the minutes
counted against the budget, the imitation warm start (minutes, rounds, last round's KL to the
expert), PPO steps and updates, the loop's speed and the environment's share of it, and every
held-out check (DS, RC, IS) with the one ``agent-best/`` holds marked.

Why: these are the figures a note about a training recipe needs, and they live in a pickle
that no ordinary tool reads. Reading a run that is still training is safe (the trainer
replaces last.pt atomically).

    python tools/ppo_runs.py runs/roach5-cpu-s0 runs/roach5-cpu-s1 [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bevkit import BevkitError                                   # noqa: E402
from bevkit.train.ppo import read_run_state                      # noqa: E402


def summarize(run: Path) -> dict:
    """The figures of one run folder (see the module doc)."""
    saved = read_run_state(run, str(run), "give a `bevkit train ppo` run folder (it writes "
                           "last.pt after the warm start and every 5 updates)")
    st, ppo = saved["state"], saved["meta"]["ppo"]
    bc = st.get("bc") or {}
    rounds = bc.get("rounds") or []
    updates = st.get("updates") or []
    best = st.get("best")
    checks = [{"step": e["step"], "DS": e["DS"], "RC": e["RC"], "IS": e["IS"],
               "best": best is not None and e["step"] == best["step"] and e["DS"] == best["DS"],
               **({"after": e["after"]} if e.get("after") else {})} for e in st.get("evals", [])]
    return {"run": str(run), "seed": saved["meta"].get("seed"), "obs": saved["meta"].get("obs"),
            "minutes": round(st["elapsed_s"] / 60, 1),
            "budget_minutes": ppo.get("max_minutes"),
            "warm_start_minutes": round(bc["seconds"] / 60, 1) if "seconds" in bc else None,
            "warm_start_labels": bc.get("env_steps"),
            "warm_start_rounds": len(rounds),
            "warm_start_last_kl": round(rounds[-1]["kl"], 3) if rounds else None,
            "ppo_steps": st["global_step"], "updates": st["update"],
            "episodes": st["episodes"],
            # the last update's figures are the mean over this resume's loop, checks included
            "steps_per_s": round(updates[-1]["steps_per_s"], 1) if updates else None,
            "env_share": round(updates[-1]["env_share"], 3) if updates else None,
            "lr": st.get("lr"),
            "checks": checks,
            "check_episodes": ppo.get("eval_episodes"), "check_steps": ppo.get("eval_steps"),
            "best_step": best["step"] if best else None,
            "best_DS": round(best["DS"], 3) if best else None}


def markdown(rows: list[dict]) -> str:
    out = ["| run | minutes | warm start: min, labels, last KL | PPO steps | steps/s | "
           "env share | checks | held-out DS: warm start, then each check (bold: agent-best) |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ds = " / ".join(f"**{c['DS']:.3f}**" if c["best"] else f"{c['DS']:.3f}"
                        for c in r["checks"]) or "-"
        warm = (f"{r['warm_start_minutes']}, {r['warm_start_labels']}, {r['warm_start_last_kl']}"
                if r["warm_start_minutes"] is not None else "none")
        out.append(f"| {r['run']} | {r['minutes']} | {warm} | {r['ppo_steps']:,} | "
                   f"{r['steps_per_s']} | {r['env_share']} | {r['check_episodes']} x "
                   f"{r['check_steps']} steps | {ds} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="`bevkit train ppo` run folders")
    ap.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    args = ap.parse_args(argv)
    try:
        rows = [summarize(r) for r in args.runs]
    except BevkitError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(rows, indent=1) if args.json else markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
