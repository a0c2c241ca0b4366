"""Why privileged agents hit vehicles (issue 7 diagnosis), in two views.

``collisions``: suite episodes driven by one agent; every vehicle collision is classified by the
other vehicle's place and heading in the ego frame at the hit (`collision_kind`): a rear-end
of a stopped or a moving lead, a crossing vehicle, an oncoming one, a side contact with one
going the same way, or a hit from behind. Beside each: the ego's and the other's speed, and
whether the reward's vehicle hazard (`bevkit.env.roach_env.hazard_distances`, the one that
sets the desired speed) saw a vehicle in the seconds before.

``waiting``: the autopilot drives the suite episodes (the same states for every agent); on the
steps where it waits behind a vehicle (ego below 0.5 m/s, the reward's vehicle hazard closer
than its d0 of 8 m, so the desired speed is 0) each agent's acceleration Beta on the very same
observation: its concentration alpha + beta (the warm start's imitation target has 20; near 2
it is flat), its mode (the action an evaluation takes) and the share of those steps in which
the mode throttles. A flat Beta there has a mode that swings with tiny changes of alpha and
beta, so the frozen agent creeps into the car it waits behind while the sampling policy of
training, whose mean is near 0, does not (reports/cpu/roach.md, session 28).

    python tools/vehicle_conflicts.py collisions --agent roach-cpu-s1 --episodes 12 --json
    python tools/vehicle_conflicts.py waiting --agent roach-cpu-s0 --agent roach-cpu-s1 --json
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WAIT_SPEED = 0.5           # m/s: the ego counts as waiting below this
LOOKBACK_S = 2.0           # seconds before a collision searched for a vehicle hazard
KINDS = ("rear-end, lead stopped", "rear-end, lead moving", "crossing", "oncoming",
         "side, same direction", "hit from behind")


def collision_kind(x: float, y: float, rel_heading: float, other_speed: float) -> str:
    """The kind of a vehicle collision from the other vehicle's centre (x forward, y left, m)
    and heading (radians, relative to the ego's) in the ego frame, and its speed (m/s)."""
    from bevkit.geometry import wrap_angle
    h = abs(math.degrees(float(wrap_angle(rel_heading))))
    if x < -1.0:
        return "hit from behind"
    if h < 30.0:
        if abs(y) < 1.5:
            return "rear-end, lead stopped" if other_speed < 0.3 else "rear-end, lead moving"
        return "side, same direction"
    return "oncoming" if h > 150.0 else "crossing"


def _ego_frame(world, k: int) -> tuple[float, float, float]:
    """Vehicle ``k``'s centre (x, y, m) and heading (radians, wrapped) in the ego frame."""
    from bevkit.geometry import world_to_ego, wrap_angle
    ego = world.ego
    x, y = world_to_ego(world.traffic.xy[k:k + 1], ego.position, ego.heading)[0]
    return float(x), float(y), float(wrap_angle(world.traffic.yaw[k] - ego.heading))


def select_episodes(suite: str, first: int, seconds: float | None = None,
                    index: int | None = None) -> list[dict]:
    """The suite's first ``first`` episodes (or only episode ``index``), each cut to ``seconds``
    when given (endless suites only)."""
    from bevkit import BevkitError
    from bevkit.eval.drive import suite_episodes
    eps = suite_episodes(suite)
    eps = eps[index:index + 1] if index is not None else eps[:first]
    if not eps:
        raise BevkitError(f"{suite} has no episode {index}: it has {len(suite_episodes(suite))}")
    if seconds is not None:
        if any(ep["route_mode"] != "endless" for ep in eps):
            raise BevkitError(f"--seconds cuts endless episodes; {suite} drives routes, whose "
                              f"length is the route's: drop --seconds")
        eps = [{**ep, "duration_s": float(seconds)} for ep in eps]
    return eps


def collisions(agent_ref: str, episodes: list[dict], obs: str = "privileged",
               models=None) -> dict:
    """Every vehicle collision of ``agent_ref`` on the suite ``episodes``."""
    from bevkit.agents import load_agent
    from bevkit.env.roach_env import hazard_distances
    from bevkit.eval.drive import drive_loop, start_episode
    agent = load_agent(agent_ref, obs)
    rows, km = [], 0.0
    for ep in episodes:
        env, o, info = start_episode(agent, ep, obs, models)
        seen = collections.deque(maxlen=int(round(LOOKBACK_S / env.cfg.sim.dt)) + 1)

        def on_step(a, info):
            w = env.world
            seen.append(math.isfinite(hazard_distances(w)["vehicle"]))
            for e in info.get("events", []):
                if e["type"] != "collision_vehicle":
                    continue
                k = int(e["other"])
                x, y, rel = _ego_frame(w, k)
                v_other = float(w.traffic.speed[k])
                rows.append({"town": ep["town"], "seed": ep["seed"], "t": e["t"],
                             "kind": collision_kind(x, y, rel, v_other),
                             "x": round(x, 2), "y": round(y, 2),
                             "rel_heading_deg": round(math.degrees(rel)),
                             "ego_speed": round(float(w.ego.speed), 2),
                             "other_speed": round(v_other, 2),
                             "hazard_seen": any(seen)})

        act = lambda o, info: agent.act(o)      # noqa: E731
        _, info, _, _ = drive_loop(env, o, info, act, on_step)
        km += info["route_completed_m"] / 1000.0
    kinds = collections.Counter(r["kind"] for r in rows)
    return {"agent": agent.name, "episodes": len(episodes), "km": round(km, 3),
            "collisions": len(rows), "per_km": round(len(rows) / max(km, 1e-9), 3),
            "kinds": {k: kinds.get(k, 0) for k in KINDS},
            "hazard_seen": {k: sum(r["hazard_seen"] for r in rows if r["kind"] == k)
                            for k in KINDS},
            "rows": rows}


def waiting(agent_refs: list[str], episodes: list[dict], obs: str = "privileged") -> dict:
    """Each agent's acceleration Beta on the states of the suite ``episodes`` where the
    autopilot waits behind a vehicle (module docstring)."""
    import torch
    from bevkit import BevkitError
    from bevkit.agents import load_agent
    from bevkit.env.roach_env import D0_VEHICLE, hazard_distances
    from bevkit.eval.drive import drive_loop, start_episode
    from bevkit.models.roach_policy import beta_mode
    torch.set_num_threads(1)
    agent_refs = list(dict.fromkeys(agent_refs))
    agents = [load_agent(a, obs) for a in agent_refs]
    autopilot = load_agent("autopilot")
    for ag in agents:
        if ag.env_preset != autopilot.env_preset:
            raise BevkitError(f"agent '{ag.name}' drives the {ag.env_preset} preset's BEV; the "
                              f"autopilot's states are the {autopilot.env_preset} preset's: "
                              f"compare {autopilot.env_preset} agents only")
    # keyed by the reference given: two folders of one run (agent/, agent-best/) share a name
    seen = {ref: [] for ref in agent_refs}    # (alpha + beta, mode action, mean action)
    expert = []
    for ep in episodes:
        env, o, info = start_episode(autopilot, ep, obs, expert=True)
        last = {"o": o}

        def act(o, info):
            last["o"] = o
            return np.asarray(info["expert_action"], np.float32)

        def on_step(a, info):
            w = env.world
            if w.ego.speed >= WAIT_SPEED or hazard_distances(w)["vehicle"] >= D0_VEHICLE:
                return
            ob = last["o"]       # what the agents would have seen when the autopilot acted
            bev = torch.as_tensor(np.asarray(ob["bev"]))[None]
            meas = torch.as_tensor(np.asarray(ob["measurements"], np.float32))[None]
            expert.append(float(a[0]))
            with torch.no_grad():
                for ref, ag in zip(agent_refs, agents):
                    al, be, _ = ag.policy(bev, meas)
                    mode = float(beta_mode(al, be)[0, 0])
                    al, be = float(al[0, 0]), float(be[0, 0])
                    seen[ref].append((al + be, 2 * mode - 1, 2 * al / (al + be) - 1))

        drive_loop(env, o, info, act, on_step)
    out = {"episodes": len(episodes), "states": len(expert),
           "autopilot_mean_acc": round(float(np.mean(expert)), 3) if expert else None,
           "agents": {}}
    for name, rows in seen.items():
        r = np.asarray(rows).reshape(-1, 3)
        out["agents"][name] = {
            "concentration_median": round(float(np.median(r[:, 0])), 2) if len(r) else None,
            "mode_median": round(float(np.median(r[:, 1])), 3) if len(r) else None,
            "mean_median": round(float(np.median(r[:, 2])), 3) if len(r) else None,
            "mode_throttles": round(float(np.mean(r[:, 1] > 0)), 3) if len(r) else None,
            "mode_throttles_over_0.3": round(float(np.mean(r[:, 1] > 0.3)), 3)
            if len(r) else None}
    return out


def markdown(res: dict) -> str:
    if "agents" in res:
        lines = [f"{res['states']} waiting steps on {res['episodes']} episodes of "
                 f"{res.get('suite', 'the suite')} (the autopilot's mean acceleration there: "
                 f"{res['autopilot_mean_acc']})", "",
                 "| agent | alpha + beta (median) | mode (median) | mean (median) | "
                 "mode throttles | mode > 0.3 |", "|---|---|---|---|---|---|"]
        for name, a in res["agents"].items():
            lines.append(f"| {name} | {a['concentration_median']} | {a['mode_median']} | "
                         f"{a['mean_median']} | {a['mode_throttles']} | "
                         f"{a['mode_throttles_over_0.3']} |")
        return "\n".join(lines)
    lines = [f"{res['agent']}: {res['collisions']} vehicle collisions in {res['km']} km "
             f"({res['per_km']} per km), {res['episodes']} episodes of "
             f"{res.get('suite', 'the suite')}", "",
             "| kind | collisions | the reward's vehicle hazard saw one before |", "|---|---|---|"]
    for k in KINDS:
        lines.append(f"| {k} | {res['kinds'][k]} | {res['hazard_seen'][k]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from bevkit import BevkitError
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("view", choices=("collisions", "waiting"))
    p.add_argument("--agent", action="append", required=True,
                   help="agent name or folder (repeat for several with 'waiting')")
    p.add_argument("--suite", default="endless-cpu-x3")
    p.add_argument("--episodes", type=int, default=12, help="the suite's first N episodes")
    p.add_argument("--index", type=int, help="only this episode of the suite")
    p.add_argument("--seconds", type=float, help="cut each (endless) episode to this long")
    p.add_argument("--obs", default="privileged")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        eps = select_episodes(args.suite, args.episodes, args.seconds, args.index)
        if args.view == "collisions":
            if len(args.agent) != 1:
                raise BevkitError("'collisions' drives one agent: give --agent once")
            res = collisions(args.agent[0], eps, args.obs)
        else:
            res = waiting(args.agent, eps, args.obs)
    except BevkitError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res["suite"] = args.suite
    print(json.dumps(res, indent=1) if args.json else markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
