"""Environment and training-loop speed (issue 7). Prints one JSON object with --json.

env_steps_per_s: `RoachEnv` (cpu preset: 96 px BEV, no cameras), Town03 with 60 vehicles and
100 pedestrians, one core; actions from the route follower (its time excluded), resets included
when an episode ends. ppo_steps_per_s: the whole PPO loop (rollout + update) at the cpu preset,
two updates of 1024 steps, one torch thread, the encoder trained channels-last as the preset
does; env_share is the share of that time spent in env.step. The same loop in the default
memory layout is the baseline (ppo_steps_per_s_contiguous, ppo_channels_last_speedup).
``--ppo-threads 1,2`` also times the loop at each thread count, with the speed-up over one
thread. highway_env_steps_per_s: stock highway-env `intersection-v1` with its default config
(random actions), in the same run. Each figure is given per wall-clock second and per CPU
second of this process (the latter is what one free core would give when the machine is busy).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

BLOCK = 100   # steps per block for the block statistics


def bench_env(steps: int, digest: bool = False) -> dict:
    """``digest``: also a SHA-256 of every observation, reward, info and world state of the run
    (outside the timed calls), so that two checkouts can be compared for identical bytes."""
    from bevkit.env.roach_env import RoachEnv
    from bevkit.sim.follower import RouteFollower
    env = RoachEnv(preset="cpu", towns=["Town03"],
                   overrides=["sim.vehicles=60", "sim.pedestrians=100"])
    env.reset(seed=0)
    f = RouteFollower()
    h = hashlib.sha256()
    resets, total, cpu = 0, 0.0, 0.0
    blocks = np.zeros((steps + BLOCK - 1) // BLOCK)   # CPU seconds of each block of steps
    for i in range(steps + 20):
        c = f(env.world)
        a = np.array([c.throttle if c.throttle > 0 else -c.brake, c.steer], np.float32)
        t0, p0 = time.perf_counter(), time.process_time()
        obs, r, term, trunc, info = env.step(a)
        if term or trunc:
            env.reset()
            resets += 1
        if i >= 20:
            total += time.perf_counter() - t0
            cpu += time.process_time() - p0
            blocks[(i - 20) // BLOCK] += time.process_time() - p0
        if digest:
            for x in (obs["bev"], obs["measurements"], np.float64(r)):
                h.update(np.ascontiguousarray(x).tobytes())
            h.update(repr(sorted((k, str(v)) for k, v in info.items())).encode())
            h.update(env.world.state_hash().encode())
    per_step = blocks[:steps // BLOCK] / BLOCK * 1e3
    return {"env_steps_per_s": round(steps / total, 1), "env_ms_per_step": round(
        total / steps * 1e3, 3), "env_steps_per_cpu_s": round(steps / max(cpu, 1e-9), 1),
        # the same steps in every run (the simulation is deterministic), so the median block
        # is a figure that bursts of other work on the machine move less than the mean
        "env_cpu_ms_per_step_median_block": round(float(np.median(per_step)), 3)
        if len(per_step) else None,
        "env_cpu_ms_per_step_best_block": round(float(per_step.min()), 3)
        if len(per_step) else None,
        "env_resets": resets, **({"env_digest": h.hexdigest()} if digest else {})}


def bench_ppo(updates: int, threads: int = 1, channels_last: bool = True) -> dict:
    import torch
    from bevkit.train.ppo import get_ppo_config, train
    # the trainer sets the thread count
    ppo = get_ppo_config("cpu", torch_threads=threads, channels_last=channels_last)
    ppo.total_steps = updates * ppo.n_steps * ppo.n_envs
    ppo.max_minutes = 0.0
    ppo.eval_every = 0
    ppo.bc_steps = 0      # the PPO loop as trained (imitation KL included), not the warm start
    p0 = time.process_time()
    with tempfile.TemporaryDirectory() as d:
        s = train(ppo, seed=0, out=d, progress=False)
    cpu = time.process_time() - p0
    torch.set_num_threads(1)
    return {"ppo_steps_per_s": round(s["steps_per_s"], 1), "ppo_env_share": round(
        s["env_share"], 3), "ppo_steps": s["global_step"],
        "ppo_steps_per_cpu_s": round(s["global_step"] / max(cpu, 1e-9), 1)}


def bench_ppo_threads(updates: int, threads: list[int], one_thread: float) -> dict:
    """The PPO loop at each torch thread count, and each one's speed over one thread's
    (``one_thread``, the run's own `bench_ppo` figure): does a second core help the loop
    (`--hp torch_threads=N`)?"""
    runs = {1: one_thread, **{n: bench_ppo(updates, n)["ppo_steps_per_s"]
                              for n in sorted(set(threads) - {1})}}
    return {"ppo_steps_per_s_by_threads": runs,
            "ppo_speedup_by_threads": {n: round(v / runs[1], 3) for n, v in runs.items()}}


def bench_highway_env(steps: int) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401
    env = gym.make("intersection-v1")
    env.reset(seed=0)
    env.action_space.seed(0)
    t0, p0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    dt, cpu = time.perf_counter() - t0, time.process_time() - p0
    return {"highway_env_steps_per_s": round(steps / dt, 1),
            "highway_env_steps_per_cpu_s": round(steps / max(cpu, 1e-9), 1)}


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--highway-steps", type=int, default=200)
    ap.add_argument("--env-only", action="store_true",
                    help="time the environment alone (no PPO loop, no highway-env): for "
                         "alternating runs of two checkouts")
    ap.add_argument("--digest", action="store_true",
                    help="also print a SHA-256 of every observation, reward, info and world "
                         "state of the env run (two checkouts should agree)")
    ap.add_argument("--ppo-threads", metavar="N,N",
                    help="also time the PPO loop at these torch thread counts, with the "
                         "speed-up over one thread (e.g. 1,2)")
    args = ap.parse_args()
    try:
        threads = [int(n) for n in args.ppo_threads.split(",")] if args.ppo_threads else []
    except ValueError:
        ap.error(f"--ppo-threads: expected thread counts such as 1,2, got {args.ppo_threads!r}")
    if any(n < 1 for n in threads):
        ap.error("--ppo-threads: thread counts start at 1")
    from bevkit.agents import git_revision
    out = {"code": git_revision(), "preset": "cpu", "town": "Town03", "vehicles": 60,
           "pedestrians": 100}
    out.update(bench_env(args.steps, args.digest))
    if args.env_only:
        print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
        return
    out.update(bench_ppo(args.updates))
    # the baseline: the same loop with the encoder in the default memory layout
    base = bench_ppo(args.updates, channels_last=False)
    out["ppo_steps_per_s_contiguous"] = base["ppo_steps_per_s"]
    out["ppo_env_share_contiguous"] = base["ppo_env_share"]
    out["ppo_channels_last_speedup"] = round(out["ppo_steps_per_s"] / base["ppo_steps_per_s"], 3)
    if threads:
        out.update(bench_ppo_threads(args.updates, threads, out["ppo_steps_per_s"]))
    out.update(bench_highway_env(args.highway_steps))
    out["load_average_1min"] = round(os.getloadavg()[0], 2)   # other work on the machine
    out["cpus"] = os.cpu_count()
    print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))


if __name__ == "__main__":
    main()
