"""`bevkit report`: the thesis' Tables 4.1-4.6 beside bevkit's numbers (SPEC 14).

The report reads result files that the other commands wrote into one folder (``--out``, e.g.
``reports/cpu``) and writes ``README.md`` there. Nothing is computed twice and nothing is made
up: a table row without results says "not run".

Layout of the results folder::

    simplebev-4c/iou_val.json      bevkit eval iou (4 classes)          -> Table 4.1
    simplebev-2c/iou_val.json      bevkit eval iou (2 classes)          -> Table 4.2
    route/route_val.json           bevkit eval route                    -> route IoU
    redlight/redlight_val.json     bevkit eval redlight                 -> red-light metrics
    redlight/test/redlight_val.json  the same checkpoint on a held-out test collection
                                   (bevkit collect --val-share 1; optional)
    drive/EXPERIMENT/*.json        bevkit eval drive --json, one file per agent (seed)
    dataset.json                   bevkit dataset info --json (optional)
    bench_models.json              python tools/bench_models.py --json (optional)

The findings say for each thesis conclusion whether bevkit reproduces it; "Goals beyond the
thesis" (`GOALS`) judges the issue's closed-loop goals on every experiment with results: met,
or missed by how much, with the infraction rates and RC that differ most from the agents it is
compared with (`what_limits`).

Closed-loop rows are ``mean +- std`` over the agents (seeds) of an experiment, the std being the
sample standard deviation over agents (ddof = 1; none with one agent), each agent's score being
its mean over the suite's episodes -- the thesis' convention.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from bevkit import BevkitError
from bevkit.study import PRESETS as STUDY_PRESETS
from bevkit.study import experiment_seeds

# SPEC 14: the thesis' reference numbers
THESIS_41 = {"pedestrian": 0.013, "vehicle": 0.403, "lane": 0.132, "road": 0.788}
THESIS_42 = {"lane": 0.756, "road": 0.924}
# experiment folder -> (row label, thesis (DS, RC, IS) as (mean, std) or mean only, table)
EXPERIMENTS = {
    "privileged": ("privileged expert", ((0.778, 0.192), (0.927, 0.159), (0.785, 0.089)),
                   ("4.3", "4.4", "4.6")),
    "pred_road_lane": ("predicted roads and lanes (no fine-tuning)",
                       ((0.729, 0.196), (0.844, 0.228), (0.813, 0.011)), ("4.3",)),
    "no_road_lane": ("privileged without roads or lanes",
                     ((0.868, 0.119), (1.109, 0.126), (0.768, 0.070)), ("4.4",)),
    "target_heatmap": ("target heatmap instead of the route",
                       ((0.018, 0.012), (0.027, 0.011), (0.858, 0.041)), ("4.4",)),
    "pred_route": ("predicted route (trained 2x longer)",
                   ((0.484, None), (0.574, None), (0.883, None)), ("4.5",)),
    # not a thesis row: the privileged agents driven with the route model's route, no
    # fine-tuning (Table 4.3's protocol applied to the route)
    "pred_route_frozen": ("privileged agents with the predicted route (no fine-tuning; not in "
                          "the thesis)", (None, None, None), ("4.5",)),
    "gt_tl_binary": ("ground-truth binary light channel",
                     ((0.747, 0.073), (0.908, 0.034), (0.791, 0.069)), ("4.6",)),
    "pred_tl_binary": ("predicted binary light channel",
                       ((0.659, 0.141), (0.779, 0.093), (0.892, 0.071)), ("4.6",)),
    # not a thesis row: the ground-truth-channel agents of gt_tl_binary driven with the
    # classifier's channel, no fine-tuning (Table 4.3's protocol applied to the light)
    "pred_tl_binary_frozen": ("ground-truth-channel agents with the predicted channel (no "
                              "fine-tuning; not in the thesis)", (None, None, None), ("4.6",)),
    # not a thesis row: the gt_tl_binary agents fine-tuned by PPO with the classifier's
    # channel (--init; the thesis' row above trains from scratch)
    "pred_tl_binary_finetuned": ("predicted binary light channel, fine-tuned from the "
                                 "ground-truth-channel agents (not in the thesis)",
                                 (None, None, None), ("4.6",)),
    "tl_flag_measurement": ("binary light flag in the measurement vector",
                            ((0.05, None), None, None), ("4.6",)),
}
TABLE_TITLES = {
    "4.3": "Table 4.3: frozen privileged agents with predicted roads and lanes",
    "4.4": "Table 4.4: agents trained without roads and lanes, or with the target heatmap",
    "4.5": "Table 4.5: an agent trained with the predicted route",
    "4.6": "Table 4.6: traffic-light representations",
}


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except ValueError as e:
        raise BevkitError(f"{path}: not valid JSON ({e}); rerun the command that wrote it") from None


def mean_std(values):
    """(mean, sample std over the values or None for one value); (None, None) for none."""
    v = [float(x) for x in values]
    if not v:
        return None, None
    m = sum(v) / len(v)
    if len(v) < 2:
        return m, None
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))


def mean_ds(rows: list[dict]) -> float | None:
    """Mean suite DS over result rows (agents); None for none."""
    return mean_std([r["mean"]["DS"] for r in rows])[0]


def fmt(m, s=None, digits=3) -> str:
    if m is None:
        return "not run"
    return f"{m:.{digits}f}" if s is None else f"{m:.{digits}f} +- {s:.{digits}f}"


def _thesis(cell) -> str:
    if cell is None:
        return "-"
    m, s = cell
    if m == 0.05 and s is None:
        return "< 0.05"
    return fmt(m, s)


def drive_results(root: Path) -> dict:
    """experiment -> list of per-agent suite results (sorted by agent name)."""
    out = {}
    d = root / "drive"
    if not d.is_dir():
        return out
    for exp in sorted(p for p in d.iterdir() if p.is_dir()):
        rows = [_read(f) for f in sorted(exp.glob("*.json"))]
        rows = [r for r in rows if r and "mean" in r]
        if rows:
            out[exp.name] = sorted(rows, key=lambda r: r.get("agent", ""))
    return out


def iou_table(res: dict | None, thesis: dict, title: str) -> str:
    lines = [f"### {title}", ""]
    if res is None:
        return "\n".join(lines + ["not run", ""])
    lines += [f"{res['frames']} {res['split']} frames, IoU summed over the split at "
              "threshold 0.5 (best threshold in 0.35-0.65 beside it)", "",
              "| class | thesis | bevkit | best threshold | IoU at best |", "|---|---|---|---|---|"]
    for c in thesis:
        r = res["classes"].get(c)
        if r is None:
            lines.append(f"| {c} | {thesis[c]:.3f} | not run | | |")
            continue
        lines.append(f"| {c} | {thesis[c]:.3f} | {fmt(r['iou'])} | {r['best_threshold']:.2f} | "
                     f"{fmt(r['best_iou'])} |")
    return "\n".join(lines) + "\n"


def agent_seed(result: dict) -> int | None:
    """The training seed of a result's agent, from its name (``...-sN``)."""
    m = re.search(r"-s(\d+)$", str(result.get("agent", "")))
    return int(m.group(1)) if m else None


