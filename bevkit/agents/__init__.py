"""Frozen driving agents: loadable by name (``roach-cpu-s0``) or by path.

An agent is a folder with ``policy.safetensors`` (the `RoachPolicy` weights) and ``agent.json``:
the policy spec (input shape, conv strides), the observation pipeline it was trained with, the
preset, the seed, the PPO hyper-parameters, the resolved simulator config, the bevkit version
and the git revision, and the training summary. Named agents live in this package folder
(``bevkit/agents/<name>/``); the harness only ever runs them, never trains them further.

>>> agent = load_agent("roach-cpu-s0")        # or load_agent("runs/roach-cpu-s0")
>>> action = agent.act(obs)                     # Beta mode, in [-1, 1]^2
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import torch

from bevkit import BevkitError, __version__

AGENTS_DIR = Path(__file__).resolve().parent
WEIGHTS = "policy.safetensors"
META = "agent.json"


def git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=AGENTS_DIR, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def available() -> list[str]:
    """Names of the agents shipped in the package."""
    return sorted(p.name for p in AGENTS_DIR.iterdir() if (p / META).is_file()
                  and (p / WEIGHTS).is_file())


def save_agent(folder: Path, policy, meta: dict) -> None:
    from safetensors.torch import save_file
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    tmp = folder / (WEIGHTS + ".tmp")
    save_file(state, str(tmp))
    tmp.replace(folder / WEIGHTS)
    meta = dict(meta)
    meta.setdefault("bevkit_version", __version__)
    meta.setdefault("git_revision", git_revision())
    meta["policy"] = policy.spec()
    (folder / META).write_text(json.dumps(meta, indent=2, sort_keys=True))


def resolve(name_or_path: str) -> Path:
    p = Path(name_or_path)
    for cand in (p, p / "agent", AGENTS_DIR / str(name_or_path)):
        if (cand / META).is_file() and (cand / WEIGHTS).is_file():
            return cand
    names = ", ".join(available()) or "none yet"
    raise BevkitError(f"no agent '{name_or_path}': give a shipped name ({names}) or a folder "
                      f"holding {META} and {WEIGHTS} (e.g. runs/NAME/agent)")


class Agent:
    """A frozen policy plus what it was trained with."""

    def __init__(self, folder: Path, meta: dict, policy):
        self.folder, self.meta, self.policy = folder, meta, policy
        self.name = meta.get("name", folder.name)
        self.pipeline = meta["obs"]
        self.preset = meta["preset"]
        self.env_preset = meta.get("env_preset", self.preset)     # the env it drives in

    @torch.no_grad()
    def act(self, obs: dict, deterministic: bool = True) -> np.ndarray:
        """One observation (or a batch) -> action(s) in [-1, 1]^2, the Beta mode by default."""
        bev = torch.as_tensor(np.asarray(obs["bev"]))
        meas = torch.as_tensor(np.asarray(obs["measurements"], np.float32))
        single = bev.ndim == 3
        if single:
            bev, meas = bev[None], meas[None]
        a, _, _ = self.policy.act(bev, meas, deterministic)
        a = a.numpy().astype(np.float32)
        return a[0] if single else a

    def check_obs(self, pipeline: str) -> None:
        from bevkit.env.pipelines import check_compatible
        check_compatible(self.pipeline, pipeline, f"agent '{self.name}'")


class Autopilot:
    """The privileged autopilot as a reference driver (``--agent autopilot``): the collector's
    expert (`bevkit.data.autopilot`) without perturbations. It reads the world, not the BEV, so
    the harness asks the env for its action (``RoachEnv(expert=True)``) instead of calling act."""

    name = "autopilot"
    uses_expert = True

    def __init__(self, preset: str = "cpu"):
        self.folder = Path(self.name)
        self.preset = self.env_preset = preset
        self.meta = {"name": self.name, "preset": preset, "obs": "privileged"}
        self.pipeline = "privileged"

    def act(self, obs: dict, info: dict) -> np.ndarray:
        return np.asarray(info["expert_action"], np.float32)

    def check_obs(self, pipeline: str) -> None:
        if pipeline != "privileged":
            raise BevkitError(f"the autopilot reads the simulator, not an observation pipeline: "
                              f"drop --obs {pipeline} (or use a trained agent)")


def load_agent(name_or_path: str, obs: str | None = None) -> Agent:
    """Load a frozen agent; with `obs`, refuse an incompatible observation pipeline."""
    if name_or_path == "autopilot":
        agent = Autopilot()
        if obs is not None:
            agent.check_obs(obs)
        return agent
    from safetensors.torch import load_file
    from bevkit.models.roach_policy import RoachPolicy
    from bevkit.config import check_version
    folder = resolve(name_or_path)
    try:
        meta = json.loads((folder / META).read_text())
        spec = meta["policy"]
    except (ValueError, KeyError, TypeError):
        raise BevkitError(f"{folder / META}: not a bevkit agent record (no policy spec); "
                          "give an agent folder written by bevkit train ppo") from None
    check_version((meta.get("env_config") or {}).get("schema_version", 1), str(folder / META))
    policy = RoachPolicy.from_spec(spec)
    policy.load_state_dict(load_file(str(folder / WEIGHTS)))
    policy.eval()
    agent = Agent(folder, meta, policy)
    if obs is not None:
        agent.check_obs(obs)
    return agent
