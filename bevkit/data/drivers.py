"""Who drives while `bevkit collect` records: the autopilot (the default) or frozen PPO agents
(DAgger-style data, ``--driver AGENT[,AGENT...] [--driver-obs PIPELINE]``).

Whoever drives, every frame's label is the autopilot's clean action on that frame's state
(``expert_*``) and the BEV layers are the privileged ones, so a dataset driven by an agent holds
the states *that agent* visits -- off the lane centre, in the wrong lane, late at a light --
labelled with the truth. That is the data a perception model needs when its own errors move the
car (the route model in the closed loop drifts the ego right of its route, issue 8,
`reports/cpu/route/pred_route_collisions.md`).

An agent driver sees the observation pipeline it would see in `bevkit eval drive`
(``--driver-obs``, default the agent's own), with the perception checkpoints recorded in the
dataset's config (`CollectConfig.driver_models`), so a resumed collection drives with the same
models. The collector's perturbations are added to the agent's action exactly as to the
autopilot's (`bevkit.data.noiser`).

Episode i is driven by ``drivers[(i // len(towns)) % len(drivers)]``: towns go round-robin
first, so with k drivers each town gets each driver in turn (`driver_of`).
"""

from __future__ import annotations

from bevkit import BevkitError
from bevkit.sim.ego import Control

AUTOPILOT = "autopilot"


def driver_of(drivers: list[str], towns: list[str], index: int) -> str:
    """The driver of episode ``index`` (module docstring)."""
    return drivers[(int(index) // len(towns)) % len(drivers)]


class AutopilotDriver:
    """The autopilot itself: it drives its own clean action (the label)."""

    name = AUTOPILOT

    def start(self, town: str, seed: int, cfg):
        from bevkit.sim.world import World
        return World(town, cfg, seed=seed, training=True)

    def control(self, world, label: Control) -> Control:
        return label


class AgentDriver:
    """A frozen agent (`bevkit.agents.load_agent`) driving on observation pipeline ``obs``.

    The observation comes from a `RoachEnv` whose world the recorder steps itself
    (`RoachEnv.observe`): the same stack, history and perception models as in the closed-loop
    evaluation. ``control`` must be called once per world step (it pushes one history frame).
    """

    def __init__(self, name: str, obs: str, models: dict, cfg):
        import torch
        from bevkit.env.roach_env import RoachEnv
        torch.set_num_threads(1)
        self.name = name
        self.agent, obs = _load_checked(name, obs, cfg)
        self.env = RoachEnv(cfg=cfg, obs=obs, training=True, route_mode=cfg.sim.route_mode,
                            models=models)
        self._obs = None

    def start(self, town: str, seed: int, cfg):
        # RoachEnv.reset builds World(town, cfg, seed, training=True) like AutopilotDriver
        self._obs, _ = self.env.reset(options={"town": town, "seed": int(seed)})
        return self.env.world

    def control(self, world, label: Control) -> Control:
        from bevkit.env.roach_env import action_to_control
        if self._obs is None:
            self._obs = self.env.observe()
        action = self.agent.act(self._obs)
        self._obs = None
        return action_to_control(action)


def _load_checked(name: str, obs: str, cfg):
    """(agent, the pipeline it drives on: ``obs`` or its own), refused when the pipeline does
    not fit the agent or the agent drives another env preset than ``cfg``'s."""
    from bevkit.agents import load_agent
    agent = load_agent(name)
    pipeline = obs or agent.pipeline
    agent.check_obs(pipeline)
    if agent.env_preset != cfg.preset:
        raise BevkitError(f"--driver {agent.name}: the agent drives the '{agent.env_preset}' env "
                          f"preset, this collection is '{cfg.preset}'; use --preset "
                          f"{agent.env_preset} or an agent trained on {cfg.preset}")
    return agent, pipeline


def resolve_drivers(drivers: list[str], obs: str, models, cfg) -> dict:
    """Check every named driver before any episode (unknown agent, incompatible pipeline,
    missing or mismatched perception checkpoint: a `BevkitError` naming the fix) and return
    {agent: {kind: portable path}} of the checkpoints each drives with (`CollectConfig
    .driver_models`). The autopilot needs none."""
    out = {}
    agents = dict.fromkeys(d for d in drivers if d != AUTOPILOT)   # a weighted name: once
    if not agents:
        return out
    from bevkit.env.pipelines import Pipeline
    from bevkit.eval.drive import models_for_agent
    for name in agents:
        agent, spec = _load_checked(name, obs, cfg)
        pipeline = Pipeline(spec)
        paths = models_for_agent(agent, spec, models)
        kinds = pipeline.model_kinds
        pipeline.check_available({k: paths[k] for k in kinds}, cfg)
        out[name] = {k: _checkout_relative(paths[k]) for k in kinds}
    return out


def _checkout_relative(path: str) -> str:
    """A checkpoint path for meta.json: relative to the checkout when inside it (so the
    dataset resumes from any working directory), else absolute."""
    from pathlib import Path
    from bevkit.env.perception import repo_root
    p = Path(path).resolve()
    try:
        return p.relative_to(repo_root().resolve()).as_posix()
    except ValueError:
        return str(p)


def make_driver(name: str, obs: str, models: dict, cfg):
    if name == AUTOPILOT:
        return AutopilotDriver()
    return AgentDriver(name, obs, models, cfg)


__all__ = ["AUTOPILOT", "AgentDriver", "AutopilotDriver", "driver_of", "make_driver",
           "resolve_drivers"]
