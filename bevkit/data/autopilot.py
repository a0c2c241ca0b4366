"""The privileged expert that drives data collection (SPEC 9).

`Autopilot` wraps `bevkit.sim.follower.RouteFollower` (pure pursuit on the dense route, speed
tracking with a slow-down for curves, stops for red/yellow lights, vehicles and pedestrians
ahead, waits at junction mouths while a crossing connector is held). It sees the privileged
world state; its clean action is the dataset's label.

`measure()` is the acceptance check of issue 4: clean (no-noise) episodes per town, counting
those that drive their whole duration with no infraction at all::

    python -m bevkit.data.autopilot --towns Town01-Town06 --episodes 10 --seconds 300 [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from bevkit.config import Config, get_config
from bevkit.sim.ego import Control
from bevkit.sim.follower import RouteFollower

INFRACTIONS = ("collision_vehicle", "collision_pedestrian", "collision_static", "red_light",
               "outside_route_lanes", "route_deviation", "blocked")


class Autopilot:
    """Privileged expert: `autopilot(world) -> Control` (clipped to the valid ranges)."""

    def __init__(self, cfg: Config | None = None, target_speed: float | None = None):
        cfg = cfg or get_config("cpu")
        self.target_speed = float(target_speed if target_speed is not None
                                  else cfg.sim.target_speed_mps)
        self.follower = RouteFollower(self.target_speed)

    def __call__(self, world) -> Control:
        return self.follower(world).clipped()


@dataclass
class EpisodeResult:
    town: str
    seed: int
    seconds: float
    route_m: float
    events: dict = field(default_factory=dict)
    first: dict | None = None

    @property
    def clean(self) -> bool:
        return not any(self.events.get(k, 0) for k in INFRACTIONS)


def run_clean_episode(town: str, seed: int, seconds: float, cfg: Config | None = None
                      ) -> EpisodeResult:
    """One clean (no perturbation) episode of the autopilot in endless mode, training traffic."""
    from bevkit.sim.world import World
    cfg = cfg or get_config("cpu")
    world = World(town, cfg, seed=seed, training=True)
    pilot = Autopilot(cfg)
    counts: Counter = Counter()
    first = None
    for _ in range(int(round(seconds / cfg.sim.dt))):
        for e in world.step(pilot(world)):
            counts[e["type"]] += 1
            if first is None and e["type"] in INFRACTIONS:
                first = dict(e, ego_speed=round(float(world.ego.speed), 2))
    return EpisodeResult(town, seed, seconds, world.route_completed_m, dict(counts), first)


def episode_seed(seed: int, town: str, k: int) -> int:
    return int(np.random.SeedSequence([seed, int(town[-2:]), k, 404]).generate_state(1)[0])


def measure(towns: list[str], episodes: int, seconds: float, seed: int = 0,
            cfg: Config | None = None, log=None) -> dict:
    """Per town: episodes, share clean (no infraction), metres driven, infractions by type."""
    out = {}
    for town in towns:
        res = []
        for k in range(episodes):
            t0 = time.perf_counter()
            r = run_clean_episode(town, episode_seed(seed, town, k), seconds, cfg)
            res.append(r)
            if log:
                log(f"{town} ep {k} seed {r.seed}: {r.route_m:.0f} m, events {r.events}, "
                    f"first {r.first} ({time.perf_counter() - t0:.1f} s)")
        ev: Counter = Counter()
        for r in res:
            ev.update({k: v for k, v in r.events.items() if k in INFRACTIONS})
        out[town] = {
            "episodes": len(res), "clean": sum(r.clean for r in res),
            "clean_share": sum(r.clean for r in res) / max(1, len(res)),
            "km": sum(r.route_m for r in res) / 1000.0,
            "infractions": dict(ev),
            "failures": [{"seed": r.seed, "first": r.first} for r in res if not r.clean]}
    return out


def table(results: dict, seconds: float) -> str:
    rows = ["| town | episodes | completed, no infraction | km driven | infractions |",
            "|---|---|---|---|---|"]
    tot_e = tot_c = 0
    tot_km = 0.0
    for town, r in results.items():
        inf = ", ".join(f"{k} {v}" for k, v in sorted(r["infractions"].items())) or "none"
        rows.append(f"| {town} | {r['episodes']} | {r['clean']} ({100 * r['clean_share']:.0f} %) "
                    f"| {r['km']:.1f} | {inf} |")
        tot_e += r["episodes"]
        tot_c += r["clean"]
        tot_km += r["km"]
    rows.append(f"| all | {tot_e} | {tot_c} ({100 * tot_c / max(1, tot_e):.0f} %) | "
                f"{tot_km:.1f} | |")
    return "\n".join(rows) + f"\n\n(clean episodes of {seconds:.0f} s, endless routes, " \
                             "training traffic density)"


def main(argv=None) -> int:
    from bevkit.sim.layouts import parse_towns
    ap = argparse.ArgumentParser(description="measure the autopilot on clean episodes")
    ap.add_argument("--towns", default="Town01-Town06")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = measure(parse_towns(a.towns), a.episodes, a.seconds, a.seed, get_config(a.preset),
                  log=lambda s: print(s, file=sys.stderr, flush=True))
    print(json.dumps(res, indent=2) if a.json else table(res, a.seconds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
