import json

import pytest

from bevkit import BevkitError
from bevkit.config import SCHEMA_VERSION, from_dict, get_config, load_json


def test_presets_resolutions():
    assert (get_config("paper").bev.size_px, get_config("paper").bev.px_per_m) == (192, 5.0)
    assert (get_config("cpu").bev.size_px, get_config("cpu").cameras.width) == (96, 160)
    assert get_config("tiny").bev.size_px == 48


def test_json_round_trip_and_overrides():
    cfg = get_config("cpu", ["sim.vehicles=20", "sim.route_length_m=300,900",
                             "sim.gnss_sigma_m=0", "sim.pedestrians=1.2e2"])
    assert cfg.sim.vehicles == 20 and cfg.sim.route_length_m == (300.0, 900.0)
    assert cfg.sim.pedestrians == 120        # an int may be written as an integral float
    back = load_json(cfg.to_json())
    assert back == cfg


@pytest.mark.parametrize("bad,msg", [
    ("sim.vehicles=many", "must be int"), ("sim.vehicles=2.5", "must be int, got '2.5'"),
    ("sim.vehicles=1e999", "must be int"), ("sim.nope=1", "unknown field"),
    ("nosection.x=1", "no section"), ("novalue", "expects SECTION.FIELD=VALUE"),
    ("sim.vehicles=", "got 'sim.vehicles='"), ("=3", "e.g. sim.vehicles=20")])
def test_bad_overrides_are_clear(bad, msg):
    with pytest.raises(BevkitError, match=msg):
        get_config("cpu", [bad])


def test_unknown_preset_and_newer_schema():
    with pytest.raises(BevkitError, match="unknown preset"):
        get_config("huge")
    d = json.loads(get_config("tiny").to_json())
    d["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(BevkitError, match="newer"):
        from_dict(d)
