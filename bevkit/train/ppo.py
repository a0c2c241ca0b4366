"""PPO for the privileged ROACH agent (SPEC 12), the whole algorithm in one module (CleanRL style).

Per update: a rollout of ``n_steps`` steps in each of ``n_envs`` environments (gymnasium vector
env, same-step autoreset), GAE(gamma, lambda), advantages normalised over the rollout, then
``n_epochs`` passes of minibatches of ``batch_size`` with

    loss = clipped policy loss - ent_coef * entropy + vf_coef * 0.5 (V - R)^2
           + explore_coef * exploration loss

The exploration loss (ROACH): for the ``explore_steps`` (100) steps up to and including a
termination, KL(prior || policy) per action dimension -- acceleration prior Beta(2.5, 1) ("go")
after being blocked, Beta(1, 1.5) ("stop") after a collision, a red-light run or a pedestrian in
the ego's BEV footprint; steer prior Beta(1, 1) after leaving the route. The KL is averaged over
the whole minibatch (unmarked steps contribute 0). Only steps of the current rollout can be marked
(ROACH has the same limit).

KL early stop: per epoch, the mean approximate KL ((r - 1) - log r) of the minibatches; above
``kl_stop_factor x target_kl`` the epoch loop stops; after ``lr_halve_after`` such stops the
learning rate halves (and the count restarts). Actions are stored as the Beta sample x in (0, 1).
Truncations (none in training: no time limit) are treated as terminations.

Hyper-parameters: one dataclass per preset (`PRESETS`): ``paper`` = ROACH, ``cpu`` = tuned to
finish on 2 cores within ``max_minutes``, ``tiny`` = a few updates for tests.

Imitation warm start (``bc_steps > 0``, the cpu preset; not in ROACH, which trains 10 M steps from
scratch): before PPO, ``bc_rounds`` rounds of DAgger. Round r drives the vector env for ``bc_steps /
bc_rounds`` steps, executing per step the autopilot's action with probability ``bc_beta ** r``
(round 0: the expert only) and the policy's sample otherwise; every visited state is labelled with
the autopilot's action (``RoachEnv(expert=True)`` puts it in the info), and after each round the
policy is fitted to all labels so far for ``bc_epochs`` passes: KL(target || policy) per action
dimension, where the target is the Beta whose mode is the expert's x = (a + 1) / 2 (clamped to
[0.01, 0.99]) and whose concentration alpha + beta is ``bc_concentration``, plus the value loss on
the rounds' discounted returns (scaled by their variance), so PPO starts from a driver and a critic.
Why not the plain log-likelihood of x: with deterministic labels its optimum is an infinitely peaked
Beta, and on the way one concentration is driven into softplus's flat region (alpha or beta stuck at
1, where the mode sits at an end of the range); the KL to a fixed-width target has its optimum at
the target and keeps both above 1. The measurement vector holds the previous step's controls, which
in the expert's own driving predict its next action almost perfectly; a policy that learns to copy
them never leaves a stop ("copycat"). ``policy_ignore_controls`` (cpu) removes them from the
policy's input altogether (the network zeroes them, in training and evaluation alike);
``bc_control_dropout`` (the older remedy, off in cpu) instead gives a share of the imitation samples
random controls. ``bc_brake_weight`` weighs the samples where the expert brakes. ``bc_coef > 0``
keeps that KL in the PPO loss. The warm start's environment steps and time count in the run's budget
and are reported (``state["bc"]``).

Model selection (``select_best``): each periodic evaluation (`evaluate_policy`: held-out
seeds, never the suite's) that beats the best DS so far saves the policy as ``agent-best/``;
the warm start's evaluation takes part. ``eval_workers`` spreads a check's episodes over
processes with the same scores, so a longer check (more episodes, which the selection needs:
one agent's DS on 12 episodes has a standard error of about 0.1) costs less of the budget.

Policy averaging (``policy_ema`` > 0, off in every preset): PPO's policy moves between
neighbouring updates more than its checks can tell apart (two updates apart, the share of
waiting states where the mode throttles went from 14 % to 31 %), and the frozen agent drives
that policy's mode. With a decay d, the weights after each update are averaged as
ema = d * ema + (1 - d) * policy (`torch.optim.swa_utils.AveragedModel`), starting from the
policy PPO starts from; the checks, ``agent-best/`` and ``agent/`` use the average. ``last.pt``
keeps both, so a resume goes on with the same average.

Output folder (``--out``): ``last.pt`` (resume state: policy, optimiser, counters, curve; torch
``weights_only``-loadable), ``agent/`` (the frozen-agent format of `bevkit.agents`), ``curve.csv``,
``curve.png``, ``train.json`` (the run's config). Running again with the same --out resumes from
``last.pt`` (fresh environments: their episodes restart).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.distributions import Beta, kl_divergence
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from bevkit import BevkitError
from bevkit.config import convert_value
from bevkit.models.roach_policy import RoachPolicy, default_layout, log_prob_x
from bevkit.train.runlock import claim, one_trainer_per_run
from bevkit.train.stack_buffer import StackBuffer

# exploration priors (alpha, beta) on the Beta of x = (a + 1) / 2
PRIOR_GO = (2.5, 1.0)
PRIOR_STOP = (1.0, 1.5)
PRIOR_TURN = (1.0, 1.0)
ACC_NONE, ACC_GO, ACC_STOP = 0, 1, 2


@dataclass
class PPOConfig:
    preset: str = "cpu"
    n_envs: int = 4
    n_steps: int = 256                # per env per rollout
    batch_size: int = 256
    n_epochs: int = 4
    lr: float = 2e-4
    adam_eps: float = 1e-5
    gamma: float = 0.99
    gae_lambda: float = 0.9
    clip: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float = 0.01
    kl_stop_factor: float = 1.5
    lr_halve_after: int = 8
    explore_coef: float = 0.05
    explore_steps: int = 100
    total_steps: int = 10_000_000
    max_minutes: float = 0.0          # wall-time budget over all resumes, 0 = none
    vector: str = "sync"              # "sync" or "async" (one process per env)
    torch_threads: int = 1
    # train the conv encoder channels-last: the same maths in another memory layout, its forward
    # and backward twice as fast on a CPU, the whole loop 1.44x (tools/bench_env.py); checks,
    # saved agents and drives keep the default layout
    channels_last: bool = True
    eval_every: int = 0               # updates between evaluations, 0 = none
    eval_episodes: int = 2
    eval_steps: int = 600
    eval_workers: int = 1             # processes for each held-out check (same scores)
    towns: tuple[str, ...] = ()       # () = all six
    env_overrides: tuple[str, ...] = ()  # simulator config overrides for training
    # imitation warm start (DAgger on the autopilot), 0 steps = none (ROACH has none)
    bc_steps: int = 0                 # environment steps over all DAgger rounds
    bc_rounds: int = 3                # round r executes the expert's action with prob bc_beta^r
    bc_beta: float = 0.5
    bc_epochs: int = 4                # passes over the aggregated data after each round
    bc_lr: float = 5e-4
    bc_concentration: float = 20.0    # alpha + beta of the Beta target around the expert's x
    bc_coef: float = 0.0              # weight of the expert log-likelihood during PPO
    bc_control_dropout: float = 0.5   # share of imitation samples whose previous controls are noise
    bc_brake_weight: float = 1.0      # imitation weight of samples where the expert brakes
    policy_ignore_controls: bool = False  # the policy does not see the previous controls
    # model selection: keep agent-best/, the policy with the best DS on the held-out
    # evaluation episodes (seeds 12345 + k, never the suite's), the warm start included
    select_best: bool = False
    # > 0: an exponential moving average of the policy's weights (this decay per update) is
    # what the checks drive and agent-best/ and agent/ hold; rollouts still use the live policy
    policy_ema: float = 0.0


PRESETS = {
    # ROACH: 12288 steps per rollout over the envs, batch 256, 20 epochs, lr 1e-5, 10 M steps
    "paper": PPOConfig(preset="paper", n_envs=6, n_steps=2048, batch_size=256, n_epochs=20,
                       lr=1e-5, target_kl=0.01, total_steps=10_000_000, vector="async",
                       torch_threads=4, eval_every=20, eval_episodes=4, eval_steps=3000),
    # 2 cores, under an hour: an imitation warm start (DAgger, 24k labelled steps) gives PPO a
    # driver to improve; then short rollouts, few epochs, a gentler lr that keeps it
    "cpu": PPOConfig(preset="cpu", n_envs=4, n_steps=256, batch_size=256, n_epochs=4, lr=1e-4,
                     target_kl=0.02, total_steps=3_000_000, max_minutes=60.0, vector="sync",
                     torch_threads=1, eval_every=20, eval_episodes=6, eval_steps=1200,
                     bc_steps=60_000, bc_rounds=6, bc_epochs=2, bc_lr=1e-3, bc_coef=1.0,
                     bc_brake_weight=2.0, bc_control_dropout=0.0,
                     policy_ignore_controls=True, select_best=True),
    "tiny": PPOConfig(preset="tiny", n_envs=2, n_steps=64, batch_size=64, n_epochs=2, lr=3e-4,
                      target_kl=0.05, total_steps=256, max_minutes=0.0, vector="sync",
                      torch_threads=1, eval_every=0, eval_episodes=1, eval_steps=50),
}


def get_ppo_config(preset: str, **changes) -> PPOConfig:
    if preset not in PRESETS:
        raise BevkitError(f"unknown PPO preset '{preset}'; choose one of {sorted(PRESETS)}")
    cfg = dataclasses.replace(PRESETS[preset])
    types = typing.get_type_hints(PPOConfig)
    for k, v in changes.items():
        if v is not None:
            if k not in types:
                raise BevkitError(f"unknown PPO setting '{k}'")
            setattr(cfg, k, convert_value(types[k], v, k, what="PPO setting"))
    return cfg


# ---------------------------------------------------------------------------------------------
# the pieces, each testable on its own

def gae(rewards, values, dones, next_value, gamma, lam):
    """rewards, values, dones: (T, N); dones[t] = the episode ended at step t. -> adv, returns."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        nv = next_value if t == T - 1 else values[t + 1]
        nonterm = 1.0 - dones[t]
        delta = rewards[t] + gamma * nv * nonterm - values[t]
        last = delta + gamma * lam * nonterm * last
        adv[t] = last
    return adv, adv + values


