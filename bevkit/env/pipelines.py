"""Observation pipelines (SPEC 7): named, composable transforms of the ROACH 15-channel stack.

An observation is a list of named channels (H, W float32 in [0, 1]) plus a list of named
measurements. The privileged observation is ROACH's stack (`bevkit.render.bev.ROACH_CHANNELS`)
and the measurements `MEASUREMENTS`. A pipeline is a '+'-joined list of transform names applied
left to right, e.g. ``privileged``, ``no_road_lane``, ``no_road_lane+gt_tl_binary``.

| name | what it does | channels |
|---|---|---|
| `privileged` | the stack as is | 15 |
| `no_road_lane` | drop road (0) and lane markings (2) | -2 |
| `target_heatmap` | route channel -> Gaussian (sigma `HEATMAP_SIGMA_M`) at the next target waypoint, ego-relative from GNSS + compass | 0 |
| `gt_tl_binary` | 4 stop-zone channels -> 1 channel, all ones when affected by a red light (ground truth) | -3 |
| `tl_flag_measurement` | drop the 4 stop-zone channels; append the red-light flag to the measurements | -4, +1 meas |
| `pred_road_lane` | road (0) and lane (2) channels -> SimpleBEV's road and lane masks (sigmoid >= 0.5) from the 3 rendered cameras; lane is 1.0 (one lane class) | 0 |
| `pred_route` | route channel (1) -> the route model's mask (>= 0.5) from the road/lane channels present (ground truth, or predicted after `pred_road_lane`) and the next 5 target waypoints (GNSS + compass) | 0 |
| `pred_tl_binary` | 4 stop-zone channels -> 1 channel, all ones when the red-light classifier (the cameras its checkpoint reads) says prob >= its decision threshold (0.5 unless it applies its calibrated one), held for its `hold_s` after the last red frame (0 unless it records one) | -3 |

Model-backed transforms (`pred_*`) take their models from `bevkit.env.perception`: the env that
runs the pipeline owns a `Perception` that loads the checkpoints (defaults
`perception.DEFAULT_MODELS` under ``checkpoints/``; ``RoachEnv(models=...)``, ``bevkit eval drive
--models simplebev=PATH,route=PATH`` or ``$BEVKIT_MODELS`` override them), renders and
JPEG-round-trips the cameras like the dataset, and times each model per step.
`Pipeline.check_available(models, cfg)` refuses a missing or mismatched checkpoint before an
episode starts. A model-backed transform needs the channels it replaces or reads to be present
when it runs (e.g. ``pred_route+no_road_lane`` works, ``no_road_lane+pred_route`` is refused).

Compatibility: every channel and measurement has a *meaning*; a predicted channel has the same
meaning as the ground truth it replaces (``pred_road_lane`` gives ``road`` and ``lane``), so an
agent trained with ``privileged`` may run with ``pred_road_lane`` (the thesis' "no
fine-tuning" row) but not with ``no_road_lane`` or ``target_heatmap``. `Pipeline.signature`
is that list of meanings; `check_compatible` refuses a mismatch with a message naming both.
"""

from __future__ import annotations

import abc

from dataclasses import dataclass, field

import numpy as np

from bevkit import BevkitError
from bevkit.render.bev import ROACH_CHANNELS

MEASUREMENTS = ("throttle", "steer", "brake", "gear/5", "vx", "vy")
HEATMAP_SIGMA_M = 2.0


@dataclass
class Obs:
    """An observation being transformed: ordered named channels and named measurements."""

    names: list[str]
    channels: list[np.ndarray]
    meas_names: list[str]
    meas: list[float]
    ctx: object = None            # the env (world, grid) for transforms that need state
    extra: dict = field(default_factory=dict)

    def drop(self, names) -> None:
        keep = [i for i, n in enumerate(self.names) if n not in names]
        self.names = [self.names[i] for i in keep]
        self.channels = [self.channels[i] for i in keep]

    def replace(self, old: list[str], new_name: str, new: np.ndarray) -> None:
        """Replace the channels `old` (consecutive) with one channel at the first one's place."""
        i = self.names.index(old[0])
        self.drop(old)
        self.names.insert(i, new_name)
        self.channels.insert(i, new)


STOP = [n for n in ROACH_CHANNELS if n.startswith("stop")]


class Transform(abc.ABC):
    """One named step of an observation pipeline; subclasses define both methods."""

    name = ""
    needs = ""  # for model-backed transforms: which checkpoint they need

    @abc.abstractmethod
    def names(self, names: list[str], meas: list[str]) -> tuple[list[str], list[str]]:
        """Channel and measurement names after this transform (meanings, for compatibility)."""

    @abc.abstractmethod
    def __call__(self, obs: Obs) -> None:
        """Apply the transform to `obs` in place."""


