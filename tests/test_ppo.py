"""The ROACH policy and the PPO trainer (issue 7)."""

import fcntl
import json
import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import load_tool
from gymnasium import spaces
from torch.distributions import Beta

from bevkit import BevkitError
from bevkit.env.roach_env import REASON_CODE
from bevkit.models.roach_policy import (RoachPolicy, beta_mode, conv_strides, default_layout,
                                        log_prob_action, log_prob_x)
from bevkit.train.ppo import (ACC_GO, ACC_NONE, ACC_STOP, exploration_loss,
                              exploration_targets, gae, get_ppo_config, train)


@pytest.mark.parametrize("size,flat", [(192, 1024), (96, 256), (48, 256)])
def test_policy_shapes_per_preset(size, flat):
    p = RoachPolicy(15, size, 6)
    assert p.flat == flat and p.spec()["input_shape"] == [15, size, size]
    if size == 192:
        assert p.strides == (2, 2, 2, 2, 2, 1)          # ROACH's encoder at paper size
    alpha, beta, v = p(torch.zeros(3, 15, size, size, dtype=torch.uint8), torch.zeros(3, 6))
    assert alpha.shape == (3, 2) and v.shape == (3,)
    assert (alpha > 1).all() and (beta > 1).all()      # softplus + 1
    assert not any(isinstance(m, torch.nn.Conv2d) and m.padding != (0, 0) for m in p.modules())
    assert conv_strides(64)                              # any other size adapts


def test_uint8_input_is_scaled_exactly_and_a_channels_last_policy_computes_the_same():
    torch.manual_seed(0)
    p = RoachPolicy(15, 48, 6).eval()
    bev = torch.randint(0, 256, (5, 15, 48, 48), dtype=torch.uint8)
    meas = torch.randn(5, 6)
    with torch.no_grad():
        ref = p(bev.float() / 255.0, meas)
        assert all(torch.equal(a, b) for a, b in zip(p(bev, meas), ref))   # uint8 path
        cl = RoachPolicy(15, 48, 6).eval()
        cl.load_state_dict(p.state_dict())
        cl.to(memory_format=torch.channels_last)
        assert cl.cnn[0].weight.is_contiguous(memory_format=torch.channels_last)
        for x in (bev, bev.contiguous(memory_format=torch.channels_last)):
            for a, b in zip(cl(x, meas), ref):     # another summation order: close, not equal
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    # the checks and saved agents get the weights in the default layout, the policy untouched
    assert default_layout(p) is p
    back = default_layout(cl)
    assert back is not cl and all(q.is_contiguous() for q in back.parameters())
    assert cl.cnn[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert not back.training and all(torch.equal(back.state_dict()[k], v)
                                     for k, v in cl.state_dict().items())
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(back(bev, meas), ref))


def test_beta_mode_and_log_prob_match_torch():
    torch.manual_seed(0)
    p = RoachPolicy(15, 48, 6)
    bev, meas = torch.rand(4, 15, 48, 48), torch.randn(4, 6)
    alpha, beta, _ = p(bev, meas)
    dist = Beta(alpha, beta)
    xs = torch.linspace(1e-3, 1 - 1e-3, 20001)
    for i in range(4):
        for d in range(2):
            dens = Beta(alpha[i, d], beta[i, d]).log_prob(xs)
            assert float(beta_mode(alpha, beta)[i, d].detach()) == pytest.approx(
                float(xs[dens.argmax()]), abs=2e-4)
    x = torch.rand(4, 2) * 0.98 + 0.01
    assert torch.allclose(log_prob_x(dist, x), dist.log_prob(x).sum(-1))
    a = 2 * x - 1
    assert torch.allclose(log_prob_action(dist, a), dist.log_prob(x).sum(-1) - 2 * math.log(2))
    act, xm, _ = p.act(bev, meas, deterministic=True)
    assert torch.allclose(act, 2 * beta_mode(alpha, beta) - 1, atol=1e-6)


