"""Presets and typed configs.

Every command takes `--preset {paper,cpu,tiny}` and `--set section.field=value` overrides. A config
is a tree of dataclasses; `to_dict`/`from_dict` give its JSON form, written beside every dataset
and checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from typing import Any

from bevkit import BevkitError

SCHEMA_VERSION = 1


@dataclass
class BevConfig:
    """Privileged BEV raster (SPEC 7). The area is fixed; the resolution comes from the preset."""

    size_px: int = 192
    px_per_m: float = 5.0


@dataclass
class CameraInputConfig:
    """Resolution at which models see the cameras (recorded data is always 320x160)."""

    width: int = 320
    height: int = 160


@dataclass
class SimConfig:
    """World step and actor settings (SPEC 5)."""

    dt: float = 0.1
    substeps: int = 2
    gnss_sigma_m: float = 0.5
    stop_zone_length_m: float = 8.0
    light_range_m: float = 50.0
    vehicles: int = -1  # -1: the town's default (random range in training, fixed in evaluation)
    pedestrians: int = -1
    jaywalk_share: float = 0.1
    blocked_time_s: float = 90.0
    route_mode: str = "endless"  # "endless" or "route"
    route_length_m: tuple[float, float] = (500.0, 1500.0)
    target_speed_mps: float = 6.0
    # where an episode starts: "anywhere" (a random road lane) or "before_light" (25-60 m before
    # a random signalised stop line, with the light clock at a random phase; a collection of
    # short episodes then meets every stop zone about equally often, docs/collect.md)
    start: str = "anywhere"


@dataclass
class RewardConfig:
    """Options of the PPO reward beyond SPEC 12's (`bevkit.env.roach_env`, docs/rl.md)."""

    # also slow for a junction ahead while NPCs hold a connector crossing the route's (the
    # autopilot's junction rule), as for a red light: without it the reward sees a crossing
    # car only once its centre is within 2 m of the route, under half a second before impact
    junction_hazard: bool = False


@dataclass
class Config:
    preset: str = "cpu"
    bev: BevConfig = field(default_factory=BevConfig)
    cameras: CameraInputConfig = field(default_factory=CameraInputConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


def _paper() -> Config:
    return Config(preset="paper", bev=BevConfig(192, 5.0), cameras=CameraInputConfig(320, 160))


def _cpu() -> Config:
    return Config(preset="cpu", bev=BevConfig(96, 2.5), cameras=CameraInputConfig(160, 80))


def _tiny() -> Config:
    cfg = Config(preset="tiny", bev=BevConfig(48, 1.25), cameras=CameraInputConfig(64, 32))
    cfg.sim.gnss_sigma_m = 0.0
    return cfg


PRESETS = {"paper": _paper, "cpu": _cpu, "tiny": _tiny}


BOOL_WORDS = {"1": True, "true": True, "yes": True, "on": True,
              "0": False, "false": False, "no": False, "off": False}


def parse_bool(text: str) -> bool:
    """A boolean written as a word (``BOOL_WORDS``, any case); ValueError for any other word.
    bool(text) would not do: bool("false") is True."""
    try:
        return BOOL_WORDS[text.lower()]
    except KeyError:
        raise ValueError(f"not a boolean: {text!r}") from None


def convert_value(tp: Any, value: Any, where: str, what: str = "config") -> Any:
    """Convert a JSON value (or a command-line string) to the annotated type. A refusal reads
    "``what``: '``where``' must be ...". An int may be written as an integral float ("48e3")."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise BevkitError(f"{what}: '{where}' must be an object, got {value!r}")
        return _dataclass_from_dict(tp, value, where)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert_value(args[0], v, where, what) for v in value)
        if len(value) != len(args):
            raise BevkitError(f"{what}: '{where}' needs {len(args)} values, got {value!r}")
        return tuple(convert_value(a, v, where, what) for a, v in zip(args, value))
    if origin is list:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        (arg,) = typing.get_args(tp)
        return [convert_value(arg, v, where, what) for v in value]
    if tp is bool:
        if isinstance(value, str):
            try:
                return parse_bool(value)
            except ValueError:
                raise BevkitError(
                    f"{what}: '{where}' must be true or false, got {value!r}") from None
        return bool(value)
    if tp in (int, float, str):
        try:
            number = value      # plain digits go straight to int(): a float would round them
            if tp is int and isinstance(value, str) and not value.strip().lstrip("+-").isdigit():
                number = float(value)
            if tp is int and isinstance(number, float) and not number.is_integer():
                raise ValueError
            return tp(number)
        except (TypeError, ValueError, OverflowError):
            raise BevkitError(
                f"{what}: '{where}' must be {tp.__name__}, got {value!r}") from None
    return value


def _dataclass_from_dict(cls: Any, data: dict, where: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise BevkitError(
            f"config: unknown field(s) {sorted(unknown)} in '{where or 'config'}'; "
            f"known: {sorted(names)}")
    kwargs = {k: convert_value(hints[k], v, f"{where}.{k}".strip(".")) for k, v in data.items()}
    return cls(**kwargs)


def check_version(version, where: str = "config") -> None:
    """Refuse a config written by a newer bevkit (older versions are read as they are)."""
    if not isinstance(version, int) or version > SCHEMA_VERSION:
        raise BevkitError(
            f"{where}: config schema version {version} is newer than this bevkit understands "
            f"({SCHEMA_VERSION}); upgrade bevkit to read it")


def from_dict(data: dict) -> Config:
    check_version(data.get("schema_version", SCHEMA_VERSION))
    return _dataclass_from_dict(Config, data)


def load_json(text: str) -> Config:
    return from_dict(json.loads(text))


def split_assignment(item, option: str, form: str, example: str) -> tuple[str, str]:
    """``"NAME=VALUE"`` -> (NAME, VALUE), both stripped and non-empty: the one parser of the
    command line's NAME=VALUE options (--set, --hp, --pos-weight, --models), each of which then
    checks and types its own names and values."""
    name, sep, value = str(item).partition("=")
    name, value = name.strip(), value.strip()
    if not sep or not name or not value:
        raise BevkitError(f"{option} expects {form} (e.g. {example}), got '{item}'")
    return name, value


def apply_override(cfg: Config, assignment: str) -> None:
    """Apply one `section.field=value` override in place."""
    path, value = split_assignment(assignment, "--set", "SECTION.FIELD=VALUE",
                                   "sim.vehicles=20")
    parts = path.split(".")
    obj: Any = cfg
    for p in parts[:-1]:
        if not dataclasses.is_dataclass(obj) or not hasattr(obj, p):
            raise BevkitError(f"override '{path}': no section '{p}'; run bevkit config to "
                              "see the sections and fields")
        obj = getattr(obj, p)
    name = parts[-1]
    if not dataclasses.is_dataclass(obj) or name not in {f.name for f in dataclasses.fields(obj)}:
        raise BevkitError(f"override '{path}': unknown field '{name}'; run bevkit config to "
                          "see the fields")
    tp = typing.get_type_hints(type(obj))[name]
    setattr(obj, name, convert_value(tp, value, path))


def get_config(preset: str = "cpu", overrides: list[str] | None = None) -> Config:
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    for o in overrides or []:
        apply_override(cfg, o)
    return cfg
