"""What happens before a pedestrian collision in the closed loop (issue 8 diagnosis): suite
episodes driven by a frozen agent with an observation pipeline, step by step, with what the
agent's route channel showed beside the ground-truth route.

Per step it records the ego's speed, acceleration and steer actions, its lateral offset and
heading error against the true route (`route_frame`), the route channel's IoU against
the privileged route (1.0 when the pipeline keeps it) and how far left of it the channel lies
3-15 m ahead (``route_left_m``, right negative), the distance along the route to the
nearest on-road pedestrian within the reward's corridor (`hazard_distances`, the hazard the
privileged agent learned to slow for) and the desired speed it implies.

For every pedestrian collision it reports the pedestrian's place in the ego frame at impact,
the speed, and over the ``--window-s`` seconds before: the mean route IoU, the share of steps
in which the pedestrian's BEV cell lay on the agent's route channel and on the true route, the
nearest hazard distance, the mean acceleration action and the speed at the window's start.
Per episode it also summarises *encounters*: steps with an on-road pedestrian within 10 m
ahead on the route (mean and minimum speed there, the share of those steps whose pedestrian
lies on the agent's route channel). Same suite episode, same seed: the scene is the same
until the agents' driving diverges, so two pipelines can be compared episode by episode.

``--drive-on-truth`` removes the divergence: the agent drives on the privileged stack and the
action it would take on the pipeline's observation of the very same state is recorded beside
it (``acc_seen``, ``steer_seen``), so the swap's effect on each decision -- braking for a
pedestrian in particular -- is measured paired, without waiting for rare collisions.

    python tools/collision_trace.py --agent roach-cpu-s0 --obs pred_route --episode 4,8 --json
    python tools/collision_trace.py --agent roach-cpu-s0 --obs pred_route --drive-on-truth --json
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ENCOUNTER_M = 10.0


def _ped_cells(env) -> tuple[np.ndarray, np.ndarray]:
    """(ego-frame xy (n, 2) of every pedestrian, their BEV pixels (n, 2) as int (u, v))."""
    from bevkit.geometry import world_to_ego
    ego = env.world.ego
    xy = world_to_ego(env.world.peds.xy, ego.position, ego.heading) if len(env.world.peds.xy) \
        else np.zeros((0, 2))
    return xy, np.floor(env.grid.ego_to_px(xy) + 0.5).astype(int)


def _on(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Whether each pixel (u, v) lies inside the raster and on ``mask`` (> 0.5)."""
    n = mask.shape[0]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < n) & (uv[:, 1] >= 0) & (uv[:, 1] < n)
    out = np.zeros(len(uv), bool)
    out[ok] = mask[uv[ok, 1], uv[ok, 0]] > 0.5
    return out


def route_left_offset_m(seen: np.ndarray, true: np.ndarray, grid, ahead=(3.0, 15.0)):
    """How far left (m, ego frame; right negative) the route channel's pixels lie of the true
    route's, on average over the BEV rows ``ahead`` metres in front of the ego that hold both
    (None when none does)."""
    v0 = grid.origin_uv[1]
    rows = np.arange(int(v0 - ahead[1] * grid.px_per_m), int(v0 - ahead[0] * grid.px_per_m) + 1)
    cols = np.arange(seen.shape[1])
    diffs = []
    for v in rows:
        if 0 <= v < seen.shape[0] and seen[v].any() and true[v].any():
            diffs.append(cols[true[v]].mean() - cols[seen[v]].mean())   # u grows to the right
    return round(float(np.mean(diffs)) / grid.px_per_m, 3) if diffs else None