def exploration_targets(dones: np.ndarray, reasons: np.ndarray, n: int = 100):
    """For each termination at (t, i), mark the n steps up to and including t of env i (not
    crossing the previous termination of env i). -> acceleration prior code (T, N) in
    {ACC_NONE, ACC_GO, ACC_STOP} and a steer-prior mask (T, N)."""
    from bevkit.env.roach_env import REASON_CODE
    T, N = dones.shape
    acc = np.zeros((T, N), np.int64)
    steer = np.zeros((T, N), bool)
    stop = {REASON_CODE[r] for r in ("collision", "red_light", "pedestrian_bev")}
    for i in range(N):
        prev = -1
        for t in np.flatnonzero(dones[:, i]):
            lo = max(prev + 1, t - n + 1)
            r = int(reasons[t, i])
            if r == REASON_CODE["blocked"]:
                acc[lo:t + 1, i] = ACC_GO
            elif r in stop:
                acc[lo:t + 1, i] = ACC_STOP
            elif r in (REASON_CODE["off_route"], REASON_CODE["route_deviation"]):
                steer[lo:t + 1, i] = True
            prev = t
    return acc, steer


def exploration_loss(dist: Beta, acc_code: torch.Tensor, steer_mask: torch.Tensor):
    """Mean over the batch of KL(prior || policy) on the marked action dimensions."""
    a, b = dist.concentration1, dist.concentration0
    zero = torch.zeros((), dtype=a.dtype)
    loss = torch.zeros(a.shape[0], dtype=a.dtype)
    for code, (pa, pb) in ((ACC_GO, PRIOR_GO), (ACC_STOP, PRIOR_STOP)):
        m = acc_code == code
        if m.any():
            kl = kl_divergence(Beta(torch.full_like(a[m, 0], pa), torch.full_like(a[m, 0], pb)),
                               Beta(a[m, 0], b[m, 0]))
            loss = loss.index_put((m.nonzero()[:, 0],), kl, accumulate=True)
    if steer_mask.any():
        m = steer_mask
        kl = kl_divergence(Beta(torch.full_like(a[m, 1], PRIOR_TURN[0]),
                                torch.full_like(a[m, 1], PRIOR_TURN[1])), Beta(a[m, 1], b[m, 1]))
        loss = loss.index_put((m.nonzero()[:, 0],), kl, accumulate=True)
    return loss.mean() if loss.numel() else zero


