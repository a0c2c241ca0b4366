"""tools/vehicle_conflicts.py: the collision kinds, exactly, and both views on short suite
episodes (issue 7's diagnosis of the frozen agents' vehicle collisions)."""

import math

import pytest
import torch

from bevkit import BevkitError
from bevkit.models.roach_policy import RoachPolicy
from conftest import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("vehicle_conflicts")


def test_collision_kinds_from_the_other_vehicles_place_in_the_ego_frame(tool):
    kind = tool.collision_kind
    assert kind(4.3, 0.0, 0.0, 0.0) == "rear-end, lead stopped"
    assert kind(4.3, -1.4, math.radians(29), 0.29) == "rear-end, lead stopped"
    assert kind(4.3, 0.2, 0.0, 0.3) == "rear-end, lead moving"
    assert kind(3.0, 1.6, 0.0, 5.0) == "side, same direction"
    assert kind(3.0, -2.0, math.radians(90), 5.0) == "crossing"
    assert kind(3.0, -2.0, math.radians(-149), 5.0) == "crossing"
    assert kind(4.0, 1.0, math.radians(151), 0.0) == "oncoming"
    assert kind(4.0, 1.0, math.radians(-170) + 4 * math.pi, 0.0) == "oncoming"   # wrapped
    assert kind(-4.5, 0.0, 0.0, 6.0) == "hit from behind"


def test_collisions_are_the_ones_the_suite_counts(tool):
    from bevkit.eval.drive import run_episode
    # endless-cpu-x3 episode 23 (Town04, seed 4005): roach-cpu-s0 meets an oncoming car
    # 29.8 s in (this machine); the first 35 s of it
    eps = tool.select_episodes("endless-cpu-x3", 1, seconds=35.0, index=23)
    res = tool.collisions("roach-cpu-s0", eps)
    suite = run_episode("roach-cpu-s0", eps[0], "privileged")
    assert res["collisions"] == suite["counts"]["collision_vehicle"] >= 1
    assert sum(res["kinds"].values()) == res["collisions"] == len(res["rows"])
    assert res["km"] == pytest.approx(suite["completed_m"] / 1000.0, abs=1e-3)
    for r in res["rows"]:
        assert r["kind"] == tool.collision_kind(r["x"], r["y"], math.radians(
            r["rel_heading_deg"]), r["other_speed"])


def _fixed_driver(folder, throttle: bool):
    """A cpu-preset agent whose acceleration Beta leans to throttle (or to brake) everywhere."""
    from bevkit.agents import save_agent
    torch.manual_seed(0)
    policy = RoachPolicy(15, 96, 6)
    with torch.no_grad():
        policy.alpha.weight.zero_(), policy.beta.weight.zero_()
        policy.alpha.bias[0], policy.beta.bias[0] = (3.0, -3.0) if throttle else (-3.0, 3.0)
    save_agent(folder, policy, {"name": folder.name, "obs": "privileged", "preset": "cpu"})
    return str(folder)


def test_waiting_reads_every_agents_beta_on_the_autopilots_waiting_states(tool, tmp_path):
    # endless-cpu-x3 episode 13 (Town03, seed 3001): the autopilot stops behind a car 10.5 s in
    eps = tool.select_episodes("endless-cpu-x3", 1, seconds=12.5, index=13)
    go, stop = _fixed_driver(tmp_path / "go", True), _fixed_driver(tmp_path / "stop", False)
    res = tool.waiting([go, stop], eps)
    assert res["states"] > 0 and res["autopilot_mean_acc"] < 0      # the autopilot brakes
    assert list(res["agents"]) == [go, stop]          # keyed by the folders given
    a, b = res["agents"][go], res["agents"][stop]
    # softplus(3) + 1 and softplus(-3) + 1: the same concentration, mirrored modes
    conc = 2.0 + math.log1p(math.e ** 3) + math.log1p(math.e ** -3)
    assert a["concentration_median"] == b["concentration_median"] == round(conc, 2)
    assert a["mode_throttles"] == 1.0 and b["mode_throttles"] == 0.0
    assert a["mode_median"] == pytest.approx(-b["mode_median"], abs=1e-3) and a["mode_median"] > 0.9
    assert f"| {go} |" in tool.markdown(res)


def test_bad_requests_are_refused_with_a_clear_error(tool, capsys):
    with pytest.raises(BevkitError, match="--seconds cuts endless episodes"):
        tool.select_episodes("routes-cpu", 1, seconds=10.0)
    with pytest.raises(BevkitError, match="has no episode 99"):
        tool.select_episodes("endless-tiny", 1, index=99)
    assert tool.main(["collisions", "--agent", "roach-cpu-s0", "--agent", "roach-cpu-s1"]) == 2
    assert "give --agent once" in capsys.readouterr().err
    assert tool.main(["waiting", "--agent", "gt-tl-binary-cpu-s0"]) == 2   # another pipeline