def privileged_same_seeds(drive: dict, exp: str, base: str = "privileged") -> float | None:
    """Mean DS of the privileged agents (or ``base``'s) with the seeds that experiment ``exp``
    has: the paired baseline (seeds differ by about 0.1 DS, more than some effects measured
    against them)."""
    rows = compared_rows(drive, exp, base, frozen=False)[1]
    return mean_ds(rows)


def seeds_not_run(table: str, drive: dict, seeds) -> str:
    """The line under a closed-loop table naming, per row, the study seeds (``seeds``; one for
    the predicted route, `bevkit.study.experiment_seeds`) with no result yet."""
    gaps = []
    for exp, (label, _, tables) in EXPERIMENTS.items():
        if table in tables:
            have = {agent_seed(r) for r in drive.get(exp, [])}
            missing = [s for s in experiment_seeds(exp, seeds) if s not in have]
            if missing:
                gaps.append(f"{label}: {', '.join(map(str, missing))}")
    study = ", ".join(map(str, seeds))
    return (f"Seeds not run yet (the study's seeds are {study}; one agent for the predicted "
            "route, as in the thesis): " + ("; ".join(gaps) if gaps else "none") + ".")


def drive_table(table: str, drive: dict, seeds=None) -> str:
    lines = [f"### {TABLE_TITLES[table]}", "",
             "| agents | thesis DS | thesis RC | thesis IS | DS | RC | IS | privileged DS, same "
             "seeds | agents (seeds, episodes) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for exp, (label, thesis, tables) in EXPERIMENTS.items():
        if table not in tables:
            continue
        th = list(thesis) + [None] * (3 - len(thesis))
        rows = drive.get(exp, [])
        cells = [fmt(*mean_std([r["mean"][k] for r in rows])) for k in ("DS", "RC", "IS")]
        same = "-" if exp == "privileged" or not rows else fmt(privileged_same_seeds(drive, exp))
        names = ", ".join(f"{r.get('agent', '?')} ({len(r.get('episodes', []))} ep)"
                          if "episodes" in r else r.get("agent", "?") for r in rows) or "-"
        lines.append(f"| {label} | {_thesis(th[0])} | {_thesis(th[1])} | {_thesis(th[2])} | "
                     + " | ".join(cells) + f" | {same} | {names} |")
    if seeds:
        lines += ["", seeds_not_run(table, drive, seeds)]
    used = models_used(drive, [e for e, (_, _, tables) in EXPERIMENTS.items() if table in tables])
    if used:
        lines += ["", "Perception checkpoints in the loop (from the drive results): "
                  + "; ".join(used) + "."]
    return "\n".join(lines) + "\n"


def models_used(drive: dict, exps: list[str]) -> list[str]:
    """Each perception checkpoint the rows of ``exps`` drove with, once: kind, path, training
    step and git revision, and the agents that used it -- a table can mix checkpoints when some
    rows were driven again after a model was retrained."""
    seen: dict = {}
    for exp in exps:
        for r in drive.get(exp, []):
            for kind, m in sorted((r.get("models") or {}).items()):
                key = (kind, m.get("path"), m.get("step"), m.get("git_revision"))
                seen.setdefault(key, []).append(r.get("agent", "?"))
    return [f"{k} `{p}` (step {st}, git {g}): {', '.join(sorted(set(a)))}"
            for (k, p, st, g), a in seen.items()]


def findings(iou4, iou2, drive) -> list[str]:
    """One line per thesis conclusion: reproduced, not reproduced, or not run."""
    def ds(exp):
        return mean_ds(drive.get(exp, []))

    def paired(exp):
        """(experiment DS, privileged DS over the same seeds, or over all when none match)."""
        d, same = ds(exp), privileged_same_seeds(drive, exp)
        return d, (same if same is not None else ds("privileged"))

    out = []
    if iou2:
        road, lane = (iou2["classes"][c]["iou"] or 0.0 for c in ("road", "lane"))
        ok = road >= THESIS_42["road"] - 0.1 and lane >= THESIS_42["lane"] - 0.1
        out.append(f"Roads and lanes can be segmented from three cameras (thesis road 0.924, lane "
                   f"0.756): {'reproduced' if ok else 'not reproduced'} (bevkit road "
                   f"{road:.3f}, lane {lane:.3f}).")
    else:
        out.append("Roads and lanes can be segmented from three cameras: not run.")
    if iou4:
        ped = iou4["classes"]["pedestrian"]["iou"] or 0.0
        out.append(f"Pedestrians are the hardest class (thesis 0.013): bevkit {ped:.3f}, "
                   f"{'reproduced' if ped == min((r['iou'] or 0) for r in iou4['classes'].values()) else 'not reproduced'}"  # noqa: E501
                   " (lowest of the four classes).")
    r, pr = paired("pred_road_lane")
    pd = paired_differences(drive, "pred_road_lane", "privileged")
    if pd is not None:
        se = f" +- {pd['se']:.3f} (s.e.)" if pd["se"] is not None else ""
        out.append(f"Predicted roads and lanes cost little without fine-tuning (thesis -0.049 "
                   f"DS): {'reproduced' if pd['mean'] >= -0.1 else 'not reproduced'} (bevkit "
                   f"{pd['mean']:+.3f}{se} over {pd['episodes']} paired episodes"
                   f"{apart_note(pd)}).")
    elif pr is not None and r is not None:
        out.append(f"Predicted roads and lanes cost little without fine-tuning (thesis -0.049 "
                   f"DS): {'reproduced' if pr - r <= 0.1 else 'not reproduced'} (bevkit "
                   f"{r - pr:+.3f} against the same seeds' privileged agents).")
    else:
        out.append("Predicted roads and lanes cost little without fine-tuning: not run.")
    n, pn = paired("no_road_lane")
    if pn is not None and n is not None:
        out.append(f"Road and lane channels are not needed (thesis 0.868 without vs 0.778 "
                   f"with): {'reproduced' if n >= pn - 0.05 else 'not reproduced'} (bevkit "
                   f"{n:.3f} vs {pn:.3f}, same seeds).")
    else:
        out.append("Road and lane channels are not needed: not run.")
    # the fine-tuned light agents stand in for the from-scratch row when it is not run
    ft, ft_base = ds("pred_tl_binary_finetuned"), privileged_same_seeds(
        drive, "pred_tl_binary_finetuned", "gt_tl_binary")
    for exp, claim, good in (
            ("target_heatmap", "A target heatmap cannot replace the route (thesis DS 0.018)",
             lambda d, p: d < 0.2),
            ("pred_route", "A predicted route drives worse than the privileged one (thesis "
             "0.484)", lambda d, p: p is not None and d < p - 0.1),
            ("gt_tl_binary", "One binary light channel is enough (thesis 0.747)",
             lambda d, p: p is not None and d >= p - 0.1),
            ("pred_tl_binary", "The predicted binary light channel costs some DS (thesis 0.659)",
             lambda d, p: p is not None and d < p),
            ("tl_flag_measurement", "The light flag in the measurement vector fails (thesis "
             "DS < 0.05)", lambda d, p: d < 0.1)):
        d, p = paired(exp)
        if d is None and exp == "pred_tl_binary" and ft is not None and ft_base is not None:
            out.append(f"{claim}: not run from scratch; fine-tuned from the ground-truth-channel "
                       f"agents, {'reproduced' if ft < ft_base else 'not reproduced'} (bevkit "
                       f"{ft:.3f} vs {ft_base:.3f} with the ground-truth channel, same seeds).")
        elif d is None:
            out.append(f"{claim}: not run.")
        else:
            vs = "" if p is None else f" vs privileged {p:.3f}, same seeds"
            if exp == "target_heatmap":          # how it fails: the thesis' agent left the route
                n, total = episodes_ended_by(drive.get(exp, []), "route_deviation")
                vs += f"; {n} of {total} episodes ended off the route" if total else ""
            out.append(f"{claim}: {'reproduced' if good(d, p) else 'not reproduced'} (bevkit "
                       f"{d:.3f}{vs}).")
    # the frozen swaps (PAIRED), each against the very agents it drives, on their own inputs
    for exp, swap, own in (
            ("pred_route_frozen", "the privileged agents driven with the route model's route",
             "the privileged route, same seeds"),
            ("pred_tl_binary_frozen", "the ground-truth-channel agents driven with the "
             "classifier's channel", "the ground-truth channel")):
        f, pf = same_agents_ds(drive, exp, PAIRED[exp])
        if f is not None:
            holds = sorted({((r.get("models") or {}).get("redlight") or {}).get("hold_s") or 0.0
                            for r in drive.get(exp, [])})
            rule = (f" (the classifier's red held {', '.join(f'{h:g}' for h in holds)} s)"
                    if any(holds) else "")
            out.append(f"Not in the thesis: {swap}{rule}, no fine-tuning: DS {f:.3f} against "
                       f"{pf:.3f} with {own} ({f - pf:+.3f}).")
    return out


# the goals beyond the thesis: (claim, [(experiment, baseline, frozen?)], kind, target).
# "loss": the DS lost against the baseline at most ``target``; "ds": DS at least ``target``.
# Every experiment with results is judged, the thesis' own row first.
GOALS = (
    ("Predicted roads and lanes lose at most 0.05 DS against the privileged agents",
     (("pred_road_lane", "privileged", True),), "loss", 0.05),
    ("The predicted-route agent reaches DS 0.70 (thesis 0.484)",
     (("pred_route", "privileged", False), ("pred_route_frozen", "privileged", True)),
     "ds", 0.70),
    ("The predicted binary light channel reaches DS 0.70 (thesis 0.659)",
     (("pred_tl_binary", "gt_tl_binary", False),
      ("pred_tl_binary_finetuned", "gt_tl_binary", False),
      ("pred_tl_binary_frozen", "gt_tl_binary", True)), "ds", 0.70),
)
INFRACTION_NAMES = {"collision_pedestrian": "pedestrian collisions",
                    "collision_vehicle": "vehicle collisions",
                    "collision_static": "static collisions", "red_light": "red lights",
                    "route_deviation": "route deviations", "blocked": "blocked ends"}


def compared_rows(drive: dict, exp: str, base: str, frozen: bool) -> tuple[list, list]:
    """(``exp``'s rows, ``base``'s rows) that a comparison of the two uses. A frozen swap is
    compared on the agents both drove (an agent without a baseline would weigh on one side
    only); a trained variant keeps all its rows, against ``base``'s agents of the same seeds."""
    rows = drive.get(exp, [])
    if frozen:
        names = {r.get("agent") for r in drive.get(base, [])}
        rows = [r for r in rows if r.get("agent") in names]
        mine = {r.get("agent") for r in rows}
        return rows, [r for r in drive.get(base, []) if r.get("agent") in mine]
    seeds = {agent_seed(r) for r in rows} - {None}
    return rows, [r for r in drive.get(base, []) if agent_seed(r) in seeds]


def pooled_rates(rows: list[dict]) -> dict | None:
    """Infractions per km over all episodes of ``rows`` (counts and km summed), and the mean
    RC; None when the results carry no counts."""
    km = sum(float(r["mean"].get("driven_km") or 0.0) for r in rows)
    if not rows or km <= 0 or any("counts" not in r["mean"] for r in rows):
        return None
    rates = {k: sum(r["mean"]["counts"].get(k, 0) for r in rows) / km for k in INFRACTION_NAMES}
    return {"per_km": rates, "RC": mean_std([r["mean"]["RC"] for r in rows])[0]}


def what_limits(drive: dict, exp: str, base: str, frozen: bool) -> str:
    """The measured differences from the baseline that cost DS: the infraction rates that rose
    (more than 0.05 per km, the two largest) and a lower RC (by more than 0.05)."""
    a_rows, b_rows = compared_rows(drive, exp, base, frozen)
    a, b = pooled_rates(a_rows), pooled_rates(b_rows)
    if a is None or b is None:
        return ""
    rise = sorted(((a["per_km"][k] - b["per_km"][k], k) for k in INFRACTION_NAMES), reverse=True)
    parts = [f"{INFRACTION_NAMES[k]} {a['per_km'][k]:.2f} against {b['per_km'][k]:.2f} per km"
             for d, k in rise[:2] if d > 0.05]
    if a["RC"] < b["RC"] - 0.05:
        parts.append(f"RC {a['RC']:.3f} against {b['RC']:.3f}")
    label = EXPERIMENTS[base][0]
    return (f"; against the {label} agents: " + ", ".join(parts)) if parts else ""


def goal_lines(drive: dict) -> list[str]:
    """One line per goal and experiment: met, or missed by how much and what it costs."""
    out = []
    for claim, candidates, kind, target in GOALS:
        judged = False
        for exp, base, frozen in candidates:
            rows = drive.get(exp, [])
            if not rows:
                continue
            judged = True
            ds = mean_ds(rows)
            a_rows, b_rows = compared_rows(drive, exp, base, frozen)
            b = mean_ds(b_rows)
            if kind == "loss":
                if b is None:
                    out.append(f"{claim}: {EXPERIMENTS[exp][0]}: DS {ds:.3f}, no baseline run.")
                    continue
                ds = mean_ds(a_rows)   # on the same agents
                gap = (b - ds) - target
                got = f"DS {ds:.3f} against {b:.3f}, {ds - b:+.3f}"
            else:
                gap = target - ds
                same = "agents" if frozen else "seeds"
                got = f"DS {ds:.3f}"
                if b is not None and len(a_rows) == len(rows):
                    got += f"; {b:.3f} with the {EXPERIMENTS[base][0]}, same {same}"
                elif b is not None:                 # some agents were not driven on the baseline
                    a_ds = mean_ds(a_rows)
                    got += (f"; on the {len(a_rows)} agent(s) with a baseline run {a_ds:.3f} "
                            f"against {b:.3f} with the {EXPERIMENTS[base][0]}")
            verdict = "met" if gap <= 0 else f"missed by {gap:.3f}"
            why = "" if gap <= 0 else what_limits(drive, exp, base, frozen)
            out.append(f"{claim}: {EXPERIMENTS[exp][0]}, {len(rows)} agent(s): **{verdict}** "
                       f"({got}{why}).")
        if not judged:
            out.append(f"{claim}: not run.")
    return out


def episodes_ended_by(rows: list[dict], reason: str) -> tuple[int, int]:
    """(episodes of ``rows`` that ended for ``reason``, episodes with a recorded ending)."""
    ends = [e.get("end") for r in rows for e in r.get("episodes") or [] if "end" in e]
    return sum(1 for x in ends if x == reason), len(ends)


def same_agents_ds(drive: dict, exp: str, base: str) -> tuple[float | None, float | None]:
    """Mean DS of ``exp`` and of ``base`` over the agents both drove: a frozen swap's own
    baseline (the mean over all of ``base``'s agents would mix in agents never swapped)."""
    a, b = compared_rows(drive, exp, base, frozen=True)
    if not a:
        return None, None
    return mean_ds(a), mean_ds(b)


# experiments that drive the same agents as another one, on the same episodes: a swap of inputs
# without retraining, so the per-episode differences are paired
PAIRED = {"pred_road_lane": "privileged", "pred_route_frozen": "privileged",
          "pred_tl_binary_frozen": "gt_tl_binary"}


def driven_apart(a: dict, b: dict) -> str | None:
    """What two results record differently about how they were driven ("code" or "machine"),
    or None. An agent's episodes change with the machine's floating point, and may with the
    code (docs/rl.md, "Scores and the machine"), so such results are not truly paired. Results
    from before these records (session 26) record neither, and are not flagged among
    themselves."""
    for key, what in (("code_hash", "code"), ("platform", "machine")):
        if (key in a or key in b) and a.get(key) != b.get(key):
            return what
    return None


def paired_differences(drive: dict, exp: str, base: str) -> dict | None:
    """DS of ``exp`` minus ``base`` for the agents in both, episode by episode (matched by
    suite index): mean and standard error over the episodes, each agent's suite mean, and the
    agents whose two results were driven apart (`driven_apart`: agent -> what differs)."""
    a = {r.get("agent"): r for r in drive.get(exp, []) if r.get("episodes")}
    b = {r.get("agent"): r for r in drive.get(base, []) if r.get("episodes")}
    diffs, per_agent, apart = [], {}, {}
    for agent in sorted(set(a) & set(b)):
        eb = {e["index"]: e["DS"] for e in b[agent]["episodes"]}
        d = [e["DS"] - eb[e["index"]] for e in a[agent]["episodes"] if e["index"] in eb]
        if d:
            diffs += d
            per_agent[agent] = sum(d) / len(d)
            if why := driven_apart(a[agent], b[agent]):
                apart[agent] = why
    if not diffs:
        return None
    m, sd = mean_std(diffs)
    se = sd / math.sqrt(len(diffs)) if sd is not None else None
    return {"mean": m, "se": se, "episodes": len(diffs), "per_agent": per_agent,
            "apart": apart}


def apart_note(d: dict) -> str:
    """A caveat for paired figures whose results were driven apart, else ''."""
    if not d.get("apart"):
        return ""
    return ("; driven apart (other " + ", ".join(sorted(set(d["apart"].values()))) + ": "
            + ", ".join(d["apart"]) + "), so not truly paired")


def paired_table(drive: dict) -> str:
    rows = [(exp, base, paired_differences(drive, exp, base)) for exp, base in PAIRED.items()]
    rows = [r for r in rows if r[2]]
    if not rows:
        return ""
    lines = ["### Paired differences (same agents, same episodes)", "",
             "DS with the swapped input minus DS with the input the agents were trained on, "
             "episode by episode; mean +- standard error over the episodes (agents pooled). "
             "Episodes diverge after the first differing action, so single episodes swing "
             "widely; the pooled mean is what bounds a loss.", "",
             "| swap | baseline | episodes | DS difference | per agent |", "|---|---|---|---|---|"]
    notes = []
    for exp, base, d in rows:
        per = ", ".join(f"{k} {v:+.3f}" for k, v in d["per_agent"].items())
        cell = f"{d['mean']:+.3f}" + (f" +- {d['se']:.3f}" if d["se"] is not None else "")
        lines.append(f"| {EXPERIMENTS[exp][0]} | {EXPERIMENTS[base][0]} | {d['episodes']} | "
                     f"{cell} | {per} |")
        if d["apart"]:
            notes.append(f"- {EXPERIMENTS[exp][0]}{apart_note(d)}.")
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


# result folders under drive/ that are not thesis experiments, shown in their own table
REFERENCE_FOLDERS = {"reference": "reference driver", "diagnostic": "diagnostic"}


def reference_table(drive: dict) -> str:
    """The reference drivers (the autopilot that labels the data) and diagnostics (e.g. an
    agent right after its imitation warm start), one row per result file."""
    rows = [(REFERENCE_FOLDERS[exp], r) for exp in REFERENCE_FOLDERS for r in drive.get(exp, [])]
    if not rows:
        return ""
    lines = ["### Reference drivers and diagnostics", "",
             "| kind | agent | suite | episodes | DS | RC | IS |", "|---|---|---|---|---|---|---|"]
    for kind, r in rows:
        m = r["mean"]
        lines.append(f"| {kind} | {r.get('agent', '?')} | {r.get('suite', '?')} | "
                     f"{len(r.get('episodes', []))} | {fmt(m['DS'])} | {fmt(m['RC'])} | "
                     f"{fmt(m['IS'])} |")
    return "\n".join(lines) + "\n"


def _evaluation_table(md: Path, root: Path) -> str:
    """An evaluation's own markdown table, or a pointer to its JSON where the table is absent."""
    return (md.read_text().strip() if md.is_file()
            else f"see {md.with_suffix('.json').relative_to(root)}")


def write_report(root: Path, preset: str = "cpu") -> str:
    """Assemble ``root/README.md`` from the result files under ``root``; returns the text."""
    root = Path(root)
    if not root.is_dir():
        what = "is a file, not a results folder" if root.exists() else "does not exist"
        raise BevkitError(f"'{root}' {what}; run the study first (tools/reproduce.sh) "
                          "or pass the folder that holds its results")
    iou4 = _read(root / "simplebev-4c" / "iou_val.json")
    iou2 = _read(root / "simplebev-2c" / "iou_val.json")
    route = _read(root / "route" / "route_val.json")
    red = _read(root / "redlight" / "redlight_val.json")
    drive = drive_results(root)
    if not any((iou4, iou2, route, red, drive)):     # most likely the wrong folder
        raise BevkitError(f"'{root}' holds no study results (no simplebev-4c/iou_val.json, "
                          "route/, redlight/ or drive/ results); run bevkit study --out there "
                          "first, or pass the folder that holds its results")
    parts = [f"# bevkit study report ({preset} preset)", "",
             "Every bevkit number below was measured by the command named in its section; the "
             "thesis' numbers are beside them. `not run` means no result file was found.", "",
             "## Findings", ""]
    parts += [f"- {line}" for line in findings(iou4, iou2, drive)]
    parts += ["", "## Goals beyond the thesis", "",
              "Each goal judged on every experiment that has results; where one is missed, by "
              "how much, and the infraction rates (pooled over the agents' episodes) and RC that "
              "differ most from the agents it is compared with.", ""]
    parts += [f"- {line}" for line in goal_lines(drive)]
    parts += ["", "## Perception (offline, validation split)", "",
              iou_table(iou4, THESIS_41, "Table 4.1: SimpleBEV, 4 classes"),
              iou_table(iou2, THESIS_42, "Table 4.2: SimpleBEV, 2 classes")]
    for title, res, md in (("Route model", route, root / "route" / "route_val.md"),
                           ("Red-light classifier", red, root / "redlight" / "redlight_val.md")):
        parts += [f"### {title}", ""]
        if res is None:
            parts.append("not run")
        else:    # the evaluation's own table (bevkit eval route / redlight)
            parts.append(_evaluation_table(md, root))
        parts.append("")
    red_test = _read(root / "redlight" / "test" / "redlight_val.json")
    if red_test:
        parts += [f"On a held-out test collection, `{red_test.get('data')}` (an "
                  "evaluation-only dataset, `bevkit collect --val-share 1`), the classifier "
                  f"`{red_test.get('ckpt')}`:", "",
                  _evaluation_table(root / "redlight" / "test" / "redlight_val.md", root), ""]
    parts += ["", "## Closed loop", "",
              "Suite scores are means over the suite's episodes per agent, then mean +- sample "
              "std over agents (seeds).", ""]
    study_seeds = STUDY_PRESETS[preset].seeds if preset in STUDY_PRESETS else None
    for t in TABLE_TITLES:
        parts.append(drive_table(t, drive, study_seeds))
    for extra in (paired_table(drive), reference_table(drive)):
        if extra:
            parts.append(extra)
    suites = sorted({r.get("suite", "?") for rows in drive.values() for r in rows})
    if suites:
        parts.append(f"Suites: {', '.join(suites)}.\n")
    data = _read(root / "dataset.json")
    if data:
        parts += ["## Dataset", "", "```", json.dumps(data, indent=1)[:3000], "```", ""]
    bench = _read(root / "bench_models.json")
    if bench:
        parts += ["## Model runtimes (tools/bench_models.py)", "", "| preset | model | params | "
                  "infer ms/frame | train samples/s |", "|---|---|---|---|---|"]
        for p_name, models in bench.items():
            if p_name == "meta" or not isinstance(models, dict):
                continue
            for m_name, f in models.items():
                if isinstance(f, dict):
                    parts.append(f"| {p_name} | {m_name} | {f.get('params', '-')} | "
                                 f"{f.get('infer_ms', '-')} | {f.get('train_samples_per_s', '-')} |")
        parts.append("")
    figs = sorted(p.relative_to(root) for p in root.rglob("*.png"))
    if figs:
        parts += ["## Figures", ""] + [f"- [{f}]({f})" for f in figs] + [""]
    text = "\n".join(parts).rstrip() + "\n"
    (root / "README.md").write_text(text)
    return text


__all__ = ["EXPERIMENTS", "PAIRED", "THESIS_41", "THESIS_42", "drive_results", "findings",
           "mean_std", "paired_differences", "same_agents_ds", "write_report"]