# ---------------------------------------------------------------------------------------------
# environments

def make_vector_env(ppo: PPOConfig, obs: str, env_preset: str, seed: int, env_fn=None):
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode
    from bevkit.env.roach_env import RoachEnv

    def thunk():
        if env_fn is not None:
            return env_fn()
        return RoachEnv(preset=env_preset, obs=obs, towns=list(ppo.towns) or None,
                        training=True, overrides=list(ppo.env_overrides),
                        expert=ppo.bc_steps > 0 or ppo.bc_coef > 0)
    fns = [thunk] * ppo.n_envs
    if ppo.vector == "async":
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP,
                                         context="spawn")
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)


def _final_reason(infos: dict, done: np.ndarray) -> np.ndarray:
    """Termination reasons of the envs that just finished (same-step autoreset keeps the last
    step's info under 'final_info')."""
    out = np.zeros(len(done), np.int64)
    fi = infos.get("final_info")
    if fi is not None and "reason" in fi:
        mask = fi.get("_reason", np.ones(len(done), bool))
        out[mask] = np.asarray(fi["reason"])[mask]
    elif "reason" in infos:
        out[done] = np.asarray(infos["reason"])[done]
    return out


def _drive_held_out(policy, env, town: str, seed: int, steps: int) -> dict:
    """One held-out episode in ``env`` (reset to ``town``, ``seed``), scored like the endless
    suite."""
    from bevkit.eval.drive import drive_loop
    from bevkit.eval.scoring import NOMINAL_SPEED_MPS, score_episode

    def act(o, info):
        bev = torch.as_tensor(o["bev"])[None]
        meas = torch.as_tensor(o["measurements"])[None]
        return policy.act(bev, meas, deterministic=True)[0][0].numpy()

    o, info = env.reset(seed=seed, options={"town": town, "seed": seed})
    events, info, _, _ = drive_loop(env, o, info, act)
    # the planned duration, as the suite does: an episode ended early by a route deviation or
    # a block must not score a high RC on its few metres
    nominal = steps * env.world.dt * NOMINAL_SPEED_MPS
    return score_episode(events, info["route_completed_m"], nominal, info["driven_m"],
                         info["outside_m"])


def _held_out_env(obs: str, env_preset: str, towns: list, steps: int):
    """The env of the held-out check: evaluation densities, episodes of ``steps`` steps."""
    from bevkit.env.roach_env import RoachEnv
    return RoachEnv(preset=env_preset, obs=obs, towns=towns, training=False, max_steps=steps)


_HELD_OUT = {}      # a check worker's policy and env, built once per process


def _held_out_worker_init(policy, obs: str, env_preset: str, towns: list, steps: int):
    torch.set_num_threads(1)
    _HELD_OUT.update(policy=policy, steps=steps,
                     env=_held_out_env(obs, env_preset, towns, steps))


def _held_out_worker(town_seed: tuple) -> dict:
    return _drive_held_out(_HELD_OUT["policy"], _HELD_OUT["env"], *town_seed,
                           _HELD_OUT["steps"])


def evaluate_policy(policy, obs: str, env_preset: str, episodes: int, steps: int,
                    seed: int = 12345, towns=(), workers: int = 1) -> dict:
    """A quick closed-loop check during training: `episodes` endless episodes of `steps` steps
    (evaluation densities, Beta mode), scored like the endless suite. ``workers`` > 1 drives
    them in that many spawned processes, one torch thread each: the check takes a fraction of
    the time on more cores, with the scores of one process on one thread (each episode is
    seeded on its own; tests/test_ppo.py)."""
    from bevkit.sim.layouts import TOWNS
    policy = default_layout(policy)      # the layout of the agent it may be saved as
    towns = list(towns) or list(TOWNS)
    jobs = [(towns[k % len(towns)], seed + k) for k in range(episodes)]
    if workers > 1 and episodes > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(min(workers, episodes), _held_out_worker_init,
                                          (policy, obs, env_preset, towns, steps)) as pool:
            res = pool.map(_held_out_worker, jobs)
    else:
        env = _held_out_env(obs, env_preset, towns, steps)
        res = [_drive_held_out(policy, env, town, s, steps) for town, s in jobs]
    return {k: float(np.mean([r[k] for r in res])) for k in ("DS", "RC", "IS")}


def expert_x(infos: dict, n: int) -> torch.Tensor:
    """The autopilot's action of each env's current observation as a Beta sample x in
    [0.01, 0.99] (the imitation label)."""
    a = infos.get("expert_action")
    if a is None:
        raise BevkitError("the environment gives no expert_action; build it with expert=True")
    a = torch.as_tensor(np.asarray(a, np.float32).reshape(n, 2))
    return ((a + 1.0) / 2.0).clamp(0.01, 0.99)


