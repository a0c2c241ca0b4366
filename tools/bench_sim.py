"""World-step benchmark (issue: foundation). Prints one JSON object.

world_step_ms: bevkit's World.step with 60 NPC vehicles and 100 pedestrians (ego driven by the
route follower, follower time excluded); world_step_cpu_ms is the same in process CPU time,
which a busy machine inflates less than wall time. highway_env_step_ms: stock highway-env
`road.act(); road.step(dt)` with 60 IDMVehicles on the same RoadNetwork, same run. bev_ms: the
privileged BEV layers per preset. Single thread.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import cv2  # noqa: E402


def bench_world(town: str, steps: int) -> tuple[float, float, object]:
    from bevkit.config import get_config
    from bevkit.sim.follower import RouteFollower
    from bevkit.sim.world import World
    cfg = get_config("cpu", ["sim.vehicles=60", "sim.pedestrians=100"])
    w = World(town, cfg, seed=0)
    f = RouteFollower()
    for _ in range(20):
        w.step(f(w))
    total = cpu = 0.0
    for _ in range(steps):
        u = f(w)
        t0, c0 = time.perf_counter(), time.process_time()
        w.step(u)
        total += time.perf_counter() - t0
        cpu += time.process_time() - c0
    return total / steps * 1e3, cpu / steps * 1e3, w


def bench_highway_env(world, steps: int) -> float:
    from highway_env.road.road import Road
    from highway_env.vehicle.behavior import IDMVehicle
    town = world.town
    road = Road(network=town.network, vehicles=[], np_random=np.random.RandomState(0))
    tr = world.traffic
    for lane, s, v in zip(tr.lane, tr.s, tr.speed):
        veh = IDMVehicle.make_on_lane(road, town.lanes.index[lane], float(s), float(v))
        road.vehicles.append(veh)
    dt = world.dt
    for _ in range(3):
        road.act()
        road.step(dt)
    t0 = time.perf_counter()
    for _ in range(steps):
        road.act()
        road.step(dt)
    return (time.perf_counter() - t0) / steps * 1e3


def bench_bev(world, frames: int) -> dict:
    from bevkit.geometry import BevGrid
    from bevkit.render.bev import BevRenderer
    from bevkit.config import get_config
    out = {}
    snaps = []
    for _ in range(frames):
        world.step(__import__("bevkit.sim.follower", fromlist=["x"]).RouteFollower()(world))
        snaps.append(world.snapshot())
    for preset in ("paper", "cpu", "tiny"):
        cfg = get_config(preset)
        r = BevRenderer(world.town, BevGrid(cfg.bev.size_px, cfg.bev.px_per_m))
        r.layers(snaps[0])
        t0 = time.perf_counter()
        for s in snaps:
            r.layers(s)
        out[preset] = round((time.perf_counter() - t0) / len(snaps) * 1e3, 4)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--town", default="Town03")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--hw-steps", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    ms, cpu_ms, world = bench_world(args.town, args.steps)
    hw = bench_highway_env(world, args.hw_steps)
    res = {"town": args.town, "vehicles": int(len(world.traffic.s)),
           "pedestrians": int(len(world.peds.xy)), "world_step_ms": round(ms, 4),
           "world_step_cpu_ms": round(cpu_ms, 4),
           "highway_env_step_ms": round(hw, 4), "speedup_vs_highway_env": round(hw / ms, 1),
           "bev_ms": bench_bev(world, 100)}
    print(json.dumps(res) if args.json else json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