def test_exploration_mask_covers_last_100_steps():
    T, N = 300, 3
    dones = np.zeros((T, N), bool)
    reasons = np.zeros((T, N), np.int64)
    dones[250, 0], reasons[250, 0] = True, REASON_CODE["collision"]
    dones[40, 1], reasons[40, 1] = True, REASON_CODE["blocked"]
    dones[120, 1], reasons[120, 1] = True, REASON_CODE["off_route"]
    acc, steer = exploration_targets(dones, reasons, 100)
    assert (acc[151:251, 0] == ACC_STOP).all() and (acc[:151, 0] == ACC_NONE).all()
    assert (acc[251:, 0] == ACC_NONE).all() and acc[:, 0].astype(bool).sum() == 100
    assert (acc[:41, 1] == ACC_GO).all() and (acc[41:, 1] == ACC_NONE).all()
    # the next episode's mask starts after the previous termination
    assert steer[41:121, 1].all() and not steer[:41, 1].any() and not steer[121:, 1].any()
    assert not acc[:, 2].any() and not steer[:, 2].any()
    for r in ("red_light", "pedestrian_bev"):
        reasons[250, 0] = REASON_CODE[r]
        assert (exploration_targets(dones, reasons, 100)[0][151:251, 0] == ACC_STOP).all()


def test_exploration_loss_is_kl_to_the_prior():
    alpha = torch.tensor([[2.5, 3.0], [4.0, 1.0]], requires_grad=True)
    beta = torch.tensor([[1.0, 3.0], [2.0, 1.0]])
    d = Beta(alpha, beta)
    none = exploration_loss(d, torch.tensor([ACC_NONE, ACC_NONE]), torch.tensor([False, False]))
    assert float(none.detach()) == 0.0
    go = exploration_loss(d, torch.tensor([ACC_GO, ACC_NONE]), torch.tensor([False, False]))
    assert float(go.detach()) == pytest.approx(0.0, abs=1e-6)    # already the prior Beta(2.5, 1)
    turn = exploration_loss(d, torch.tensor([ACC_NONE, ACC_NONE]), torch.tensor([True, True]))
    from torch.distributions import kl_divergence
    ref = kl_divergence(Beta(torch.ones(2), torch.ones(2)), Beta(alpha[:, 1], beta[:, 1])).mean()
    assert float(turn.detach()) == pytest.approx(float(ref.detach()))
    turn.backward()
    assert alpha.grad is not None


def test_gae_matches_a_direct_computation():
    r = torch.tensor([[1.0], [0.0], [2.0]])
    v = torch.tensor([[0.5], [0.2], [0.1]])
    d = torch.tensor([[0.0], [1.0], [0.0]])
    nv = torch.tensor([0.3])
    adv, ret = gae(r, v, d, nv, 0.9, 0.8)
    d2 = 2.0 + 0.9 * 0.3 - 0.1
    d1 = 0.0 - 0.2                       # terminal: no bootstrap
    d0 = 1.0 + 0.9 * 0.2 - 0.5
    assert torch.allclose(adv[:, 0], torch.tensor([d0 + 0.72 * d1, d1, d2]))
    assert torch.allclose(ret, adv + v)


def test_presets_are_dataclasses_with_roach_values():
    p = get_ppo_config("paper")
    assert (p.lr, p.adam_eps, p.n_envs * p.n_steps, p.batch_size, p.n_epochs) == (
        1e-5, 1e-5, 12288, 256, 20)
    assert (p.gamma, p.gae_lambda, p.clip, p.ent_coef, p.vf_coef, p.max_grad_norm) == (
        0.99, 0.9, 0.2, 0.01, 0.5, 0.5)
    assert (p.target_kl, p.kl_stop_factor, p.lr_halve_after, p.explore_coef,
            p.explore_steps) == (0.01, 1.5, 8, 0.05, 100)
    assert get_ppo_config("cpu").max_minutes <= 60
    with pytest.raises(BevkitError):
        get_ppo_config("huge")


class ToyTask(gym.Env):
    """A tiny task with the driving env's spaces: the bev tells which acceleration to take
    (+0.6 or -0.6, shown as a bright or dark frame and as the first measurement); reward
    1 - |a - target| - 0.2 |steer|, 16 steps."""

    def __init__(self):
        self.observation_space = spaces.Dict({
            "bev": spaces.Box(0, 255, (15, 48, 48), np.uint8),
            "measurements": spaces.Box(-1, 1, (6,), np.float32)})
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        self.target = 0.6 if self.np_random.random() < 0.5 else -0.6
        bev = np.full((15, 48, 48), 255 if self.target > 0 else 0, np.uint8)
        meas = np.zeros(6, np.float32)
        meas[0] = 1.0 if self.target > 0 else -1.0
        return {"bev": bev, "measurements": meas}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"reason": 0}

    def step(self, action):
        r = 1.0 - abs(float(action[0]) - self.target) - 0.2 * abs(float(action[1]))
        self.t += 1
        done = self.t >= 16
        return self._obs(), r, done, False, {"reason": REASON_CODE["timeout"] if done else 0}