def imitation_loss(dist: Beta, x: torch.Tensor, concentration: float,
                   brake_weight: float = 1.0) -> torch.Tensor:
    """Weighted mean over the batch of sum over action dims of KL(Beta target || policy), the
    target having mode ``x`` and alpha + beta = ``concentration`` (> 2). Samples where the
    expert brakes (acceleration x < 0.5) weigh ``brake_weight``: they are a small share of the
    driving (cruising dominates), yet a missed brake is a collision or a red-light run."""
    k = concentration - 2.0
    target = Beta(1.0 + x * k, 1.0 + (1.0 - x) * k)
    kl = kl_divergence(target, dist).sum(-1)
    if brake_weight == 1.0:
        return kl.mean()
    w = torch.where(x[:, 0] < 0.5, brake_weight, 1.0).to(kl.dtype)
    return (w * kl).sum() / w.sum()


def imitation_warmstart(policy, envs, o, infos, ppo: PPOConfig, seed: int, progress=True,
                        obs: str = "privileged"):
    """DAgger on the autopilot (see the module docstring); ``obs`` names the observation
    pipeline, whose channels the label buffer packs. Returns (o, infos, stats): the vector
    env's last observation and infos, and the warm start's statistics."""
    from tqdm import tqdm

    from bevkit.env.pipelines import Pipeline
    channel_names = Pipeline(obs).channel_names
    N = ppo.n_envs
    per_round = max(N, ppo.bc_steps // max(1, ppo.bc_rounds)) // N          # steps per env
    total = per_round * N * ppo.bc_rounds
    bev0 = torch.as_tensor(o["bev"])
    D_bev = StackBuffer(total, channel_names, *bev0.shape[2:])     # 2 bits a pixel, lossless
    D_meas = torch.zeros((total, o["measurements"].shape[1]))
    D_x = torch.zeros((total, 2))
    D_ret = torch.zeros(total)
    opt = torch.optim.Adam(policy.parameters(), lr=ppo.bc_lr, eps=ppo.adam_eps)
    rng = np.random.default_rng([seed, 77])
    n, stats = 0, {"rounds": [], "env_steps": 0}
    t0 = time.perf_counter()
    bar = tqdm(total=total, unit="step", desc="imitation warm start", disable=not progress,
               dynamic_ncols=True)
    for r in range(ppo.bc_rounds):
        beta = ppo.bc_beta ** r
        rew = torch.zeros((per_round, N))
        done = torch.zeros((per_round, N))
        start = n
        policy.eval()
        for t in range(per_round):
            bev = torch.as_tensor(o["bev"])
            meas = torch.as_tensor(o["measurements"], dtype=torch.float32)
            x_exp = expert_x(infos, N)
            with torch.no_grad():
                x_pol = policy.dist(bev, meas)[0].sample().clamp(1e-4, 1 - 1e-4)
            use_expert = torch.from_numpy(rng.random(N) < beta)
            x = torch.where(use_expert[:, None], x_exp, x_pol)
            D_bev.put(n, bev)
            D_meas[n:n + N], D_x[n:n + N] = meas, x_exp
            n += N
            o, rwd, term, trunc, infos = envs.step((2 * x - 1).numpy())
            rew[t] = torch.as_tensor(rwd, dtype=torch.float32)
            done[t] = torch.as_tensor(np.logical_or(term, trunc), dtype=torch.float32)
            bar.update(N)
        # discounted returns of this round (0 after its last step): the critic's warm start
        g = torch.zeros(N)
        ret = torch.zeros((per_round, N))
        for t in reversed(range(per_round)):
            g = rew[t] + ppo.gamma * (1.0 - done[t]) * g
            ret[t] = g
        D_ret[start:n] = ret.reshape(-1)
        # returns reach ~1 / (1 - gamma) = 100: a raw value loss would outweigh the imitation
        # loss a hundredfold in the shared trunk; scaled by the returns' variance it is O(1)
        ret_var = float(D_ret[:n].var().clamp(min=1.0))
        # fit the policy to every label so far
        policy.train()
        losses = []
        for _ in range(ppo.bc_epochs):
            perm = torch.randperm(n)
            for s0 in range(0, n, ppo.batch_size):
                mb = perm[s0:s0 + ppo.batch_size]
                meas = D_meas[mb].clone()
                # the measurements hold the previous step's controls, which predict the expert's
                # next action almost perfectly in its own driving (a policy that copies them
                # never starts from a stop); a share of the samples gets random ones instead
                drop = torch.rand(len(mb)) < ppo.bc_control_dropout
                meas[drop, 0] = torch.rand(int(drop.sum()))              # throttle [0, 1]
                meas[drop, 1] = torch.rand(int(drop.sum())) * 2 - 1      # steer [-1, 1]
                meas[drop, 2] = torch.rand(int(drop.sum()))              # brake [0, 1]
                dist, value = policy.dist(D_bev.get(mb), meas)
                nll = imitation_loss(dist, D_x[mb], ppo.bc_concentration, ppo.bc_brake_weight)
                v_loss = 0.5 * ((value - D_ret[mb]) ** 2).mean()
                loss = nll + ppo.vf_coef * v_loss / ret_var
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), ppo.max_grad_norm)
                opt.step()
                losses.append((nll.item(), v_loss.item()))
        k = max(1, len(losses) // ppo.bc_epochs)
        rs = {"round": r, "expert_share": beta, "samples": n,
              "kl": float(np.mean([a for a, _ in losses[-k:]])),
              "value_loss": float(np.mean([b for _, b in losses[-k:]])),
              "episode_ends": int(done.sum()), "mean_reward": float(rew.mean())}
        stats["rounds"].append(rs)
        bar.write(f"DAgger round {r}: expert share {beta:.2f}, {n} labels, KL "
                  f"{rs['kl']:.3f}, value loss {rs['value_loss']:.3f}, reward/step "
                  f"{rs['mean_reward']:.3f}, {rs['episode_ends']} episode ends")
    bar.close()
    stats["env_steps"] = n
    stats["seconds"] = time.perf_counter() - t0
    return o, infos, stats


# ---------------------------------------------------------------------------------------------
# the training loop

# May change when a run is resumed: the budget, and how the same computation is executed
# (threads, sync or async envs, memory layout), so a run started on one core can go on with two.
RESUMABLE_FIELDS = ("total_steps", "max_minutes", "torch_threads", "vector", "eval_workers",
                    "channels_last")


def _changed_hyperparameters(saved: dict | None, ppo: PPOConfig) -> list[str]:
    """'name saved -> now' for every hyper-parameter (except RESUMABLE_FIELDS) that differs; a run
    saved before the hyper-parameters were kept in last.pt is not checked. A field added after
    the run was saved reads as its default, which is the behaviour the run had."""
    if not saved:
        return []
    now = _jsonable(ppo)
    saved = {**_jsonable(PPOConfig()), **saved}
    return [f"{k} {saved[k]} -> {now[k]}" for k in sorted(now)
            if k not in RESUMABLE_FIELDS and saved[k] != now[k]]


def _models_text(models: dict) -> str:
    return ", ".join(f"{k}={d.get('path')} (step {d.get('step')}, git {d.get('git_revision')})"
                     for k, d in models.items()) or "none"


def _jsonable(cfg: PPOConfig) -> dict:
    d = dataclasses.asdict(cfg)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def load_init_agent(init: str, obs: str, ppo: PPOConfig):
    """The frozen agent ``--init`` starts from (fine-tuning), checked before anything is built
    or written: it must have been trained with a pipeline whose channels mean the same as
    `obs` (e.g. gt_tl_binary for pred_tl_binary) and at the same preset."""
    from bevkit.agents import load_agent
    agent = load_agent(init, obs=obs)
    if agent.preset != ppo.preset:
        raise BevkitError(f"--init agent '{agent.name}' was trained at preset '{agent.preset}', "
                          f"this run is '{ppo.preset}'; use an agent of the same preset")
    return agent


def init_policy(policy, agent, init: str) -> dict:
    """Copy the `load_init_agent` agent's weights into `policy`, whose network must be the
    same. -> the record of the init."""
    if agent.policy.spec() != policy.spec():
        raise BevkitError(f"--init agent '{agent.name}' has another network "
                          f"({agent.policy.spec()}) than this run builds ({policy.spec()}); "
                          f"check --hp policy_ignore_controls and the preset")
    policy.load_state_dict(agent.policy.state_dict())
    training = agent.meta.get("training") or {}
    return {"agent": agent.name, "source": str(init), "obs": agent.pipeline,
            "git_revision": agent.meta.get("git_revision"),
            "global_step": training.get("global_step"),
            "elapsed_s": training.get("elapsed_s")}


@one_trainer_per_run
def train(ppo: PPOConfig, obs: str = "privileged", seed: int = 0, out: str | Path = "runs/ppo",
          env_preset: str | None = None, env_fn=None, progress: bool = True,
          name: str | None = None, init: str | None = None) -> dict:
    """Train (or resume) a PPO agent; returns a summary dict. `env_fn` replaces the driving env
    (tests use a toy task with the same observation spaces). `init`: a frozen agent (name or
    folder) whose weights the policy starts from instead of the imitation warm start
    (fine-tuning, e.g. a ground-truth-channel agent with the predicted channel)."""
    import gymnasium as gym  # noqa: F401
    from tqdm import tqdm
    from bevkit.agents import git_revision, save_agent
    from bevkit.config import get_config
    from bevkit.env.perception import ENV_VAR, models_in_use
    from bevkit.env.pipelines import Pipeline

    env_preset = env_preset or ppo.preset
    out = Path(out)
    ckpt = out / "last.pt"
    if init is not None and ppo.bc_steps > 0:
        raise BevkitError(f"--init starts from a trained driver, so there is no imitation warm "
                          f"start: drop --hp bc_steps={ppo.bc_steps} (it defaults to 0 with "
                          f"--init)")
    # a fresh fine-tuning run: its agent is loaded and checked before anything is written
    init_agent = load_init_agent(init, obs, ppo) if init and not ckpt.exists() else None
    cfg = get_config(env_preset, list(ppo.env_overrides))
    env_cfg = cfg.to_dict()
    # the perception checkpoints a pred_* pipeline drives with are part of what the agent learnt;
    # a missing or mismatched one is refused here, before anything is written
    models = {} if env_fn is not None else models_in_use(Pipeline(obs), cfg)
    out.mkdir(parents=True, exist_ok=True)
    claim(out)      # one trainer per run folder (bevkit.train.runlock)
    torch.set_num_threads(max(1, ppo.torch_threads))
    torch.manual_seed(seed)
    np.random.seed(seed)
    name = name or out.name

    envs = make_vector_env(ppo, obs, env_preset, seed, env_fn)
    bev_space = envs.single_observation_space["bev"]
    meas_space = envs.single_observation_space["measurements"]
    C, H, W = bev_space.shape
    M = meas_space.shape[0]
    policy = RoachPolicy(C, H, M, ignore_controls=ppo.policy_ignore_controls)
    if ppo.channels_last:   # the parameters stay the same objects, only their strides change
        policy.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(policy.parameters(), lr=ppo.lr, eps=ppo.adam_eps)

    state = {"global_step": 0, "update": 0, "lr": ppo.lr, "kl_stops": 0, "elapsed_s": 0.0,
             "episodes": 0, "resumes": 0, "curve": [], "evals": []}
    saved_ema = None
    ema = None              # the averaged policy (policy_ema > 0), made once PPO starts

    def driver():
        """The policy the checks drive and the frozen agents hold."""
        return ema.module if ema is not None else policy
    if ckpt.exists():
        from bevkit.models.checkpoint import load_checkpoint
        saved = load_checkpoint(ckpt, "delete it to start the run over")
        meta = saved.get("meta") if isinstance(saved, dict) else None
        if not isinstance(meta, dict) or "obs" not in meta:    # e.g. a perception run's last.pt
            raise BevkitError(f"{ckpt} is not the resume state of a PPO run; choose another --out")
        if meta["obs"] != obs or meta["preset"] != ppo.preset or int(meta["seed"]) != seed:
            raise BevkitError(
                f"{out} holds a run with --obs {meta['obs']} --preset {meta['preset']} --seed "
                f"{meta['seed']}; resume it with those or choose another --out")
        started = meta.get("init") or {}
        if init is not None and str(init) not in (started.get("agent"), started.get("source")):
            raise BevkitError(f"{out} holds a run started from "
                              f"{started.get('source') or 'scratch'}, not --init {init}; resume "
                              f"it {'with that' if started else 'without --init'} or choose "
                              f"another --out")
        if "models" in meta and meta["models"] != models:
            raise BevkitError(
                f"{out} was trained with the perception models {_models_text(meta['models'])}, "
                f"but this run would load {_models_text(models)}; point {ENV_VAR} at the run's "
                f"models to resume it, or choose another --out")
        changed = _changed_hyperparameters(meta.get("ppo"), ppo)
        if changed:
            raise BevkitError(
                f"{out} was trained with other hyper-parameters ({', '.join(changed)}); resume "
                f"it with the same --hp settings (only --steps, --minutes, "
                f"{', '.join(RESUMABLE_FIELDS[2:])} may change) or choose another --out")
        policy.load_state_dict(saved["policy"])
        saved_ema = saved.get("policy_ema")
        opt.load_state_dict(saved["optimizer"])
        state.update(saved["state"])
        state["resumes"] += 1
        torch.set_rng_state(saved["torch_rng"])
        print(f"resuming {out} at step {state['global_step']} (update {state['update']})",
              flush=True)
    elif init_agent is not None:
        state["init"] = init_policy(policy, init_agent, init)
    for g in opt.param_groups:
        g["lr"] = state["lr"]

    meta = {"name": name, "obs": obs, "preset": ppo.preset, "env_preset": env_preset,
            "seed": seed, "ppo": _jsonable(ppo), "env_config": env_cfg,
            "git_revision": git_revision(), "algorithm": "PPO (bevkit.train.ppo)"}
    if state.get("init"):
        meta["init"] = state["init"]
    if models:
        meta["models"] = models
    (out / "train.json").write_text(json.dumps(meta, indent=2, sort_keys=True))

    T, N = ppo.n_steps, ppo.n_envs
    batch = T * N
    if ppo.channels_last:   # (T, N, C, H, W) over channels-last memory: minibatches come out so
        buf_bev = torch.zeros((T, N, H, W, C), dtype=torch.uint8).permute(0, 1, 4, 2, 3)
    else:
        buf_bev = torch.zeros((T, N, C, H, W), dtype=torch.uint8)
    buf_meas = torch.zeros((T, N, M))
    buf_x = torch.zeros((T, N, 2))
    buf_logp = torch.zeros((T, N))
    buf_rew = torch.zeros((T, N))
    buf_done = torch.zeros((T, N))
    buf_val = torch.zeros((T, N))
    buf_reason = np.zeros((T, N), np.int64)
    buf_expert = torch.zeros((T, N, 2))            # autopilot labels (bc_coef > 0 only)

    o, infos = envs.reset(seed=[seed * 10_000 + state["resumes"] * 1000 + i for i in range(N)])
    t_bc = time.perf_counter()
    warm_started_now = ppo.bc_steps > 0 and not state.get("bc")
    def evaluate_and_select(step: int, after: str | None = None) -> dict:
        """The periodic held-out evaluation; with select_best, a new best DS is saved as
        agent-best/ (ties keep the earlier policy)."""
        driver().eval()
        ev = evaluate_policy(driver(), obs, env_preset, ppo.eval_episodes, ppo.eval_steps,
                             towns=ppo.towns, workers=ppo.eval_workers)
        ev["step"] = step
        if after:
            ev["after"] = after
        state["evals"].append(ev)
        best = state.get("best")
        if ppo.select_best and (best is None or ev["DS"] > best["DS"]):
            state["best"] = dict(ev)
            save_agent(out / "agent-best", driver(), {**meta, "training": {
                "global_step": step, "selected_by": "held-out evaluation DS"},
                "last_eval": ev})
        return ev

    if warm_started_now:
        o, infos, state["bc"] = imitation_warmstart(policy, envs, o, infos, ppo, seed, progress,
                                                       obs)
        if ppo.eval_every:
            ev = evaluate_and_select(0, "imitation warm start")
            print(f"after the warm start: DS {ev['DS']:.3f} RC {ev['RC']:.3f} "
                  f"IS {ev['IS']:.3f}", flush=True)
        state["elapsed_s"] += time.perf_counter() - t_bc      # the warm start counts
        # the imitation-only policy, kept to compare with what PPO makes of it
        # named apart, so tables that show it beside the PPO agent tell the two apart
        save_agent(out / "agent-warmstart", policy, {
            **meta, "name": f"{name}-warmstart", "training": {
                "global_step": 0, "bc": state["bc"], "elapsed_s": state["elapsed_s"]},
            "last_eval": state["evals"][-1] if state["evals"] else None})
    if ppo.policy_ema > 0:
        # after the warm start or --init: the average starts from the policy PPO starts from
        ema = AveragedModel(policy, multi_avg_fn=get_ema_multi_avg_fn(ppo.policy_ema),
                            use_buffers=True)
        if saved_ema is not None:
            ema.load_state_dict(saved_ema)
        else:
            ema.update_parameters(policy)
    ep_ret = np.zeros(N)
    ep_len = np.zeros(N, np.int64)
    recent: list[float] = [c["ep_return"] for c in state["curve"][-20:]]
    t_start = time.perf_counter()
    elapsed0 = state["elapsed_s"]
    env_time = 0.0
    budget_s = ppo.max_minutes * 60.0 if ppo.max_minutes > 0 else math.inf
    bar = tqdm(total=ppo.total_steps, initial=state["global_step"], unit="step",
               disable=not progress, desc=f"ppo {name}", dynamic_ncols=True)
    steps_this_run = 0

    def save():
        state["elapsed_s"] = elapsed0 + time.perf_counter() - t_start
        tmp = out / "last.pt.tmp"
        torch.save({"policy": policy.state_dict(), "optimizer": opt.state_dict(),
                    **({"policy_ema": ema.state_dict()} if ema is not None else {}),
                    "state": state, "meta": {k: meta[k] for k in ("obs", "preset", "seed", "ppo",
                                                                  "init", "models") if k in meta},
                    "torch_rng": torch.get_rng_state()}, tmp)
        tmp.replace(ckpt)
        save_agent(out / "agent", driver(), {**meta, "training": {
            k: state[k] for k in ("global_step", "update", "elapsed_s", "episodes")},
            "last_eval": state["evals"][-1] if state["evals"] else None})
        write_curve(out, state)

    if state.get("init") and state["global_step"] == 0 and not state["evals"]:
        if ppo.eval_every:   # the starting driver takes part in the selection
            ev = evaluate_and_select(0, f"init from {state['init']['agent']}")
            print(f"init from {state['init']['agent']}: DS {ev['DS']:.3f} RC {ev['RC']:.3f} "
                  f"IS {ev['IS']:.3f}", flush=True)
        save()
    if warm_started_now:
        save()              # an interruption from here on resumes after the warm start
    stopped = "total_steps"
    while state["global_step"] < ppo.total_steps:
        if elapsed0 + time.perf_counter() - t_start >= budget_s:
            stopped = "max_minutes"
            break
        # ---- rollout
        policy.eval()
        for t in range(T):
            bev = torch.as_tensor(o["bev"])
            meas = torch.as_tensor(o["measurements"], dtype=torch.float32)
            with torch.no_grad():
                dist, value = policy.dist(bev, meas)
                x = dist.sample().clamp(1e-4, 1 - 1e-4)
                logp = log_prob_x(dist, x)
            buf_bev[t], buf_meas[t], buf_x[t], buf_logp[t], buf_val[t] = bev, meas, x, logp, value
            if ppo.bc_coef > 0:
                buf_expert[t] = expert_x(infos, N)
            t0 = time.perf_counter()
            o, r, term, trunc, infos = envs.step((2 * x - 1).numpy())
            env_time += time.perf_counter() - t0
            done = np.logical_or(term, trunc)
            buf_rew[t] = torch.as_tensor(r, dtype=torch.float32)
            buf_done[t] = torch.as_tensor(done, dtype=torch.float32)
            buf_reason[t] = _final_reason(infos, done)
            ep_ret += r
            ep_len += 1
            for i in np.flatnonzero(done):
                state["episodes"] += 1
                recent.append(float(ep_ret[i]))
                recent = recent[-20:]
                state["curve"].append({"step": state["global_step"] + (t + 1) * N,
                                       "ep_return": float(ep_ret[i]),
                                       "ep_len": int(ep_len[i]),
                                       "reason": int(buf_reason[t, i])})
                ep_ret[i], ep_len[i] = 0.0, 0
        state["global_step"] += batch
        steps_this_run += batch
        bar.update(batch)

        # ---- advantages and exploration targets
        with torch.no_grad():
            _, next_value = policy.dist(torch.as_tensor(o["bev"]),
                                        torch.as_tensor(o["measurements"], dtype=torch.float32))
        adv, ret = gae(buf_rew, buf_val, buf_done, next_value, ppo.gamma, ppo.gae_lambda)
        acc_code, steer_mask = exploration_targets(buf_done.numpy() > 0.5, buf_reason,
                                                   ppo.explore_steps)
        f = lambda a: a.reshape((batch,) + a.shape[2:])  # noqa: E731
        b_bev, b_meas, b_x, b_logp = f(buf_bev), f(buf_meas), f(buf_x), f(buf_logp)
        b_expert = f(buf_expert)
        b_adv, b_ret = f(adv), f(ret)
        b_adv = (b_adv - b_adv.mean()) / (b_adv.std() + 1e-8)
        b_acc = torch.as_tensor(acc_code.reshape(-1))
        b_steer = torch.as_tensor(steer_mask.reshape(-1))

        # ---- update
        policy.train()
        stats = {"pg": 0.0, "v": 0.0, "ent": 0.0, "exp": 0.0, "kl": 0.0, "epochs": 0}
        for epoch in range(ppo.n_epochs):
            perm = torch.randperm(batch)
            kls = []
            for s in range(0, batch, ppo.batch_size):
                mb = perm[s: s + ppo.batch_size]
                dist, value = policy.dist(b_bev[mb], b_meas[mb])
                logp = log_prob_x(dist, b_x[mb])
                logratio = logp - b_logp[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    kls.append(float(((ratio - 1) - logratio).mean()))
                a = b_adv[mb]
                pg = torch.max(-a * ratio, -a * ratio.clamp(1 - ppo.clip, 1 + ppo.clip)).mean()
                v_loss = 0.5 * ((value - b_ret[mb]) ** 2).mean()
                ent = dist.entropy().sum(-1).mean()
                exp_loss = exploration_loss(dist, b_acc[mb], b_steer[mb])
                loss = pg - ppo.ent_coef * ent + ppo.vf_coef * v_loss + ppo.explore_coef * exp_loss
                if ppo.bc_coef > 0:
                    loss = loss + ppo.bc_coef * imitation_loss(
                        dist, b_expert[mb], ppo.bc_concentration, ppo.bc_brake_weight)
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), ppo.max_grad_norm)
                opt.step()
                stats["pg"] += pg.item()
                stats["v"] += v_loss.item()
                stats["ent"] += ent.item()
                stats["exp"] += float(exp_loss.detach())
            stats["epochs"] += 1
            stats["kl"] = float(np.mean(kls))
            if stats["kl"] > ppo.kl_stop_factor * ppo.target_kl:
                state["kl_stops"] += 1
                if state["kl_stops"] >= ppo.lr_halve_after:
                    state["lr"] *= 0.5
                    state["kl_stops"] = 0
                    for g in opt.param_groups:
                        g["lr"] = state["lr"]
                break
        if ema is not None:
            ema.update_parameters(policy)
        state["update"] += 1
        wall = time.perf_counter() - t_start
        sps = steps_this_run / max(wall, 1e-9)
        bar.set_postfix({"steps/s": f"{sps:.0f}",
                         "ep_return": f"{np.mean(recent):.1f}" if recent else "-",
                         "kl": f"{stats['kl']:.3f}", "lr": f"{state['lr']:.1e}"})
        state.setdefault("updates", []).append({
            "step": state["global_step"], "kl": stats["kl"], "epochs": stats["epochs"],
            "lr": state["lr"], "entropy": stats["ent"] / max(1, stats["epochs"]),
            "steps_per_s": sps, "env_share": env_time / max(wall, 1e-9)})
        if ppo.eval_every and state["update"] % ppo.eval_every == 0:
            ev = evaluate_and_select(state["global_step"])
            bar.write(f"eval at {state['global_step']}: DS {ev['DS']:.3f} RC {ev['RC']:.3f} "
                      f"IS {ev['IS']:.3f}" + (f" (best DS {state['best']['DS']:.3f} at "
                                              f"{state['best']['step']})" if ppo.select_best
                                             else ""))
        if state["update"] % 5 == 0:
            save()
    bar.close()
    envs.close()
    save()
    wall = time.perf_counter() - t_start
    return {"out": str(out), "global_step": state["global_step"], "updates": state["update"],
            "episodes": state["episodes"], "elapsed_s": state["elapsed_s"], "stopped": stopped,
            "steps_per_s": steps_this_run / max(wall, 1e-9),
            "env_share": env_time / max(wall, 1e-9),
            "recent_return": float(np.mean(recent)) if recent else None,
            "last_eval": state["evals"][-1] if state["evals"] else None,
            "best_eval": state.get("best")}


