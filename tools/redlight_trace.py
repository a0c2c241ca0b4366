"""Where the predicted light channel fails in the closed loop (issue 8 diagnosis): one suite
episode driven with ``--obs pred_tl_binary``, step by step, the simulator's red-light label
("affected by a red light", the stop-zone rule the dataset records) beside the classifier's
probability, its raw decision (``raw``: probability >= threshold) and the channel the agent
sees (``channel``: the raw decision held for the checkpoint's ``hold_s``, the same when 0).

For every stretch in which the label is on (the ego inside a red light's stop zone) it prints
the classifier's onset lag (steps from the label's first step to the first step the channel is
on), the ego's speed at the label's onset and whether a red-light infraction followed; and the
channel's false-on steps outside any stretch. ``--csv`` writes the per-step trace.

    python tools/redlight_trace.py --agent gt-tl-binary-cpu-s2 --episode 0,4 --json
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def trace_episode(agent_ref: str, suite: str, index: int, models=None, max_steps=None) -> dict:
    from bevkit.agents import load_agent
    from bevkit.eval.drive import start_episode, suite_episodes
    obs = "pred_tl_binary"
    agent = load_agent(agent_ref, obs)
    episode = suite_episodes(suite)[index]
    env, o, info = start_episode(agent, episode, obs, models, max_steps=max_steps)
    rows, done, step = [], False, 0
    while not done:
        a = agent.act(o)
        o, r, term, trunc, info = env.step(a)
        step += 1
        rows.append({"step": step, "t": round(step * env.cfg.sim.dt, 2),
                     "speed": round(float(env.world.ego.speed), 3),
                     "label": int(env.world.affected_by_red()),
                     "prob": round(env.perception.red_light_probability(), 4),
                     "channel": int(env.perception.red_light()),
                     "raw": int(env.perception.red_light_raw()),     # before the hold
                     "acc": round(float(a[0]), 3),
                     "red_light_event": int(any(e["type"] == "red_light"
                                                for e in info.get("events", [])))})
        done = term or trunc
    return {"agent": agent.name, "suite": suite, "episode": index, "town": episode["town"],
            "seed": episode["seed"], "hold_s": env.perception.rl_hold_s, "steps": rows}


def stretches(rows) -> list[dict]:
    """The label's on-stretches: onset lag of the channel, speed at onset, infraction after."""
    label = np.array([r["label"] for r in rows])
    chan = np.array([r["channel"] for r in rows])
    event = np.array([r["red_light_event"] for r in rows])
    out = []
    i = 0
    while i < len(rows):
        if not label[i]:
            i += 1
            continue
        j = i
        while j < len(rows) and label[j]:
            j += 1
        on = np.flatnonzero(chan[i:j])
        after = event[i:min(len(rows), j + 3)].any()   # the run is counted when the line is crossed
        out.append({"start_step": rows[i]["step"], "steps": int(j - i),
                    "speed_at_onset": rows[i]["speed"],
                    "channel_lag_steps": int(on[0]) if len(on) else None,
                    "channel_on_share": round(float(chan[i:j].mean()), 3),
                    # the channel from 10 steps before the stretch to 5 after ('|' its edges)
                    "channel": "".join(map(str, chan[max(0, i - 10):i])) + "|" + "".join(
                        map(str, chan[i:j])) + "|" + "".join(map(str, chan[j:j + 5])),
                    "speeds": [round(float(v), 1) for v in
                               [rows[k]["speed"] for k in range(i, j, max(1, (j - i) // 8))]],
                    "red_light_run": bool(after)})
        i = j
    return out


def summary(tr: dict) -> dict:
    rows = tr["steps"]
    label = np.array([r["label"] for r in rows], bool)
    chan = np.array([r["channel"] for r in rows], bool)
    st = stretches(rows)
    return {k: tr[k] for k in ("agent", "suite", "episode", "town", "seed")} | {
        "steps": len(rows), "label_steps": int(label.sum()),
        "false_on_steps": int((chan & ~label).sum()),
        "missed_steps": int((label & ~chan).sum()),
        "red_light_events": int(sum(r["red_light_event"] for r in rows)),
        "stretches": st}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agent", required=True)
    p.add_argument("--suite", default="endless-cpu")
    p.add_argument("--episode", default="0", help="suite indices, comma-separated")
    p.add_argument("--models", default=None, help="KIND=PATH,... (default: the checkpoints)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--csv", default=None, help="write the per-step trace here (one episode)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from bevkit.env.perception import parse_models
    models = parse_models(a.models) if a.models else None
    results = []
    for index in [int(x) for x in a.episode.split(",") if x]:
        tr = trace_episode(a.agent, a.suite, index, models, a.max_steps)
        if a.csv:
            with open(a.csv, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(tr["steps"][0]))
                w.writeheader()
                w.writerows(tr["steps"])
        s = summary(tr)
        results.append(s)
        if not a.json:
            print(f"episode {index} ({s['town']}): {s['label_steps']} label steps, "
                  f"{s['missed_steps']} missed, {s['false_on_steps']} false-on, "
                  f"{s['red_light_events']} red-light runs")
            for x in s["stretches"]:
                print(f"  step {x['start_step']}: {x['steps']} steps, onset speed "
                      f"{x['speed_at_onset']:.1f} m/s, channel lag {x['channel_lag_steps']}, "
                      f"on {x['channel_on_share']:.2f}, run {x['red_light_run']}")
    if a.json:
        print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