class Privileged(Transform):
    name = "privileged"

    def names(self, names, meas):
        return names, meas

    def __call__(self, obs):
        pass


class NoRoadLane(Transform):
    name = "no_road_lane"

    def names(self, names, meas):
        return [n for n in names if n not in ("road", "lane")], meas

    def __call__(self, obs):
        obs.drop(("road", "lane"))


def gaussian_heatmap(grid, target_ego_xy, sigma_m: float = HEATMAP_SIGMA_M) -> np.ndarray:
    """(H, W) float32: exp(-d^2 / 2 sigma^2) around an ego-frame point (metres), peak 1."""
    n = grid.size_px
    u, v = grid.ego_to_px(np.asarray(target_ego_xy, float).reshape(1, 2))[0]
    s = sigma_m * grid.px_per_m
    x = np.arange(n, dtype=np.float32)
    gu = np.exp(-((x - u) ** 2) / (2 * s * s)).astype(np.float32)
    gv = np.exp(-((x - v) ** 2) / (2 * s * s)).astype(np.float32)
    return gv[:, None] * gu[None, :]


class TargetHeatmap(Transform):
    name = "target_heatmap"

    def names(self, names, meas):
        return ["target_heatmap" if n == "route" else n for n in names], meas

    def __call__(self, obs):
        env = obs.ctx
        _, _, rel = env.world.next_targets(1)
        obs.replace(["route"], "target_heatmap", gaussian_heatmap(env.grid, rel[0]))


class GtTlBinary(Transform):
    name = "gt_tl_binary"

    def names(self, names, meas):
        out, done = [], False
        for n in names:
            if n.startswith("stop"):
                if not done:
                    out.append("tl_binary")
                    done = True
            else:
                out.append(n)
        return out, meas

    def __call__(self, obs):
        red = bool(obs.ctx.world.affected_by_red())
        h, w = obs.channels[0].shape
        present = [n for n in obs.names if n.startswith("stop")]
        obs.replace(present, "tl_binary", np.full((h, w), float(red), np.float32))


class TlFlagMeasurement(Transform):
    name = "tl_flag_measurement"

    def names(self, names, meas):
        return [n for n in names if not n.startswith("stop")], list(meas) + ["red_light_flag"]

    def __call__(self, obs):
        obs.drop(STOP)
        obs.meas_names.append("red_light_flag")
        obs.meas.append(float(obs.ctx.world.affected_by_red()))


class _ModelBacked(Transform):
    """A transform backed by a trained perception model (`bevkit.env.perception`); ``kind``
    names the checkpoint (simplebev, route or redlight) and ``requires`` the channels that
    must be present when it runs."""

    like: Transform = Privileged()
    kind = ""
    requires: tuple = ()

    def names(self, names, meas):
        missing = [n for n in self.requires if n not in names]
        if missing:
            raise BevkitError(f"observation pipeline step '{self.name}' needs the channel(s) "
                              f"{', '.join(missing)}, which an earlier step removed; put "
                              f"'{self.name}' before it")
        return self.like.names(names, meas)

    @staticmethod
    def perception(obs):
        from bevkit.env.perception import perception_of
        return perception_of(obs.ctx)


class PredRoadLane(_ModelBacked):
    """Road (0) and lane (2) channels -> SimpleBEV's masks (sigmoid >= 0.5) from the three
    cameras. The prediction has one lane class (the 2-class model is trained on the `lane`
    layer, all markings), so the lane channel is all 1.0 where a marking is predicted, where
    the privileged channel codes broken markings as 120/255."""

    name = "pred_road_lane"
    needs = "a SimpleBEV segmenter checkpoint with road and lane classes (bevkit train simplebev)"
    kind = "simplebev"
    requires = ("road", "lane")

    def __call__(self, obs):
        road, lane = self.perception(obs).road_lane()
        obs.channels[obs.names.index("road")] = road
        obs.channels[obs.names.index("lane")] = lane


class PredRoute(_ModelBacked):
    """Route channel (1) -> the route model's mask (sigmoid >= 0.5) from the road and lane
    channels currently in the observation (ground truth, or SimpleBEV's after
    ``pred_road_lane``; road >= 0.5 and any lane value > 0, so broken markings count, as in the
    `lane` layer the model was trained on) and the next 5 target waypoints, ego-relative from
    GNSS + compass."""

    name = "pred_route"
    needs = "a route-generation transformer checkpoint (bevkit train route)"
    kind = "route"
    requires = ("road", "route", "lane")

    def __call__(self, obs):
        road = obs.channels[obs.names.index("road")]
        lane = obs.channels[obs.names.index("lane")]
        obs.channels[obs.names.index("route")] = self.perception(obs).route(road, lane)