def write_curve(out: Path, state: dict) -> None:
    """curve.csv (episodes) and curve.png (episode return, and evaluation DS/RC/IS)."""
    curve = state["curve"]
    with open(out / "curve.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "ep_return", "ep_len", "reason"])
        for c in curve:
            w.writerow([c["step"], f"{c['ep_return']:.3f}", c["ep_len"], c["reason"]])
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    if curve:
        s = np.array([c["step"] for c in curve])
        r = np.array([c["ep_return"] for c in curve])
        axes[0].plot(s, r, ".", ms=2, alpha=0.3, color="tab:blue")
        k = max(1, min(50, len(r) // 10))
        if len(r) >= k:
            axes[0].plot(s[k - 1:], np.convolve(r, np.ones(k) / k, "valid"), color="tab:blue",
                         label=f"mean of {k}")
            axes[0].legend()
    axes[0].set_xlabel("environment steps")
    axes[0].set_ylabel("episode return")
    axes[0].set_title("training")
    ev = state.get("evals", [])
    if ev:
        s = [e["step"] for e in ev]
        for key in ("DS", "RC", "IS"):
            axes[1].plot(s, [e[key] for e in ev], "o-", label=key)
        axes[1].legend()
    axes[1].set_xlabel("environment steps")
    axes[1].set_title("periodic evaluation (Beta mode)")
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=90)
    plt.close(fig)


def parse_hyperparameters(items) -> dict:
    """``["bc_steps=48000", "lr=3e-4"]`` -> {"bc_steps": "48000", ...} (typed by get_ppo_config)."""
    from bevkit.config import split_assignment
    out = {}
    for item in items or []:
        name, value = split_assignment(item, "--hp", "NAME=VALUE", "bc_steps=48000")
        if name not in PPOConfig.__dataclass_fields__ or name == "preset":
            fields = ", ".join(f for f in PPOConfig.__dataclass_fields__ if f != "preset")
            raise BevkitError(f"--hp: unknown PPO hyper-parameter '{name}'; choose from {fields}")
        out[name] = value
    return out


def read_run_state(run, context: str, fix: str) -> dict:
    """The resume state (``last.pt``) of the PPO run folder ``run``. A folder without one, a
    corrupt file or another trainer's checkpoint is refused: "``context``: what is wrong;
    ``fix``"."""
    from bevkit.models.checkpoint import load_checkpoint
    ckpt = Path(run) / "last.pt"
    if not ckpt.is_file():
        raise BevkitError(f"{context}: there is no {ckpt}; {fix}")
    saved = load_checkpoint(ckpt, fix)
    if not isinstance(saved, dict) or "obs" not in (saved.get("meta") or {}):
        raise BevkitError(f"{context}: {ckpt} is not the resume state of a PPO run; {fix}")
    return saved


def steps_reached(run) -> int:
    """The PPO steps the run folder ``run`` has reached, from its last.pt (`--steps-like`)."""
    saved = read_run_state(run, f"--steps-like {run}",
                           "train that run first, or give --steps N")
    return int(saved["state"]["global_step"])


def train_command(preset: str, seed: int, obs: str, out: str, total_steps: int | None = None,
                  max_minutes: float | None = None, progress: bool = True,
                  hyperparameters=None, init: str | None = None,
                  steps_like: str | None = None) -> dict:
    """What `bevkit train ppo` runs; `hyperparameters` are --hp NAME=VALUE overrides; `init`
    a frozen agent to fine-tune (bc_steps defaults to 0: no warm start); `steps_like` a PPO run
    folder whose reached steps become ``total_steps``."""
    if steps_like is not None:
        total_steps = steps_reached(steps_like)
    changes = parse_hyperparameters(hyperparameters)
    if init is not None:
        changes.setdefault("bc_steps", 0)
    ppo = get_ppo_config(preset, total_steps=total_steps, max_minutes=max_minutes, **changes)
    os.environ.setdefault("OMP_NUM_THREADS", str(ppo.torch_threads))
    return train(ppo, obs=obs, seed=seed, out=out, progress=progress, init=init)