def trace_episode(agent_ref: str, obs: str, suite: str, index: int, models=None,
                  max_steps=None, window_s: float = 3.0, drive_on_truth: bool = False) -> dict:
    """One suite episode, per step (module docstring). ``drive_on_truth``: the agent drives on
    the privileged stack (its pipeline must keep the privileged channel names) and the action
    it would take on the pipeline's observation of the same state is recorded beside it
    (``acc_seen``, ``steer_seen``): the swap's effect on the decision, with no divergence."""
    from bevkit.agents import load_agent
    from bevkit.env.roach_env import desired_speed, hazard_distances, route_frame
    from bevkit.eval.drive import start_episode, suite_episodes
    from bevkit.env.pipelines import Pipeline
    from bevkit.render.bev import LAYER_INDEX
    agent = load_agent(agent_ref, obs)
    episode = suite_episodes(suite)[index]
    env, o, info = start_episode(agent, episode, obs, models, max_steps=max_steps)
    ch = env.pipeline.channel_names
    if drive_on_truth and env.pipeline.signature != Pipeline("privileged").signature:
        raise SystemExit(f"--drive-on-truth needs a pipeline with the privileged channels; "
                         f"{obs} has {ch}")
    has_route = "route" in ch
    rows, collisions, done, step = [], [], False, 0
    recent = collections.deque(maxlen=max(1, int(round(window_s / env.cfg.sim.dt))) + 1)
    while not done:
        a_seen = agent.act(o)
        if drive_on_truth:      # the ground-truth stack drives; the swapped one is only asked
            a = agent.act({"bev": (env.history.stack() * 255.0 + 0.5).astype(np.uint8),
                           "measurements": o["measurements"]})
        else:
            a = a_seen
        o, r, term, trunc, info = env.step(a)
        step += 1
        w = env.world
        true_route = env._layers[LAYER_INDEX["route"]] > 0
        seen_route = (o["bev"][ch.index("route")] > 127) if has_route else \
            np.zeros_like(true_route)
        union = (true_route | seen_route).sum()
        ped_xy, ped_uv = _ped_cells(env)
        s_route, lat, herr = route_frame(w)
        hz = hazard_distances(w, s_route)
        near = np.flatnonzero(np.asarray(w.peds.on_road, bool)
                              & (ped_xy[:, 0] > 0) & (np.hypot(*ped_xy.T) < ENCOUNTER_M)) \
            if len(ped_xy) else np.zeros(0, int)
        rows.append({"step": step, "t": round(step * env.cfg.sim.dt, 2),
                     "speed": round(float(w.ego.speed), 3), "acc": round(float(a[0]), 3),
                     "steer": round(float(a[1]), 3),
                     "lat": round(lat, 3), "heading_err": round(herr, 4),
                     "acc_seen": round(float(a_seen[0]), 3),
                     "steer_seen": round(float(a_seen[1]), 3),
                     "route_iou": round(float((true_route & seen_route).sum() / union), 4)
                     if union else 1.0,
                     "route_left_m": route_left_offset_m(seen_route, true_route, env.grid),
                     "ped_d": round(hz["pedestrian"], 2) if np.isfinite(hz["pedestrian"])
                     else None,
                     "v_des": round(desired_speed(hz), 3),
                     "ped_near": int(len(near)),
                     "near_on_seen_route": int(_on(seen_route, ped_uv[near]).any())
                     if len(near) else 0,
                     "near_on_true_route": int(_on(true_route, ped_uv[near]).any())
                     if len(near) else 0,
                     "ped_collision": sum(e["type"] == "collision_pedestrian"
                                          for e in info.get("events", []))})
        recent.append((ped_uv, seen_route, true_route))
        for e in info.get("events", []):
            if e["type"] == "collision_pedestrian":
                k = int(e["other"])
                # where the struck pedestrian stood in each of the window's frames
                cell = [(_on(sr, uv[k:k + 1])[0], _on(tr, uv[k:k + 1])[0])
                        for uv, sr, tr in recent if k < len(uv)]
                collisions.append({"step": step, "t": rows[-1]["t"], "ped": k,
                                   "ego_frame_xy": [round(float(v), 2) for v in ped_xy[k]],
                                   "ped_on_road": bool(np.asarray(w.peds.on_road)[k]),
                                   "speed": rows[-1]["speed"], "lat": rows[-1]["lat"],
                                   "on_seen_route": _mean([c[0] for c in cell]),
                                   "on_true_route": _mean([c[1] for c in cell])})
        done = term or trunc
    return {"agent": agent.name, "obs": obs, "suite": suite, "episode": index,
            "town": episode["town"], "seed": episode["seed"], "dt": env.cfg.sim.dt,
            "steps": rows, "collisions": collisions}


