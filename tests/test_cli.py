"""The command line: listings, maps, videos, and one-line errors for bad input."""

import json

import pytest

from bevkit.cli import main


def test_towns_json_and_maps(tmp_path, capsys):
    assert main(["towns", "--json", "--map", str(tmp_path), "--px-per-m", "0.5"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == [f"Town0{i}" for i in range(1, 7)]
    assert all(r["road_length_m"] > 0 and r["signalised_approaches"] > 0 for r in rows)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"Town0{i}.png" for i in range(1, 7)]


def test_config_overrides(capsys):
    assert main(["config", "--preset", "tiny", "--set", "sim.vehicles=7"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["preset"] == "tiny" and cfg["sim"]["vehicles"] == 7


@pytest.mark.parametrize("argv,msg", [
    (["config", "--set", "sim.vehicles=lots"], "must be int"),
    (["sim", "video", "--town", "Town77", "--out", "x.mp4", "--preset", "tiny"], "unknown town"),
    (["sim", "video", "--out", "x.avi", "--preset", "tiny"], "must end in .mp4"),
    (["sim", "cameras", "--weather", "hail", "--out", "x.png", "--preset", "tiny"],
     "unknown weather"),
])
def test_bad_input_is_one_line_and_writes_nothing(argv, msg, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0] and err[0].startswith("bevkit: error:")
    assert list(tmp_path.iterdir()) == []


def test_sim_video_writes_mp4(tmp_path, capsys):
    out = tmp_path / "v.mp4"
    assert main(["sim", "video", "--town", "Town02", "--seconds", "3", "--out", str(out),
                 "--preset", "tiny"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert out.stat().st_size > 1000 and stats["frames"] == 30
