"""Closed-loop scoring (DS, RC, IS) and suites (issue 7)."""

import json

import pytest
import torch

from bevkit import BevkitError
from bevkit.eval.drive import SUITES, suite_episodes, suite_hash
from bevkit.eval.scoring import PENALTIES, infraction_score, score_episode, summarise


def ev(*kinds):
    return [{"type": k} for k in kinds]


def test_vehicle_collision_and_red_light_at_full_completion_give_042():
    s = score_episode(ev("collision_vehicle", "red_light"), 500.0, 500.0, 500.0, 0.0)
    assert s["RC"] == 1.0
    assert s["IS"] == pytest.approx(0.42)
    assert s["DS"] == pytest.approx(0.42)
    assert s["counts"]["collision_vehicle"] == 1 and s["counts"]["red_light"] == 1


def test_leaderboard_penalties():
    assert PENALTIES == {"collision_pedestrian": 0.50, "collision_vehicle": 0.60,
                         "collision_static": 0.65, "red_light": 0.70, "stop_sign": 0.80}
    for kind, p in PENALTIES.items():
        assert infraction_score({kind: 1}) == pytest.approx(p)
        assert infraction_score({kind: 2}) == pytest.approx(p * p)
    assert infraction_score({}) == 1.0


def test_outside_route_lanes_share_and_clean_episode():
    s = score_episode(ev("outside_route_lanes"), 250.0, 500.0, 400.0, 40.0)
    assert s["RC"] == 0.5 and s["IS"] == pytest.approx(0.9) and s["DS"] == pytest.approx(0.45)
    clean = score_episode([], 300.0, 300.0, 300.0, 0.0)
    assert clean["DS"] == clean["RC"] == clean["IS"] == 1.0


def test_deviation_and_blocked_carry_no_penalty_and_endless_rc_can_exceed_one():
    s = score_episode(ev("route_deviation", "blocked"), 800.0, 720.0, 800.0, 0.0)
    assert s["IS"] == 1.0 and s["RC"] == pytest.approx(800 / 720) and s["RC"] > 1


def test_per_km_rates_and_suite_means():
    a = score_episode(ev("collision_pedestrian"), 1000.0, 1000.0, 2000.0, 0.0)
    assert a["per_km"]["collision_pedestrian"] == pytest.approx(0.5)
    b = score_episode([], 500.0, 1000.0, 500.0, 0.0)
    m = summarise([a, b])
    assert m["DS"] == pytest.approx((0.5 + 0.5) / 2) and m["RC"] == pytest.approx(0.75)
    assert m["IS"] == pytest.approx(0.75) and m["driven_km"] == pytest.approx(2.5)
    assert m["per_km"]["collision_pedestrian"] == pytest.approx(0.4)


def test_suites_are_fixed_and_versioned():
    assert {"endless", "routes", "endless-cpu", "routes-cpu", "endless-tiny",
            "routes-tiny"} <= set(SUITES)
    eps = suite_episodes("endless-cpu")
    assert len(eps) == 12 and len({e["town"] for e in eps}) == 6
    assert all(e["duration_s"] == 180.0 for e in eps)
    assert eps == suite_episodes("endless-cpu")                  # same list every time
    assert suite_hash("endless-cpu") == suite_hash("endless-cpu")
    wide = suite_episodes("endless-cpu-x3")                      # endless-cpu's, then more seeds
    assert len(wide) == 36 and len({e["seed"] for e in wide}) == 36
    assert [(e["town"], e["seed"]) for e in eps] == [
        (e["town"], e["seed"]) for e in wide if e["seed"] % 1000 < 2]
    assert suite_hash("endless-cpu-x3") != suite_hash("endless-cpu")
    assert all(e["route_mode"] == "route" for e in suite_episodes("routes-tiny"))
    assert suite_episodes("endless")[0]["duration_s"] == 1200.0
    with pytest.raises(BevkitError, match="unknown suite"):
        suite_episodes("highway")


def test_drive_harness_on_a_tiny_suite(tmp_path):
    from bevkit.agents import save_agent
    from bevkit.eval.drive import code_hash, evaluate
    from bevkit.models.roach_policy import RoachPolicy
    save_agent(tmp_path / "a", RoachPolicy(15, 48, 6), {"name": "toy", "obs": "privileged",
                                                         "preset": "tiny", "seed": 0})
    res = evaluate(str(tmp_path / "a"), "routes-tiny", limit=1, progress=False,
                   video=str(tmp_path / "v"))
    e = res["episodes"][0]
    assert 0.0 <= e["RC"] <= 1.0 and 0.0 <= e["IS"] <= 1.0
    assert e["DS"] == pytest.approx(e["RC"] * e["IS"])
    assert (tmp_path / "v" / "routes-tiny-00-Town01.mp4").stat().st_size > 0
    assert "mean DS" in res["table"] and res["suite_version"] >= 1
    # the code that drove it is on record: results of other code are not paired per episode
    assert res["code_hash"] == code_hash()[:16] and res["git_revision"]
    assert res["platform"]["torch"] == torch.__version__ and res["platform"]["cpu"]
    with pytest.raises(BevkitError, match="cannot run with 'target_heatmap'"):
        evaluate(str(tmp_path / "a"), "routes-tiny", obs="target_heatmap", progress=False)


