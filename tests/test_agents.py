"""The shipped frozen agents (bevkit/agents/): each loads, is named like its folder, was trained
with a pipeline whose observation it accepts, and acts in the action space."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bevkit.agents import AGENTS_DIR, available, load_agent
from bevkit.env.pipelines import Pipeline


@pytest.mark.parametrize("name", available())
def test_shipped_agent_loads_is_named_like_its_folder_and_acts(name):
    agent = load_agent(name)
    assert agent.name == name, "agent.json's name must match the folder (tables show it)"
    agent.check_obs(agent.pipeline)                          # its own pipeline is accepted
    channels, measurements = Pipeline(agent.pipeline).signature
    spec = agent.meta["policy"]
    assert spec["in_channels"] == len(channels) and spec["n_measurements"] == len(measurements)
    rng = np.random.default_rng(0)
    obs = {"bev": rng.integers(0, 256, spec["input_shape"], dtype=np.uint8),
           "measurements": np.zeros(spec["n_measurements"], np.float32)}
    a = agent.act(obs)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1.0)
    result = AGENTS_DIR / name / "eval-endless-cpu.json"
    if result.is_file():                                     # its suite score, for the tables
        r = json.loads(result.read_text())
        assert r["agent"] == name and r["trained_obs"] == agent.pipeline


def test_the_tables_agents_are_shipped():
    names = set(available())
    for s in (0, 1, 2):
        assert {f"roach-cpu-s{s}", f"roach-cpu-s{s}-warmstart"} <= names


@pytest.mark.parametrize("seed", (0, 1, 2))
def test_bc10_agents_are_ppo_from_the_shipped_warm_start_of_their_seed(seed):
    """roach-bc10-cpu-sS (reports/cpu/roach.md, session 33) are the PPO of roach-cpu-sS run
    again from the same warm start with the imitation weight 10 instead of 1. Fields added to
    the configs since session 4 are only in the newer agent."""
    meta = load_agent(f"roach-bc10-cpu-s{seed}").meta
    reference = load_agent(f"roach-cpu-s{seed}").meta
    assert meta["init"]["source"] == f"roach-cpu-s{seed}-warmstart" and meta["seed"] == seed
    assert (meta["ppo"]["bc_coef"], reference["ppo"]["bc_coef"]) == (10.0, 1.0)
    differ = {k for k, v in reference["ppo"].items() if meta["ppo"][k] != v}
    assert differ == {"bc_coef", "bc_steps", "max_minutes"}   # the warm start is loaded, not redone

    def same_where_both_have(new, old):
        return all(same_where_both_have(new[k], v) if isinstance(v, dict) else new[k] == v
                   for k, v in old.items())
    assert same_where_both_have(meta["env_config"], reference["env_config"])
    assert meta["obs"] == reference["obs"] == "privileged"