class PredTlBinary(_ModelBacked):
    """The 4 stop-zone channels -> one channel, all ones when the red-light classifier (on the
    cameras its checkpoint reads) gives a probability >= the checkpoint's decision threshold,
    held for the checkpoint's ``hold_s`` after the last red frame (`Perception.red_light`), like
    ``gt_tl_binary``."""

    name = "pred_tl_binary"
    needs = "a red-light classifier checkpoint (bevkit train redlight)"
    kind = "redlight"
    like = GtTlBinary()
    requires = tuple(STOP)

    def __call__(self, obs):
        red = bool(self.perception(obs).red_light())
        h, w = obs.channels[0].shape
        present = [n for n in obs.names if n.startswith("stop")]
        obs.replace(present, "tl_binary", np.full((h, w), float(red), np.float32))


TRANSFORMS: dict[str, Transform] = {t.name: t for t in (
    Privileged(), NoRoadLane(), TargetHeatmap(), GtTlBinary(), TlFlagMeasurement(),
    PredRoadLane(), PredRoute(), PredTlBinary())}


class Pipeline:
    """A '+'-joined chain of transforms of the privileged observation."""

    def __init__(self, spec: str = "privileged"):
        parts = [p.strip() for p in str(spec).split("+") if p.strip()]
        if not parts:
            raise BevkitError("empty observation pipeline; use e.g. 'privileged'")
        unknown = [p for p in parts if p not in TRANSFORMS]
        if unknown:
            raise BevkitError(f"unknown observation pipeline '{unknown[0]}'; choose from "
                              f"{', '.join(TRANSFORMS)} (join several with '+')")
        self.spec = "+".join(parts)
        self.transforms = [TRANSFORMS[p] for p in parts]
        names, meas = list(ROACH_CHANNELS), list(MEASUREMENTS)
        for t in self.transforms:
            names, meas = t.names(names, meas)
        self.channel_names = names
        self.measurement_names = meas

    @property
    def n_channels(self) -> int:
        return len(self.channel_names)

    @property
    def n_measurements(self) -> int:
        return len(self.measurement_names)

    @property
    def signature(self) -> tuple:
        return tuple(self.channel_names), tuple(self.measurement_names)

    @property
    def model_kinds(self) -> tuple[str, ...]:
        """The checkpoints this pipeline needs (simplebev, route, redlight), in that order."""
        kinds = {t.kind for t in self.transforms if isinstance(t, _ModelBacked)}
        return tuple(k for k in ("simplebev", "route", "redlight") if k in kinds)

    def check_available(self, models=None, cfg=None) -> dict:
        """Refuse, with a one-line `BevkitError` naming the path and the fix, a needed
        checkpoint that is missing or does not fit (sizes only with ``cfg``, a `Config` or a
        preset name). ``models``: a {kind: path} dict or ``KIND=PATH,...`` string over the
        defaults. Returns {kind: folder} of the checked checkpoints (reads JSON only)."""
        if not self.model_kinds:
            return {}
        from bevkit.env.perception import check_model, resolve_models
        if isinstance(cfg, str):
            from bevkit.config import get_config
            cfg = get_config(cfg)
        paths = resolve_models(models)
        return {k: str(check_model(k, paths[k], cfg, self.spec)[0]) for k in self.model_kinds}

    def __call__(self, stack: np.ndarray, meas: np.ndarray, ctx) -> tuple[np.ndarray, np.ndarray]:
        """(15, H, W) float stack and (6,) measurements -> this pipeline's (C, H, W), (M,)."""
        if len(self.transforms) == 1 and isinstance(self.transforms[0], Privileged):
            return stack, meas
        obs = Obs(list(ROACH_CHANNELS), list(stack), list(MEASUREMENTS),
                  [float(x) for x in meas], ctx)
        for t in self.transforms:
            t(obs)
        return np.stack(obs.channels), np.asarray(obs.meas, np.float32)

    def __repr__(self):
        return f"Pipeline('{self.spec}')"


def check_compatible(trained: str, requested: str, who: str = "the agent") -> None:
    """Refuse to run an agent with a pipeline whose channels mean something else."""
    a, b = Pipeline(trained), Pipeline(requested)
    if a.signature != b.signature:
        ca, ma = a.signature
        cb, mb = b.signature
        raise BevkitError(
            f"{who} was trained with observation pipeline '{a.spec}' ({len(ca)} BEV channels, "
            f"{len(ma)} measurements) and cannot run with '{b.spec}' ({len(cb)} channels, "
            f"{len(mb)} measurements): the inputs mean different things. Use --obs {a.spec} "
            f"or an agent trained with '{b.spec}'")


__all__ = ["Pipeline", "TRANSFORMS", "MEASUREMENTS", "check_compatible", "gaussian_heatmap",
           "HEATMAP_SIGMA_M"]