def test_drive_harness_in_parallel_workers(tmp_path):
    from bevkit.agents import save_agent
    from bevkit.eval.drive import evaluate
    from bevkit.models.roach_policy import RoachPolicy
    save_agent(tmp_path / "a", RoachPolicy(15, 48, 6), {"name": "toy", "obs": "privileged",
                                                         "preset": "tiny", "seed": 0})
    one = evaluate(str(tmp_path / "a"), "endless-tiny", workers=1, progress=False)
    two = evaluate(str(tmp_path / "a"), "endless-tiny", workers=2, progress=False)
    assert [e["DS"] for e in one["episodes"]] == [e["DS"] for e in two["episodes"]]


def test_drive_cache_resumes_an_interrupted_suite_and_keeps_evaluations_apart(tmp_path):
    import json

    import torch

    from bevkit.agents import save_agent
    from bevkit.eval.drive import evaluate
    from bevkit.models.roach_policy import RoachPolicy
    torch.manual_seed(0)
    save_agent(tmp_path / "a", RoachPolicy(15, 48, 6), {"name": "toy", "obs": "privileged",
                                                         "preset": "tiny", "seed": 0})
    cache = tmp_path / "cache"
    whole = evaluate(str(tmp_path / "a"), "endless-tiny", progress=False)
    # an interrupted run: only episode 0 finished, and episode 1's file was cut off mid-write
    first = evaluate(str(tmp_path / "a"), "endless-tiny", limit=1, progress=False,
                     cache=str(cache))
    (folder,) = cache.iterdir()                       # one evaluation, one fingerprint folder
    (folder / "episode-01.json").write_text('{"DS": 0.')
    stamp = (folder / "episode-00.json").stat().st_mtime_ns
    resumed = evaluate(str(tmp_path / "a"), "endless-tiny", progress=False, cache=str(cache))
    assert (folder / "episode-00.json").stat().st_mtime_ns == stamp     # reused, not re-run
    assert resumed["episodes"][0] == first["episodes"][0]
    timing = ("wall_s", "policy_ms_per_step")

    def scores(d):
        return {k: v for k, v in d.items() if k not in timing}
    assert [scores(e) for e in resumed["episodes"]] == [scores(e) for e in whole["episodes"]]
    assert scores(resumed["mean"]) == scores(whole["mean"])
    assert json.loads((folder / "episode-01.json").read_text())["DS"] == whole["episodes"][1]["DS"]
    # another agent's evaluation gets a folder of its own and leaves this one as it was
    torch.manual_seed(1)
    save_agent(tmp_path / "b", RoachPolicy(15, 48, 6), {"name": "toy", "obs": "privileged",
                                                         "preset": "tiny", "seed": 1})
    before = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    other = evaluate(str(tmp_path / "b"), "endless-tiny", limit=1, progress=False,
                     cache=str(cache))
    assert len(list(cache.iterdir())) == 2
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == before
    assert other["agent_folder"] != resumed["agent_folder"]


def test_compare_drives_counts_the_episodes_that_moved_and_refuses_other_suites(tmp_path):
    from conftest import load_tool
    tool = load_tool("compare_drives")

    def result(folder, ds, suite="endless-cpu", seeds=(1000, 1001, 2000)):
        eps = [{"town": f"Town0{s // 1000}", "seed": s, "DS": d} for s, d in zip(seeds, ds)]
        p = tmp_path / folder / "privileged" / "roach-cpu-s0.json"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps({"suite": suite, "agent": "roach-cpu-s0", "episodes": eps,
                                 "mean": {"DS": sum(ds) / len(ds)}}))

    result("old", [0.5, 0.8, 0.2])
    result("new", [0.5, 0.8, 0.5])
    res = tool.compare(tmp_path / "old", tmp_path / "new")
    (row,) = res["rows"]
    assert row["identical_episodes"] == 2 and row["delta"] == pytest.approx(0.1)
    assert row["largest_change"] == {"town": "Town02", "seed": 2000, "old": 0.2, "new": 0.5}
    assert res["experiments"]["privileged"]["new_DS"] == pytest.approx(0.6)
    assert "| privileged/roach-cpu-s0.json | 0.500 | 0.600 | +0.100 | 2/3 |" in tool.markdown(res)
    result("new", [0.5, 0.8], suite="endless-tiny", seeds=(1000, 1001))
    with pytest.raises(SystemExit, match="drove different episodes"):
        tool.compare(tmp_path / "old", tmp_path / "new")