def test_ppo_improves_the_return_on_a_tiny_task(tmp_path):
    ppo = get_ppo_config("tiny", n_envs=4, n_steps=64, batch_size=128, n_epochs=4, lr=1e-3,
                         total_steps=2048, target_kl=1.0, ent_coef=0.0)
    s = train(ppo, seed=0, out=tmp_path / "toy", env_fn=ToyTask, progress=False)
    curve = torch.load(tmp_path / "toy" / "last.pt", weights_only=True)["state"]["curve"]
    first = np.mean([c["ep_return"] for c in curve[:16]])
    last = np.mean([c["ep_return"] for c in curve[-16:]])
    assert last > first + 1.5, (first, last)   # random: about 4.5 of 16
    assert (tmp_path / "toy" / "curve.png").is_file() and s["global_step"] == 2048


def test_resume_continues_and_refuses_another_setup(tmp_path):
    ppo = get_ppo_config("tiny", total_steps=128)
    out = tmp_path / "run"
    train(ppo, seed=1, out=out, env_fn=ToyTask, progress=False)
    ppo.total_steps = 256
    s = train(ppo, seed=1, out=out, env_fn=ToyTask, progress=False)
    assert s["global_step"] == 256 and s["updates"] == 2
    saved = torch.load(out / "last.pt", weights_only=True)
    assert saved["state"]["resumes"] == 1
    with pytest.raises(BevkitError, match="resume it with those"):
        train(ppo, seed=2, out=out, env_fn=ToyTask, progress=False)
    before = (out / "last.pt").read_bytes()
    with pytest.raises(BevkitError, match=r"other hyper-parameters \(lr 0.0003 -> 0.001\)"):
        train(get_ppo_config("tiny", total_steps=512, lr=1e-3), seed=1, out=out,
              env_fn=ToyTask, progress=False)
    assert (out / "last.pt").read_bytes() == before
    # threads change how the same run executes, not what it learns: a resume may change them
    threads = torch.get_num_threads()
    s = train(get_ppo_config("tiny", total_steps=384, torch_threads=2), seed=1, out=out,
              env_fn=ToyTask, progress=False)
    torch.set_num_threads(threads)
    assert s["global_step"] == 384 and s["updates"] == 3
    # so does the memory layout (the preset trains channels-last); the saved agent is in the
    # default layout either way
    cl = torch.channels_last
    assert saved["policy"]["cnn.0.weight"].is_contiguous(memory_format=cl)
    s = train(get_ppo_config("tiny", total_steps=512, channels_last=False), seed=1, out=out,
              env_fn=ToyTask, progress=False)
    saved = torch.load(out / "last.pt", weights_only=True)
    assert s["global_step"] == 512 and not saved["policy"]["cnn.0.weight"].is_contiguous(
        memory_format=cl)
    from safetensors.torch import load_file

    from bevkit.agents import WEIGHTS
    assert all(w.is_contiguous() for w in load_file(str(out / "agent" / WEIGHTS)).values())


