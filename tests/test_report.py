"""`bevkit report` on a folder of fixture results (issue 8): the tables, exactly."""

from __future__ import annotations

import json

import pytest

from bevkit import BevkitError
from bevkit.cli import main
from bevkit.report.study import findings, goal_lines, mean_std, same_agents_ds, write_report


def _iou(classes: dict, frames=100):
    return {"split": "val", "frames": frames, "miou": sum(classes.values()) / len(classes),
            "classes": {c: {"iou": v, "best_threshold": 0.45, "best_iou": v + 0.01}
                        for c, v in classes.items()}}


def _drive(agent, ds, rc, is_):
    return {"agent": agent, "suite": "endless-cpu", "mean": {"DS": ds, "RC": rc, "IS": is_}}


@pytest.fixture
def results(tmp_path):
    root = tmp_path / "cpu"
    for name, classes in (("simplebev-4c", {"road": 0.9, "lane": 0.5, "vehicle": 0.6,
                                            "pedestrian": 0.1}),
                          ("simplebev-2c", {"road": 0.95, "lane": 0.7})):
        (root / name).mkdir(parents=True)
        (root / name / "iou_val.json").write_text(json.dumps(_iou(classes)))
    for exp, rows in (("privileged", [("roach-cpu-s0", 0.8, 0.9, 0.85),
                                      ("roach-cpu-s1", 0.6, 0.8, 0.75)]),
                      ("pred_road_lane", [("roach-cpu-s0", 0.75, 0.85, 0.8)]),
                      ("pred_route_frozen", [("roach-cpu-s0", 0.7, 0.9, 0.8)]),
                      ("tl_flag_measurement", [("tlflag-cpu-s0", 0.02, 0.1, 0.9)]),
                      ("gt_tl_binary", [("gt-tl-binary-cpu-s1", 0.65, 0.8, 0.8)]),
                      ("pred_tl_binary_frozen", [("gt-tl-binary-cpu-s1", 0.55, 0.7, 0.8)]),
                      ("reference", [("autopilot", 0.95, 0.95, 1.0)])):
        d = root / "drive" / exp
        d.mkdir(parents=True)
        for agent, ds, rc, is_ in rows:
            (d / f"{agent}.json").write_text(json.dumps(_drive(agent, ds, rc, is_)))
    return root


def test_report_tables_exactly(results, capsys):
    assert main(["report", "--out", str(results), "--preset", "cpu"]) == 0
    text = (results / "README.md").read_text()
    assert ("| lane | 0.756 | 0.700 | 0.45 | 0.710 |\n"
            "| road | 0.924 | 0.950 | 0.45 | 0.960 |") in text                   # Table 4.2
    assert "| pedestrian | 0.013 | 0.100 | 0.45 | 0.110 |" in text               # Table 4.1
    # Table 4.3: mean +- sample std over two agents; one agent has no std; missing rows say so
    assert ("| privileged expert | 0.778 +- 0.192 | 0.927 +- 0.159 | 0.785 +- 0.089 | "
            "0.700 +- 0.141 | 0.850 +- 0.071 | 0.800 +- 0.071 | - | roach-cpu-s0, roach-cpu-s1 |"
            ) in text
    assert ("| predicted roads and lanes (no fine-tuning) | 0.729 +- 0.196 | 0.844 +- 0.228 | "
            "0.813 +- 0.011 | 0.750 | 0.850 | 0.800 | 0.800 | roach-cpu-s0 |") in text
    assert ("| target heatmap instead of the route | 0.018 +- 0.012 | 0.027 +- 0.011 | "
            "0.858 +- 0.041 | not run | not run | not run | - | - |") in text
    assert ("| binary light flag in the measurement vector | < 0.05 | - | - | 0.020 | 0.100 | "
            "0.900 | 0.800 | tlflag-cpu-s0 |") in text
    # findings name each conclusion's outcome, against the privileged agents of the same seeds
    # (roach-cpu-s0 alone: 0.75 - 0.80, not 0.75 - 0.70 over both seeds)
    assert "Predicted roads and lanes cost little without fine-tuning (thesis -0.049 DS): " \
           "reproduced (bevkit -0.050 against the same seeds' privileged agents)." in text
    assert "The light flag in the measurement vector fails (thesis DS < 0.05): reproduced " \
           "(bevkit 0.020 vs privileged 0.800, same seeds)." in text
    assert "A target heatmap cannot replace the route (thesis DS 0.018): not run." in text
    # Table 4.6: a seed-1 agent is paired with roach-cpu-s1 (0.6); the frozen swap has its row
    assert ("| ground-truth binary light channel | 0.747 +- 0.073 | 0.908 +- 0.034 | "
            "0.791 +- 0.069 | 0.650 | 0.800 | 0.800 | 0.600 | gt-tl-binary-cpu-s1 |") in text
    assert ("| ground-truth-channel agents with the predicted channel (no fine-tuning; not in "
            "the thesis) | - | - | - | 0.550 | 0.700 | 0.800 | 0.600 | gt-tl-binary-cpu-s1 |"
            ) in text
    assert "One binary light channel is enough (thesis 0.747): reproduced (bevkit 0.650 vs " \
           "privileged 0.600, same seeds)." in text
    assert "classifier's channel, no fine-tuning: DS 0.550 against 0.650 with the " \
           "ground-truth channel (-0.100)." in text
    # Table 4.5: the frozen route swap has its row, paired with roach-cpu-s0 (0.8)
    assert ("| privileged agents with the predicted route (no fine-tuning; not in the thesis) "
            "| - | - | - | 0.700 | 0.900 | 0.800 | 0.800 | roach-cpu-s0 |") in text
    assert "route model's route, no fine-tuning: DS 0.700 against 0.800 with the privileged " \
           "route, same seeds (-0.100)." in text
    # the autopilot is a reference row of its own, not part of any thesis table
    assert "| reference driver | autopilot | endless-cpu | 0 | 0.950 | 0.950 | 1.000 |" in text
    assert text.count("autopilot") == 1