def summarise(tr: dict, window_s: float) -> dict:
    rows = tr["steps"]
    n_win = max(1, int(round(window_s / tr["dt"])))
    out = []
    for c in tr["collisions"]:
        i = c["step"] - 1
        lo = max(0, i - n_win)
        win = rows[lo:i + 1]
        d = [r["ped_d"] for r in win if r["ped_d"] is not None]
        out.append({"t": c["t"], "speed": c["speed"], "lat": c.get("lat"),
                    "max_abs_lat": round(max(abs(r.get("lat", 0.0)) for r in win), 3),
                    "ego_frame_xy": c["ego_frame_xy"],
                    "ped_on_road": c["ped_on_road"],
                    "struck_on_seen_route": c["on_seen_route"],
                    "struck_on_true_route": c["on_true_route"],
                    "speed_at_window_start": win[0]["speed"],
                    "mean_acc": _mean([r["acc"] for r in win]),
                    "mean_route_iou": _mean([r["route_iou"] for r in win]),
                    "near_on_seen_route": _mean([r["near_on_seen_route"] for r in win]),
                    "near_on_true_route": _mean([r["near_on_true_route"] for r in win]),
                    "min_ped_d": min(d) if d else None,
                    "min_v_des": round(min(r["v_des"] for r in win), 3)})
    return {"agent": tr["agent"], "obs": tr["obs"], "episode": tr["episode"],
            "town": tr["town"], "seed": tr["seed"], **row_stats(rows),
            "pedestrian_collisions": out}


def _mean(values, nd: int = 3):
    return round(float(np.mean(values)), nd) if len(values) else None


def row_stats(rows) -> dict:
    """Route IoU, encounters (an on-road pedestrian within 10 m ahead, on the true route) and
    the swap's effect on the acceleration action, over any list of step rows (one episode's,
    or several pooled)."""
    enc = [r for r in rows if r["ped_near"] and r["near_on_true_route"]]
    braking = [r for r in enc if r["acc"] < 0]
    return {"steps": len(rows),
            "mean_route_iou": _mean([r["route_iou"] for r in rows]),
            "encounters": {"steps": len(enc),
                           "mean_speed": _mean([r["speed"] for r in enc]),
                           "mean_route_iou": _mean([r["route_iou"] for r in enc]),
                           "seen_on_route": _mean([r["near_on_seen_route"] for r in enc])},
            "actions": {"mean_abs_acc_change": _mean([abs(r["acc_seen"] - r["acc"])
                                                      for r in rows], 4),
                        "encounter_mean_acc": _mean([r["acc"] for r in enc]),
                        "encounter_mean_acc_seen": _mean([r["acc_seen"] for r in enc]),
                        # of the encounter steps the driving action brakes in, the share in
                        # which the action on the swapped observation brakes too
                        "encounter_brakes": len(braking),
                        "brakes_kept": _mean([r["acc_seen"] < 0 for r in braking])},
            "pedestrian_collision_steps": int(sum(r.get("ped_collision", 0) for r in rows))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agent", required=True)
    p.add_argument("--obs", default="pred_route", help="observation pipeline (default pred_route)")
    p.add_argument("--suite", default="endless-cpu")
    p.add_argument("--episode", default="all",
                   help="suite episode indices, comma-separated (default: all)")
    p.add_argument("--models", help="KIND=PATH,... checkpoints over the defaults")
    p.add_argument("--max-steps", type=int, help="cut each episode short (a smoke run)")
    p.add_argument("--window-s", type=float, default=3.0)
    p.add_argument("--drive-on-truth", action="store_true",
                   help="drive on the privileged stack; record the action on the pipeline's "
                        "observation of the same state beside it")
    p.add_argument("--csv", help="folder for one per-step CSV per episode")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    res, pooled = [], []
    from bevkit.eval.drive import suite_episodes
    n = len(suite_episodes(args.suite))
    for i in (range(n) if args.episode == "all" else (int(x) for x in args.episode.split(","))):
        tr = trace_episode(args.agent, args.obs, args.suite, i, args.models, args.max_steps,
                           args.window_s, args.drive_on_truth)
        if args.csv:
            Path(args.csv).mkdir(parents=True, exist_ok=True)
            how = "-truth-drives" if args.drive_on_truth else ""
            f = Path(args.csv) / f"{tr['agent']}-{args.obs}{how}-ep{i}.csv"
            with open(f, "w", newline="") as fh:
                wr = csv.DictWriter(fh, fieldnames=list(tr["steps"][0]))
                wr.writeheader()
                wr.writerows(tr["steps"])
        s = summarise(tr, args.window_s)
        res.append(s)
        pooled += tr["steps"]
        if not args.json:
            print(f"{s['agent']} {s['obs']} ep {i} {s['town']} seed {s['seed']}: route IoU "
                  f"{s['mean_route_iou']}, {len(s['pedestrian_collisions'])} pedestrian "
                  f"collision(s), encounters {s['encounters']}")
            for c in s["pedestrian_collisions"]:
                print("   ", c)
    out = {"episodes": res, "pooled": row_stats(pooled),
           "pedestrian_collisions": sum(len(s["pedestrian_collisions"]) for s in res)}
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print("pooled:", out["pooled"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