def test_a_second_trainer_on_a_run_folder_in_use_is_refused(tmp_path):
    from bevkit.train.runlock import claim, release
    out = tmp_path / "run"
    train(get_ppo_config("tiny", total_steps=128), seed=1, out=out, env_fn=ToyTask,
          progress=False)
    before = (out / "last.pt").read_bytes()
    # another process training this folder: a second descriptor's flock conflicts like one
    fd = os.open(out, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with pytest.raises(BevkitError, match="being trained by another process"):
        train(get_ppo_config("tiny", total_steps=256), seed=1, out=out, env_fn=ToyTask,
              progress=False)
    os.close(fd)
    claim(out)
    release(out)            # claim and release in this process leave the folder free
    assert (out / "last.pt").read_bytes() == before
    s = train(get_ppo_config("tiny", total_steps=256), seed=1, out=out, env_fn=ToyTask,
              progress=False)   # the lock went with its holder
    assert s["global_step"] == 256


def test_hyperparameter_overrides_are_typed_and_bad_ones_refused():
    from bevkit.train.ppo import parse_hyperparameters
    hp = parse_hyperparameters(["bc_steps=48e3", "lr=3e-4", "towns=Town01,Town03"])
    cfg = get_ppo_config("cpu", **hp)
    assert (cfg.bc_steps, cfg.lr, cfg.towns) == (48000, 3e-4, ("Town01", "Town03"))
    with pytest.raises(BevkitError, match="expects NAME=VALUE"):
        parse_hyperparameters(["bc_steps"])
    with pytest.raises(BevkitError, match="unknown PPO hyper-parameter 'bc_stpes'"):
        parse_hyperparameters(["bc_stpes=1"])
    with pytest.raises(BevkitError, match="PPO setting: 'bc_steps' must be int, got 'many'"):
        get_ppo_config("cpu", bc_steps="many")
    # booleans by their words: bool("false") is True, so "false" must not be read that way
    assert get_ppo_config("cpu", **parse_hyperparameters(["channels_last=false"])).channels_last \
        is False
    assert get_ppo_config("cpu", select_best="True", channels_last="0").select_best is True
    assert get_ppo_config("cpu", channels_last=False).channels_last is False
    assert get_ppo_config("cpu", channels_last="off").channels_last is False   # config's words
    with pytest.raises(BevkitError,
                       match="PPO setting: 'channels_last' must be true or false, got 'maybe'"):
        get_ppo_config("cpu", channels_last="maybe")


def test_cli_train_ppo_with_a_bad_hp_exits_2_and_writes_nothing(tmp_path, capsys):
    from bevkit.cli import main
    assert main(["train", "ppo", "--preset", "tiny", "--out", str(tmp_path / "r"),
                 "--hp", "gamma=high"]) == 2
    assert "gamma" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_cli_train_ppo_with_a_missing_init_agent_exits_2_and_writes_nothing(tmp_path, capsys):
    from bevkit.cli import main
    assert main(["train", "ppo", "--preset", "tiny", "--out", str(tmp_path / "r"),
                 "--init", "no-such-agent"]) == 2
    assert "no agent 'no-such-agent'" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_agent_trained_with_one_pipeline_is_refused_with_another(tmp_path):
    from bevkit.agents import load_agent, save_agent
    save_agent(tmp_path / "a", RoachPolicy(15, 48, 6), {"name": "toy", "obs": "privileged",
                                                         "preset": "tiny", "seed": 0})
    agent = load_agent(str(tmp_path / "a"), obs="privileged")
    a = agent.act({"bev": np.zeros((15, 48, 48), np.uint8),
                   "measurements": np.zeros(6, np.float32)})
    assert a.shape == (2,) and np.abs(a).max() <= 1
    load_agent(str(tmp_path / "a"), obs="pred_road_lane")        # same meaning: allowed
    with pytest.raises(BevkitError, match="'toy' was trained with observation pipeline "
                                          "'privileged'.*cannot run with 'no_road_lane'"):
        load_agent(str(tmp_path / "a"), obs="no_road_lane")
    with pytest.raises(BevkitError, match="no agent"):
        load_agent(str(tmp_path / "missing"))


def test_init_fine_tunes_a_frozen_agent_and_records_it(tmp_path):
    from safetensors.torch import load_file
    ppo = get_ppo_config("tiny", total_steps=128)
    train(ppo, seed=0, out=tmp_path / "base", env_fn=ToyTask, progress=False)
    base = load_file(str(tmp_path / "base" / "agent" / "policy.safetensors"))
    # no steps: the saved policy is the init agent's, weight for weight
    train(get_ppo_config("tiny", total_steps=0), seed=3, out=tmp_path / "copy", env_fn=ToyTask,
          progress=False, init=str(tmp_path / "base" / "agent"))
    copy = load_file(str(tmp_path / "copy" / "agent" / "policy.safetensors"))
    assert all(torch.equal(base[k], copy[k]) for k in base)
    # one update moves it, and train.json and the agent record where it started
    out = tmp_path / "ft"
    s = train(ppo, seed=3, out=out, env_fn=ToyTask, progress=False,
              init=str(tmp_path / "base" / "agent"))
    ft = load_file(str(out / "agent" / "policy.safetensors"))
    assert s["global_step"] == 128 and not all(torch.equal(base[k], ft[k]) for k in base)
    rec = json.loads((out / "train.json").read_text())["init"]
    assert rec["agent"] == "base" and rec["source"] == str(tmp_path / "base" / "agent")
    assert rec["global_step"] == 128 and rec["obs"] == "privileged"
    assert json.loads((out / "agent" / "agent.json").read_text())["init"]["agent"] == "base"
    # a resume keeps the start; another --init is refused, the state left as it was
    before = (out / "last.pt").read_bytes()
    with pytest.raises(BevkitError, match="started from .*base/agent, not --init other"):
        train(ppo, seed=3, out=out, env_fn=ToyTask, progress=False, init="other")
    assert (out / "last.pt").read_bytes() == before
    with pytest.raises(BevkitError, match="started from scratch, not --init"):
        train(ppo, seed=0, out=tmp_path / "base", env_fn=ToyTask, progress=False,
              init=str(tmp_path / "base" / "agent"))


def test_policy_ema_averages_the_weights_across_updates_and_resumes(tmp_path):
    from safetensors.torch import load_file
    train(get_ppo_config("tiny", total_steps=128), seed=0, out=tmp_path / "base",
          env_fn=ToyTask, progress=False)
    start = load_file(str(tmp_path / "base" / "agent" / "policy.safetensors"))
    out = tmp_path / "ema"

    def run(steps):
        train(get_ppo_config("tiny", total_steps=steps, policy_ema=0.75), seed=3, out=out,
              env_fn=ToyTask, progress=False, init=str(tmp_path / "base" / "agent"))
        saved = torch.load(out / "last.pt", weights_only=True)
        agent = load_file(str(out / "agent" / "policy.safetensors"))
        return saved, agent

    # one update: the average is 0.75 x the starting policy + 0.25 x the updated one
    saved, agent = run(128)
    live = saved["policy"]
    assert all(torch.allclose(agent[k], 0.75 * start[k] + 0.25 * live[k], atol=1e-6)
               for k in start)
    assert not all(torch.equal(agent[k], live[k]) for k in start)
    assert all(torch.equal(saved["policy_ema"]["module." + k], agent[k]) for k in start)
    # a resume goes on from the saved average, not from the live policy
    saved2, agent2 = run(256)
    assert saved2["state"]["resumes"] == 1
    assert all(torch.allclose(agent2[k], 0.75 * agent[k] + 0.25 * saved2["policy"][k],
                              atol=1e-6) for k in start)
    # off (the presets), agent/ is the live policy itself
    saved, agent = torch.load(tmp_path / "base" / "last.pt", weights_only=True), start
    assert "policy_ema" not in saved
    assert all(torch.equal(agent[k], saved["policy"][k]) for k in start)
    # the setting is part of what the run learns: a resume with another is refused
    with pytest.raises(BevkitError, match=r"other hyper-parameters \(policy_ema 0.75 -> 0.0\)"):
        train(get_ppo_config("tiny", total_steps=384), seed=3, out=out, env_fn=ToyTask,
              progress=False, init=str(tmp_path / "base" / "agent"))


def test_a_resume_reads_a_hyperparameter_the_run_predates_as_its_default(tmp_path):
    out = tmp_path / "old"
    train(get_ppo_config("tiny", total_steps=128), seed=1, out=out, env_fn=ToyTask,
          progress=False)
    saved = torch.load(out / "last.pt", weights_only=True)
    del saved["meta"]["ppo"]["policy_ema"]          # as a run saved before the field existed
    torch.save(saved, out / "last.pt")
    before = (out / "last.pt").read_bytes()
    with pytest.raises(BevkitError, match=r"other hyper-parameters \(policy_ema 0.0 -> 0.5\)"):
        train(get_ppo_config("tiny", total_steps=256, policy_ema=0.5), seed=1, out=out,
              env_fn=ToyTask, progress=False)
    assert (out / "last.pt").read_bytes() == before
    s = train(get_ppo_config("tiny", total_steps=256), seed=1, out=out, env_fn=ToyTask,
              progress=False)
    assert s["global_step"] == 256


def test_init_is_refused_with_a_warm_start_or_other_channels(tmp_path):
    from bevkit.agents import save_agent
    save_agent(tmp_path / "a", RoachPolicy(15, 48, 6), {"name": "toy", "obs": "privileged",
                                                         "preset": "tiny", "seed": 0})
    with pytest.raises(BevkitError, match="no imitation warm start: drop --hp bc_steps=64"):
        train(get_ppo_config("tiny", bc_steps=64), out=tmp_path / "r1", env_fn=ToyTask,
              progress=False, init=str(tmp_path / "a"))
    with pytest.raises(BevkitError, match="'toy' was trained with observation pipeline "
                                          "'privileged'.*cannot run with 'no_road_lane'"):
        train(get_ppo_config("tiny"), obs="no_road_lane", out=tmp_path / "r2", env_fn=ToyTask,
              progress=False, init=str(tmp_path / "a"))
    save_agent(tmp_path / "b", RoachPolicy(15, 48, 6), {"name": "cpu-toy", "obs": "privileged",
                                                         "preset": "cpu", "seed": 0})
    with pytest.raises(BevkitError, match="trained at preset 'cpu', this run is 'tiny'"):
        train(get_ppo_config("tiny"), out=tmp_path / "r3", env_fn=ToyTask, progress=False,
              init=str(tmp_path / "b"))
    with pytest.raises(BevkitError, match="no agent 'nowhere'"):
        train(get_ppo_config("tiny"), out=tmp_path / "r4", env_fn=ToyTask, progress=False,
              init="nowhere")
    assert not (tmp_path / "r1" / "last.pt").exists()
    assert not list((tmp_path / "r2").glob("*.pt"))


# -------------------------------------------------------------------------------------------------
# imitation warm start (DAgger on the autopilot)
# -------------------------------------------------------------------------------------------------
def test_env_expert_action_is_the_autopilots_and_drives():
    from bevkit.data.autopilot import Autopilot
    from bevkit.env.roach_env import RoachEnv
    env = RoachEnv(preset="tiny", towns=["Town01"], expert=True)
    o, info = env.reset(seed=3)
    c = Autopilot(env.world.cfg)(env.world)
    np.testing.assert_allclose(info["expert_action"], [c.throttle - c.brake, c.steer], atol=1e-6)
    start = info["route_completed_m"]
    for _ in range(100):                  # following the label drives the route, no termination
        o, r, term, trunc, info = env.step(info["expert_action"])
        assert not term and not trunc
    assert info["route_completed_m"] - start > 20.0
    assert "expert_action" not in RoachEnv(preset="tiny", towns=["Town01"]).reset(seed=3)[1]


class ExpertToyTask(ToyTask):
    """ToyTask with the optimal action as the expert's label in the info (and the cue in the
    4th measurement: the warm start randomises the first three, the previous controls)."""

    def _obs(self):
        o = super()._obs()
        o["measurements"][3], o["measurements"][0] = o["measurements"][0], 0.0
        return o

    def reset(self, *, seed=None, options=None):
        o, info = super().reset(seed=seed, options=options)
        return o, {**info, "expert_action": np.array([self.target, 0.0], np.float32)}

    def step(self, action):
        o, r, term, trunc, info = super().step(action)
        return o, r, term, trunc, {**info, "expert_action": np.array([self.target, 0.0],
                                                                      np.float32)}


def test_imitation_warm_start_learns_the_experts_action():
    from bevkit.train.ppo import imitation_warmstart, make_vector_env
    torch.manual_seed(0)
    torch.set_num_threads(1)
    ppo = get_ppo_config("tiny", n_envs=4, bc_steps=512, bc_rounds=2, bc_epochs=8,
                         bc_lr=2e-3, batch_size=64)
    envs = make_vector_env(ppo, "privileged", "tiny", seed=0, env_fn=ExpertToyTask)
    policy = RoachPolicy(15, 48, 6)
    o, infos = envs.reset(seed=[1, 2, 3, 4])
    o, infos, stats = imitation_warmstart(policy, envs, o, infos, ppo, seed=0, progress=False)
    envs.close()
    assert stats["env_steps"] == 512 and [r["expert_share"] for r in stats["rounds"]] == [1, .5]
    assert stats["rounds"][-1]["value_loss"] < 40.0          # returns of 16 steps, up to ~16
    for target, level in ((0.6, 255), (-0.6, 0)):
        bev = torch.full((1, 15, 48, 48), level, dtype=torch.uint8)
        meas = torch.zeros(1, 6)
        meas[0, 3] = 1.0 if target > 0 else -1.0
        a, _, _ = policy.act(bev, meas, deterministic=True)
        assert abs(float(a[0, 0]) - target) < 0.15, (target, a)
        assert abs(float(a[0, 1])) < 0.15


def test_train_with_warm_start_keeps_the_imitation_agent_and_resumes_without_redoing_it(
        tmp_path):
    torch.set_num_threads(1)
    ppo = get_ppo_config("tiny", bc_steps=128, bc_rounds=1, bc_epochs=1, total_steps=128,
                         towns=("Town01",))
    out = tmp_path / "ws"
    train(ppo, seed=0, out=out, progress=False)
    warm = json.loads((out / "agent-warmstart" / "agent.json").read_text())
    assert warm["name"] == json.loads((out / "train.json").read_text())["name"] + "-warmstart"
    state = torch.load(out / "last.pt", weights_only=True)["state"]
    assert state["bc"]["env_steps"] == 128 and state["global_step"] == 128
    ppo.total_steps = 256
    train(ppo, seed=0, out=out, progress=False)          # resumes: PPO only, no second warm start
    state = torch.load(out / "last.pt", weights_only=True)["state"]
    assert state["global_step"] == 256 and state["resumes"] == 1
    assert len(state["bc"]["rounds"]) == 1


def test_autopilot_reference_agent_drives_the_suite_without_infractions():
    from bevkit.eval.drive import evaluate
    res = evaluate("autopilot", "endless-tiny", limit=1, progress=False)
    ep = res["episodes"][0]
    assert res["agent"] == "autopilot" and res["obs"] == "privileged"
    assert ep["RC"] > 0.5 and ep["IS"] == 1.0, ep
    from bevkit.agents import load_agent
    with pytest.raises(BevkitError, match="drop --obs no_road_lane"):
        load_agent("autopilot", obs="no_road_lane")


def test_brake_weight_weighs_the_experts_braking_samples():
    from torch.distributions import Beta
    from bevkit.train.ppo import imitation_loss
    dist = Beta(torch.tensor([[2.0, 3.0], [4.0, 2.0]]), torch.tensor([[3.0, 3.0], [2.0, 2.0]]))
    x = torch.tensor([[0.1, 0.5], [0.9, 0.5]])          # sample 0 brakes, sample 1 accelerates
    per_sample = torch.stack([imitation_loss(Beta(dist.concentration1[i:i + 1],
                                                  dist.concentration0[i:i + 1]),
                                             x[i:i + 1], 20.0) for i in range(2)])
    assert torch.allclose(imitation_loss(dist, x, 20.0), per_sample.mean())
    assert torch.allclose(imitation_loss(dist, x, 20.0, brake_weight=4.0),
                          (4 * per_sample[0] + per_sample[1]) / 5)


def test_select_best_keeps_the_policy_of_the_best_held_out_evaluation(tmp_path):
    torch.set_num_threads(1)
    ppo = get_ppo_config("tiny", bc_steps=64, bc_rounds=1, bc_epochs=1, total_steps=256,
                         towns=("Town01",), eval_every=1, eval_episodes=1, eval_steps=20,
                         select_best=True)
    out = tmp_path / "sel"
    train(ppo, seed=0, out=out, progress=False)
    state = torch.load(out / "last.pt", weights_only=True)["state"]
    evals = state["evals"]
    assert [e["step"] for e in evals] == [0, 128, 256]   # the warm start, then each update
    best = max(evals, key=lambda e: e["DS"])             # the first of equal DS is kept
    assert state["best"]["step"] == best["step"] and state["best"]["DS"] == best["DS"]
    meta = json.loads((out / "agent-best" / "agent.json").read_text())
    assert meta["training"]["global_step"] == best["step"]
    assert meta["last_eval"]["DS"] == best["DS"]
    # tools/ppo_runs.py reads the same figures back, the best check marked once
    tool = load_tool("ppo_runs")
    row = tool.summarize(out)
    assert [c["DS"] for c in row["checks"]] == [e["DS"] for e in evals]
    assert [c["step"] for c in row["checks"] if c["best"]] == [best["step"]]
    assert row["ppo_steps"] == 256 and row["warm_start_labels"] == 64
    assert row["warm_start_rounds"] == 1 and row["check_episodes"] == 1
    assert f"**{best['DS']:.3f}**" in tool.markdown([row])
    assert tool.main([str(tmp_path)]) == 2                # no last.pt: a clear error, exit 2


def test_held_out_check_scores_the_same_in_worker_processes():
    # each episode is seeded on its own, so spreading them over processes (each with its own
    # env, running another subset in another order) must not change a single score
    from bevkit.train.ppo import evaluate_policy
    torch.manual_seed(0)
    policy = RoachPolicy(15, 48, 6).eval()
    with torch.no_grad():                  # a driver that accelerates, so the episodes differ
        policy.alpha.bias[0], policy.beta.bias[0] = 3.0, -3.0
    one = evaluate_policy(policy, "privileged", "tiny", 3, 40, towns=("Town01", "Town02"))
    two = evaluate_policy(policy, "privileged", "tiny", 3, 40, towns=("Town01", "Town02"),
                          workers=2)
    assert one == two and one["RC"] > 0.0


def test_a_policy_that_ignores_controls_is_blind_to_them_and_reloads_so(tmp_path):
    from bevkit.agents import load_agent, save_agent
    torch.manual_seed(0)
    policy = RoachPolicy(15, 48, 6, ignore_controls=True)
    bev = torch.randint(0, 255, (1, 15, 48, 48), dtype=torch.uint8)
    meas = torch.tensor([[0.0, 0.0, 0.6, 0.2, 0.0, 0.0]])
    other = torch.tensor([[1.0, -0.5, 0.0, 0.2, 0.0, 0.0]])       # other controls, same speed
    faster = torch.tensor([[0.0, 0.0, 0.6, 0.2, 5.0, 0.0]])
    assert torch.equal(policy(bev, meas)[0], policy(bev, other)[0])
    assert not torch.equal(policy(bev, meas)[0], policy(bev, faster)[0])
    save_agent(tmp_path / "a", policy, {"name": "a", "obs": "privileged", "preset": "tiny"})
    agent = load_agent(str(tmp_path / "a"), "privileged")
    assert agent.policy.ignore_controls
    assert not RoachPolicy.from_spec({k: v for k, v in policy.spec().items()
                                      if k != "ignore_controls"}).ignore_controls


def test_steps_like_trains_as_many_steps_as_another_run(tmp_path, capsys):
    from bevkit.cli import main
    from bevkit.train.ppo import steps_reached
    train(get_ppo_config("tiny", total_steps=256), seed=0, out=tmp_path / "base", env_fn=ToyTask,
          progress=False)
    assert steps_reached(tmp_path / "base") == 256
    with pytest.raises(BevkitError, match=r"--steps-like .*none: there is no .*last.pt; train "
                                          r"that run first"):
        steps_reached(tmp_path / "none")
    (tmp_path / "other").mkdir()
    torch.save({"state": {"global_step": 5}}, tmp_path / "other" / "last.pt")
    with pytest.raises(BevkitError, match="is not the resume state of a PPO run"):
        steps_reached(tmp_path / "other")
    # the CLI refuses a missing run before writing anything, and --steps with --steps-like
    out = tmp_path / "new"
    assert main(["train", "ppo", "--preset", "tiny", "--out", str(out), "--steps-like",
                 str(tmp_path / "none")]) == 2
    assert "there is no" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit) as e:
        main(["train", "ppo", "--preset", "tiny", "--out", str(out), "--steps", "64",
              "--steps-like", str(tmp_path / "base")])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_cli_train_ppo_with_a_missing_perception_checkpoint_exits_2_and_writes_nothing(
        tmp_path, capsys, monkeypatch):
    from bevkit.cli import main
    from bevkit.env.perception import ENV_VAR
    monkeypatch.setenv(ENV_VAR, f"redlight={tmp_path / 'nope'}")
    out = tmp_path / "run"
    assert main(["train", "ppo", "--preset", "tiny", "--obs", "pred_tl_binary", "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err
    assert "red-light classifier checkpoint at" in err and "does not exist" in err
    assert not out.exists()