def test_the_red_light_section_adds_a_test_collection_when_there_is_one(results):
    red = results / "redlight"
    (red / "test").mkdir(parents=True)
    for folder, data, table in ((red, "datasets/a", "| val table |"),
                                (red / "test", "datasets/a-test", "| test table |")):
        (folder / "redlight_val.json").write_text(json.dumps({"ckpt": "runs/rl", "data": data}))
        (folder / "redlight_val.md").write_text(table + "\n")
    text = write_report(results)
    section = text[text.index("### Red-light classifier"):text.index("## Closed loop")]
    assert section.index("| val table |") < section.index("| test table |")
    assert "On a held-out test collection, `datasets/a-test` (an evaluation-only dataset, " \
           "`bevkit collect --val-share 1`), the classifier `runs/rl`:\n\n| test table |" in section
    (red / "test" / "redlight_val.json").unlink()
    assert "test table" not in write_report(results)


def test_report_refuses_missing_folder_and_bad_json(tmp_path, results, capsys):
    assert main(["report", "--out", str(tmp_path / "nothing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (results / "simplebev-2c" / "iou_val.json").write_text("{broken")
    with pytest.raises(BevkitError, match="not valid JSON"):
        write_report(results)


def test_mean_std_is_the_sample_std():
    assert mean_std([]) == (None, None)
    assert mean_std([0.5]) == (0.5, None)
    m, s = mean_std([0.8, 0.6])
    assert m == pytest.approx(0.7) and s == pytest.approx(0.1414213562)


def test_closed_loop_strip_writes_one_column_per_frame(tmp_path):
    import cv2
    import torch

    from bevkit.agents import save_agent
    from bevkit.models.roach_policy import RoachPolicy
    from bevkit.report.figures import CAPTION_PX, closed_loop_strip
    torch.manual_seed(0)
    save_agent(tmp_path / "a", RoachPolicy(15, 48, 6), {"name": "toy", "obs": "privileged",
                                                         "preset": "tiny", "seed": 0})
    res = closed_loop_strip(str(tmp_path / "a"), None, tmp_path / "f" / "strip.png",
                            suite="endless-tiny", frames=3, every_s=0.5, start_s=0.5, tile_px=48)
    img = cv2.imread(str(tmp_path / "f" / "strip.png"))
    # 3 columns of 48 px with 4 px gaps; cameras (3 side by side, 48 px wide), 2 captioned BEVs
    # and the column caption
    cam_h = round(48 * 160 / (3 * 320))    # tiny cameras keep the rig's 2:1 aspect
    assert img.shape[1] == 3 * 48 + 2 * 4 and res["frames"] == 3
    assert img.shape[0] == CAPTION_PX + cam_h + 2 * (CAPTION_PX + 48)
    with pytest.raises(BevkitError, match="--episode 7 is not in suite endless-tiny; choose one of 0-1"):
        closed_loop_strip(str(tmp_path / "a"), None, tmp_path / "x.png", suite="endless-tiny",
                          episode=7)


def report_of(root, drive: dict) -> str:
    """The report of a results folder holding just ``drive`` (experiment -> result rows)."""
    for exp, rows in drive.items():
        (root / "drive" / exp).mkdir(parents=True)
        for r in rows:
            (root / "drive" / exp / f"{r['agent']}.json").write_text(json.dumps(r))
    return write_report(root)


def test_paired_differences_match_episodes_by_index_and_pool_agents(tmp_path):
    from bevkit.report.study import paired_differences

    def res(agent, ds_by_index):
        m = sum(ds_by_index.values()) / len(ds_by_index)
        return {"agent": agent, "mean": {"DS": m, "RC": m, "IS": 1.0},
                "episodes": [{"index": i, "DS": v} for i, v in ds_by_index.items()]}
    drive = {"privileged": [res("roach-cpu-s0", {0: 0.8, 1: 0.6, 2: 0.5}),
                            res("roach-cpu-s1", {0: 0.4, 1: 0.9})],
             # s0 lacks episode 2 here; s2 has no privileged run: neither counts
             "pred_road_lane": [res("roach-cpu-s0", {0: 0.75, 1: 0.7}),
                                res("roach-cpu-s1", {1: 0.5, 0: 0.6}),
                                res("roach-cpu-s2", {0: 0.1})]}
    d = paired_differences(drive, "pred_road_lane", "privileged")
    diffs = [-0.05, 0.1, 0.2, -0.4]
    m = sum(diffs) / 4
    sd = (sum((x - m) ** 2 for x in diffs) / 3) ** 0.5
    assert d["episodes"] == 4
    assert d["mean"] == pytest.approx(m) and d["se"] == pytest.approx(sd / 2)
    assert d["per_agent"] == pytest.approx({"roach-cpu-s0": 0.025, "roach-cpu-s1": -0.1})
    assert paired_differences(drive, "pred_tl_binary_frozen", "gt_tl_binary") is None
    text = report_of(tmp_path / "r", drive)
    assert ("| predicted roads and lanes (no fine-tuning) | privileged expert | 4 | "
            f"{m:+.3f} +- {sd / 2:.3f} | roach-cpu-s0 +0.025, roach-cpu-s1 -0.100 |") in text


def test_paired_figures_say_when_their_results_were_driven_apart(tmp_path):
    from bevkit.report.study import driven_apart, paired_differences

    def res(agent, ds, **record):
        return {"agent": agent, "mean": {"DS": sum(ds) / 2, "RC": 1.0, "IS": 1.0},
                "episodes": [{"index": i, "DS": v} for i, v in enumerate(ds)], **record}
    here = {"code_hash": "c1", "platform": {"cpu": "A"}}
    assert driven_apart(res("a", [0, 0]), res("a", [0, 0])) is None     # neither records it
    assert driven_apart(res("a", [0, 0], **here), res("a", [0, 0], **here)) is None
    assert driven_apart(res("a", [0, 0], **here), res("a", [0, 0])) == "code"
    assert driven_apart(res("a", [0, 0], **here),
                        res("a", [0, 0], code_hash="c1", platform={"cpu": "B"})) == "machine"
    drive = {"privileged": [res("roach-cpu-s0", [0.8, 0.6], **here),
                            res("roach-cpu-s1", [0.4, 0.9], **here)],
             "pred_road_lane": [res("roach-cpu-s0", [0.7, 0.6], **here),
                                res("roach-cpu-s1", [0.4, 0.8])]}    # an older result
    d = paired_differences(drive, "pred_road_lane", "privileged")
    assert d["apart"] == {"roach-cpu-s1": "code"} and d["episodes"] == 4
    text = report_of(tmp_path / "r", drive)
    assert ("over 4 paired episodes; driven apart (other code: roach-cpu-s1), so not truly "
            "paired)") in text
    assert "- predicted roads and lanes (no fine-tuning); driven apart (other code" in text


def test_goals_say_met_or_missed_by_how_much_and_what_costs_the_ds(results):
    from bevkit.report.study import goal_lines

    def res(agent, ds, rc, km, **counts):
        r = _drive(agent, ds, rc, 0.8)
        r["mean"].update(driven_km=km, counts=counts)
        return r
    drive = {"privileged": [res("roach-cpu-s0", 0.80, 1.0, 10.0, collision_vehicle=10)],
             "pred_road_lane": [res("roach-cpu-s0", 0.74, 1.0, 10.0, collision_vehicle=10)],
             "gt_tl_binary": [res("gt-tl-binary-cpu-s0", 0.80, 1.1, 10.0, red_light=2),
                              res("gt-tl-binary-cpu-s1", 0.90, 1.1, 10.0, red_light=1)],
             "pred_tl_binary_frozen": [res("gt-tl-binary-cpu-s0", 0.66, 0.9, 8.0, red_light=6,
                                           collision_vehicle=1)]}
    lines = goal_lines(drive)
    assert lines[0] == ("Predicted roads and lanes lose at most 0.05 DS against the privileged "
                        "agents: predicted roads and lanes (no fine-tuning), 1 agent(s): "
                        "**missed by 0.010** (DS 0.740 against 0.800, -0.060).")
    assert lines[1] == "The predicted-route agent reaches DS 0.70 (thesis 0.484): not run."
    # the frozen swap is compared with seed 0 only, the agent it drives: red lights 6 in 8 km
    # against 2 in 10 km, vehicle collisions 1 in 8 km against none, RC 0.9 against 1.1
    assert lines[2] == (
        "The predicted binary light channel reaches DS 0.70 (thesis 0.659): ground-truth-"
        "channel agents with the predicted channel (no fine-tuning; not in the thesis), 1 "
        "agent(s): **missed by 0.040** (DS 0.660; 0.800 with the ground-truth binary light "
        "channel, same agents; against the ground-truth binary light channel agents: red "
        "lights 0.75 against 0.20 per km, vehicle collisions 0.12 against 0.00 per km, RC 0.900 "
        "against 1.100).")
    drive["pred_road_lane"][0]["mean"]["DS"] = 0.77
    assert "**met** (DS 0.770 against 0.800, -0.030)." in goal_lines(drive)[0]
    # the report carries the section
    assert main(["report", "--out", str(results), "--preset", "cpu"]) == 0
    text = (results / "README.md").read_text()
    assert "## Goals beyond the thesis" in text
    assert ("- The predicted-route agent reaches DS 0.70 (thesis 0.484): privileged agents with "
            "the predicted route (no fine-tuning; not in the thesis), 1 agent(s): **met** (DS "
            "0.700; 0.800 with the privileged expert, same agents).") in text


def test_a_frozen_swap_is_compared_with_the_agents_it_drives():
    """gt_tl_binary has two seeds, the frozen swap only seed 0: its baseline is seed 0's DS,
    not the two seeds' mean."""
    drive = {"gt_tl_binary": [_drive("gt-tl-binary-cpu-s0", 0.68, 1.1, 0.6),
                              _drive("gt-tl-binary-cpu-s1", 0.83, 1.0, 0.8)],
             "pred_tl_binary_frozen": [_drive("gt-tl-binary-cpu-s0", 0.54, 1.1, 0.5)]}
    assert same_agents_ds(drive, "pred_tl_binary_frozen", "gt_tl_binary") == \
        pytest.approx((0.54, 0.68))
    lines = findings(None, None, drive)
    assert any("classifier's channel, no fine-tuning: DS 0.540 against 0.680 with the "
               "ground-truth channel (-0.140)." in line for line in lines)
    assert same_agents_ds(drive, "pred_route_frozen", "privileged") == (None, None)
    # a classifier whose decision the drive results record as held is named so
    drive["pred_tl_binary_frozen"][0]["models"] = {"redlight": {"hold_s": 0.5, "threshold": 0.5}}
    assert any("classifier's channel (the classifier's red held 0.5 s), no fine-tuning: DS "
               "0.540" in line for line in findings(None, None, drive))
    # a swapped agent without a baseline run weighs on neither side, in findings and goals
    drive["pred_tl_binary_frozen"].append(_drive("gt-tl-binary-cpu-s2", 0.10, 0.2, 0.5))
    assert same_agents_ds(drive, "pred_tl_binary_frozen", "gt_tl_binary") == \
        pytest.approx((0.54, 0.68))
    assert any("with the predicted channel (no fine-tuning; not in the thesis), 2 agent(s): "
               "**missed by 0.380** (DS 0.320; on the 1 agent(s) with a baseline run 0.540 "
               "against 0.680 with the ground-truth binary light channel" in line
               for line in goal_lines(drive))


def test_the_fine_tuned_light_row_is_compared_with_the_agents_it_started_from():
    """Only seed 0 was fine-tuned: it is compared with gt-tl-binary-cpu-s0 (0.68), not the
    mean of both seeds; Table 4.6 gives it a row of its own beside the thesis' from-scratch
    row, which stays 'not run'."""
    from bevkit.report.study import drive_table
    drive = {"gt_tl_binary": [_drive("gt-tl-binary-cpu-s0", 0.68, 1.1, 0.6),
                              _drive("gt-tl-binary-cpu-s1", 0.83, 1.0, 0.8)],
             "privileged": [_drive("roach-cpu-s0", 0.7, 1.0, 0.7)],
             "pred_tl_binary_finetuned": [_drive("pred-tl-binary-finetuned-cpu-s0", 0.6, 1.0,
                                                 0.6)]}
    lines = findings(None, None, drive)
    assert "The predicted binary light channel costs some DS (thesis 0.659): not run from " \
           "scratch; fine-tuned from the ground-truth-channel agents, reproduced (bevkit 0.600 " \
           "vs 0.680 with the ground-truth channel, same seeds)." in lines
    table = drive_table("4.6", drive)
    assert ("| predicted binary light channel | 0.659 +- 0.141 | 0.779 +- 0.093 | "
            "0.892 +- 0.071 | not run | not run | not run | - | - |") in table
    assert ("| predicted binary light channel, fine-tuned from the ground-truth-channel agents "
            "(not in the thesis) | - | - | - | 0.600 | 1.000 | 0.600 | 0.700 | "
            "pred-tl-binary-finetuned-cpu-s0 |") in table


def test_the_heatmap_finding_says_how_its_episodes_ended():
    ends = ["route_deviation", "route_deviation", "timeout"]
    heat = _drive("target-heatmap-cpu-s0", 0.25, 0.3, 0.8)
    heat["episodes"] = [{"index": i, "DS": 0.25, "end": r} for i, r in enumerate(ends)]
    drive = {"privileged": [_drive("roach-cpu-s0", 0.8, 1.0, 0.8)], "target_heatmap": [heat]}
    assert ("A target heatmap cannot replace the route (thesis DS 0.018): not reproduced (bevkit "
            "0.250 vs privileged 0.800, same seeds; 2 of 3 episodes ended off the route).") in \
        findings(None, None, drive)


def test_a_table_names_the_perception_checkpoints_its_rows_drove_with():
    from bevkit.report.study import drive_table
    old = {"simplebev": {"path": "checkpoints/sb", "step": 1200, "git_revision": "aaa"}}
    new = {"simplebev": {"path": "checkpoints/sb", "step": 2700, "git_revision": "bbb"}}
    rows = [_drive("roach-cpu-s0", 0.7, 1.0, 0.7), _drive("roach-cpu-s1", 0.6, 1.0, 0.6)]
    rows[0]["models"], rows[1]["models"] = old, new
    text = drive_table("4.3", {"privileged": [_drive("roach-cpu-s0", 0.8, 1.0, 0.8)],
                               "pred_road_lane": rows})
    assert text.endswith("Perception checkpoints in the loop (from the drive results): "
                         "simplebev `checkpoints/sb` (step 1200, git aaa): roach-cpu-s0; "
                         "simplebev `checkpoints/sb` (step 2700, git bbb): roach-cpu-s1.\n")
    assert "Perception checkpoints" not in drive_table("4.4", {"pred_road_lane": rows})


def test_a_table_names_the_study_seeds_that_have_no_result_yet():
    """Each row is checked against the study's seeds; the predicted route needs one agent (the
    thesis trained one), so its seed 0 alone completes it."""
    from bevkit.report.study import drive_table, seeds_not_run
    drive = {"privileged": [_drive(f"roach-cpu-s{s}", 0.8, 1.0, 0.8) for s in (0, 1, 2)],
             "pred_route": [_drive("pred-route-shift-cpu-s0", 0.7, 1.0, 0.7)],
             "pred_route_frozen": [_drive("roach-cpu-s0", 0.7, 1.0, 0.7),
                                   _drive("roach-cpu-s2", 0.7, 1.0, 0.7)]}
    assert seeds_not_run("4.5", drive, (0, 1, 2)) == (
        "Seeds not run yet (the study's seeds are 0, 1, 2; one agent for the predicted route, "
        "as in the thesis): privileged agents with the predicted route (no fine-tuning; not in "
        "the thesis): 1.")
    assert seeds_not_run("4.3", drive, (0, 1, 2)).endswith(
        "predicted roads and lanes (no fine-tuning): 0, 1, 2.")
    drive["pred_road_lane"] = drive["privileged"]
    assert seeds_not_run("4.3", drive, (0, 1, 2)).endswith("as in the thesis): none.")
    assert "Seeds not run yet" in drive_table("4.3", drive, (0, 1, 2))
    assert "Seeds not run yet" not in drive_table("4.3", drive)
