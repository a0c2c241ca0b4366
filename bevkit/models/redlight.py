"""Red-light classifier (SPEC 11, thesis 4.3), in one file.

Replaces the privileged stop-zone channels by one binary prediction: "is the ego affected by a
red light?", from the cameras named in the config (``cameras``; the thesis: the front camera).

``forward(images) -> (B,)`` logits, for images ``(B, N, 3, H, W)`` floats in [0, 1], the N
cameras in the config's order (``(B, 3, H, W)`` is accepted when N is 1; ImageNet normalisation
happens inside; images of another size are bilinearly resized to the config's ``image_height x
image_width`` first). The model is one timm backbone built with ``num_classes=1``; every camera
goes through it (shared weights) to its pooled pre-logit features, and the features of the N
cameras are *concatenated* before the one-unit linear head (timm's own classifier, widened to
N x features). Concatenation rather than a max over cameras, because the label depends on
*where* the light is: a red lamp in the right camera is the ego's own near-side light, while a
red lamp seen ahead in a near-side town belongs to the other side of the junction; a max would
make the head blind to which camera saw what. With one camera this is exactly the timm model
(same weights and state-dict keys), so front-only checkpoints load unchanged.

Presets (input H x W):

* ``paper``: ``efficientnet_b0`` at 160 x 320, as in the thesis.
* ``cpu``: ``resnet18`` at 80 x 160, chosen by measurement on a loaded 2-core CPU with timm
  ``num_classes=1``. Forward, batch 1, best of 10: resnet18 ~37 ms (11.2 M params),
  efficientnet_b0 ~37 ms (4.0 M), efficientnet_lite0 ~49 ms, mobilenetv3_large_100 ~85 ms,
  mobilenetv3_small_050 ~12 ms (0.57 M). Adam train step, batch 16: resnet18 ~5.9 s,
  mobilenetv3_small_050 ~6.1 s, mobilenetv3_large_100 ~8 s, efficientnet_b0 ~17 s (depthwise
  convs are slow backward on CPU). resnet18 trains fastest, uses plain convs and is the
  backbone family of the cpu SimpleBEV.
* ``tiny``: ``mobilenetv3_small_050`` at 32 x 64, the smallest.

Crops (``crops``, the cpu preset since session 8): extra views cut from a camera at the recorded
320x160, ``(camera, x0, y0, w, h)`` in fractions of the image, each resized to the model input
and fed through the same backbone; their features follow the cameras' in the head. The cpu box
(`FAR_LIGHT_CROP`) holds the ego's own far-side light magnified 5/3 (1:1 in sessions 8-9,
`FAR_LIGHT_CROP_1TO1`), which the 160x80 whole-camera view shrinks to about 1.5 px. A model
with crops takes its cameras at the recorded size (``RedLightConfig.camera_size``) and resizes
the whole views itself. ``forward(images, crop_shift)`` moves each frame's boxes by whole pixels
(training's crop jitter, `bevkit.train.redlight`); inference cuts them where the config says.

Cameras: ``paper`` reads ``cam_front`` (the thesis' input); ``cpu`` and ``tiny`` read
``cam_front`` and ``cam_right``, which ``--cameras cam_front,cam_right`` selects at any preset: a
near-side light stands beside the stop line, so when the ego is in the stop zone its light is
at about -90 degrees, outside the front camera's 100-degree view and inside the right camera's
(yaw -60 deg; ``docs/perception.md``). The cpu preset reads both since session 4, when a full
two-camera run at peak lr 3e-4 beat the front camera on both light styles (the first one, at
1e-3 on a shared machine, had collapsed to a constant).

Nothing is downloaded: ``pretrained`` is ``None`` (random init) or a local weights file that timm
loads from disk (its 1000-class classifier is dropped because ``num_classes=1``).

:func:`loss` is BCE with logits and ``pos_weight`` 2.0 (SPEC 11); :func:`metrics` reports
accuracy, precision, recall, F1, AUROC, balanced accuracy and the confusion matrix from
scikit-learn; :func:`best_threshold` is the F1-maximising decision threshold (the calibration
of `bevkit.train.redlight`); :class:`HeldDecision` holds a red decision for a few frames after
the last red one (the closed loop's ``hold_s``); :func:`check_compatible` refuses a checkpoint whose
:func:`model_spec` differs.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bevkit import BevkitError
from bevkit.models import check_backbone
from bevkit.models.checkpoint import check_spec

DEFAULT_POS_WEIGHT = 2.0

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


# -------------------------------------------------------------------------------------------------
# config and presets
# -------------------------------------------------------------------------------------------------
@dataclass
class RedLightConfig:
    backbone: str = "resnet18"        # a timm model name
    pretrained: str | None = None     # local weights file for the backbone, or None
    image_height: int = 80            # model input (front camera resampled to it)
    image_width: int = 160
    drop_rate: float = 0.0            # dropout before the head (timm ``drop_rate``)
    # dataset cameras read, in this order; checkpoints written before this field are front-only
    cameras: tuple[str, ...] = ("cam_front",)
    # extra views cut from the recorded (full-resolution) images: (camera, x0, y0, w, h) as
    # fractions of the image, each resized to image_height x image_width (none before session 8)
    crops: tuple[tuple[str, float, float, float, float], ...] = ()

    def __post_init__(self):
        if isinstance(self.cameras, str):
            self.cameras = (self.cameras,)
        self.cameras = tuple(self.cameras)
        if not self.cameras or not all(isinstance(c, str) and c for c in self.cameras) or \
                len(set(self.cameras)) != len(self.cameras):
            raise BevkitError(f"RedLightConfig.cameras must be distinct camera names (e.g. "
                              f"cam_front,cam_right), got {list(self.cameras)!r}")
        for key in ("image_height", "image_width"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 16:
                raise BevkitError(f"RedLightConfig.{key} must be an integer >= 16, got {v!r}")
        if not 0.0 <= self.drop_rate < 1.0:
            raise BevkitError(f"RedLightConfig.drop_rate must be in [0, 1), got {self.drop_rate}")
        self.crops = tuple(_crop(c, self.cameras) for c in self.crops)

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width)."""
        return (self.image_height, self.image_width)

    @property
    def n_cameras(self) -> int:
        return len(self.cameras)

    @property
    def n_views(self) -> int:
        """Images per frame the backbone sees: every camera whole, then every crop."""
        return len(self.cameras) + len(self.crops)

    @property
    def camera_size(self) -> tuple[int, int]:
        """(W, H) at which the cameras are fed to the model: the recorded size when a crop
        needs the full resolution, else the model input (the reader resamples once)."""
        if self.crops:
            from bevkit.data.schema import CAMERA_SHAPE
            return (CAMERA_SHAPE[1], CAMERA_SHAPE[0])
        return (self.image_width, self.image_height)

    def to_dict(self) -> dict:
        return {**asdict(self), "cameras": list(self.cameras),
                "crops": [list(c) for c in self.crops]}

    @classmethod
    def from_dict(cls, d: dict) -> "RedLightConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise BevkitError(f"unknown RedLightConfig fields: {sorted(unknown)}")
        return cls(**d)


def _crop(c, cameras) -> tuple[str, float, float, float, float]:
    """A valid crop tuple (camera, x0, y0, w, h), or a clear error."""
    try:
        cam, x0, y0, w, h = c
        x0, y0, w, h = (float(v) for v in (x0, y0, w, h))
    except (TypeError, ValueError):
        raise BevkitError(f"RedLightConfig.crops entries are (camera, x0, y0, w, h), got "
                          f"{c!r}") from None
    if cam not in cameras:
        raise BevkitError(f"a red-light crop cuts {cam!r}, which the model does not read (its "
                          f"cameras: {list(cameras)}); add the camera or drop the crop "
                          "(`--crop none`)")
    if not (0 <= x0 < 1 and 0 <= y0 < 1 and 0 < w and 0 < h and x0 + w <= 1 + 1e-9
            and y0 + h <= 1 + 1e-9):
        raise BevkitError(f"red-light crop {c!r}: x0, y0, w, h are fractions of the image and "
                          "the box must lie inside it (0 <= x0, x0 + w <= 1, same for y)")
    return (cam, x0, y0, w, h)


def _camera(preset: str) -> tuple[int, int]:
    from bevkit.config import get_config

    cam = get_config(preset).cameras
    return cam.height, cam.width


def _paper(**kw) -> RedLightConfig:
    h, w = _camera("paper")       # 160 x 320
    return RedLightConfig(backbone="efficientnet_b0", image_height=h, image_width=w,
                          drop_rate=0.2, **kw)


FRONT_RIGHT = ("cam_front", "cam_right")
# The far-side light seen from its stop zone, magnified: the ego's own lamp is 3-4 px wide in
# the recorded 320x160 front image (x 167-249, y 46-67 over all far-side lights of Town03-06,
# 0-8 m before the line) and ~1.5 px in the 160x80 view, less than the crossing road's lamps
# beside the ego. This box, 96x48 px of the recorded image (x 160-256, y 32-80), goes in at 5/3,
# the lamp 5-7 px wide (session 10). Sessions 8-9 cut the 1:1 box, which checkpoints of that
# time record and keep.
FAR_LIGHT_CROP = ("cam_front", 0.5, 0.2, 0.3, 0.3)
FAR_LIGHT_CROP_1TO1 = ("cam_front", 0.375, 0.125, 0.5, 0.5)


def crop_pixels(crop, width: int, height: int) -> tuple[int, int, int, int]:
    """(c0, r0, c1, r1): the columns c0..c1-1 and rows r0..r1-1 that the crop
    ``(camera, x0, y0, w, h)`` cuts from a ``width`` x ``height`` image."""
    _, x0, y0, w, h = crop
    c0, r0 = round(x0 * width), round(y0 * height)
    return c0, r0, c0 + round(w * width), r0 + round(h * height)


def shifted_box(box, dx: int, dy: int, width: int, height: int) -> tuple[int, int, int, int]:
    """The pixel box (c0, r0, c1, r1) moved by (dx, dy), its size kept; a move past the image's
    edge stops at the edge."""
    c0, r0, c1, r1 = box
    dx = min(max(int(dx), -c0), width - c1)
    dy = min(max(int(dy), -r0), height - r1)
    return c0 + dx, r0 + dy, c1 + dx, r1 + dy


def _cpu(**kw) -> RedLightConfig:
    h, w = _camera("cpu")         # 80 x 160
    # front + right, as measured on the whole val split (reports/cpu/redlight/README.md): F1
    # 0.823 (near-side 0.805, far-side 0.891) against 0.680 for the front camera alone, whose
    # view misses the near-side light beside the stop line
    return RedLightConfig(**{"backbone": "resnet18", "image_height": h, "image_width": w,
                             "cameras": FRONT_RIGHT, "crops": (FAR_LIGHT_CROP,), **kw})


def _tiny(**kw) -> RedLightConfig:
    h, w = _camera("tiny")        # 32 x 64
    return RedLightConfig(**{"backbone": "mobilenetv3_small_050", "image_height": h,
                             "image_width": w, "cameras": FRONT_RIGHT, **kw})


PRESETS = {"paper": _paper, "cpu": _cpu, "tiny": _tiny}


def preset_config(preset: str = "cpu", **overrides) -> RedLightConfig:
    """The red-light config of a SPEC 2 preset, with field overrides (e.g. ``pretrained=...``)."""
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    return replace(cfg, **overrides) if overrides else cfg


# -------------------------------------------------------------------------------------------------
# the model
# -------------------------------------------------------------------------------------------------
def _make_backbone(cfg: RedLightConfig) -> nn.Module:
    import timm

    check_backbone(cfg.backbone)
    kw = dict(num_classes=1, drop_rate=cfg.drop_rate)
    if cfg.pretrained is None:
        return timm.create_model(cfg.backbone, pretrained=False, **kw)
    path = os.fspath(cfg.pretrained)
    if not os.path.isfile(path):
        raise BevkitError(f"pretrained backbone weights not found: {path} (nothing is "
                          "downloaded; give a local file or None)")
    return timm.create_model(cfg.backbone, pretrained=True,
                             pretrained_cfg_overlay={"file": path}, **kw)


class RedLightClassifier(nn.Module):
    """``forward(images (B,N,3,H,W) in [0,1]) -> (B,)`` logits of "affected by a red light"."""

    def __init__(self, cfg: RedLightConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or preset_config("cpu")
        self.net = _make_backbone(cfg)
        if cfg.n_views > 1:            # the head reads the views' features side by side
            head = self.net.get_classifier()
            # the classifier's path may be nested (regnet: "head.fc")
            parent, _, name = self.net.pretrained_cfg["classifier"].rpartition(".")
            setattr(self.net.get_submodule(parent), name,
                    nn.Linear(cfg.n_views * head.in_features, 1))
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)
        # Channels-last conv weights: 1.2x less CPU time per frame for the cpu ResNet-18 on one
        # thread, same logits (tools/bench_channels_last.py); `.to(device)` keeps the layout.
        self.to(memory_format=torch.channels_last)

    def _resize(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[-2:]) == self.cfg.image_size:
            return x
        return F.interpolate(x, size=self.cfg.image_size, mode="bilinear", align_corners=False,
                             antialias=x.shape[-1] > self.cfg.image_width)

    def preprocess(self, images: torch.Tensor, crop_shift: torch.Tensor | None = None
                   ) -> torch.Tensor:
        """(B, N, 3, H, W) (or (B, 3, H, W) for one camera) -> normalised (B * V, 3, h, w):
        per frame the N cameras whole, then the crops (V views, frame-major).

        ``crop_shift`` (B, n_crops, 2) integers moves each frame's crop boxes by (dx, dy)
        pixels of the given images (training's box jitter, `shifted_box`); None: the boxes
        where the config puts them."""
        n = self.cfg.n_cameras
        if images.dim() == 4 and n == 1:
            images = images[:, None]
        if images.dim() != 5 or tuple(images.shape[1:3]) != (n, 3):
            raise BevkitError(f"red-light classifier on {n} camera(s) {list(self.cfg.cameras)} "
                              f"expects images (B, {n}, 3, H, W) in [0, 1], got "
                              f"{tuple(images.shape)}")
        images = images.float()
        B, H, W = images.shape[0], images.shape[-2], images.shape[-1]
        views = [self._resize(images.flatten(0, 1)).view(B, n, 3, *self.cfg.image_size)]
        if crop_shift is not None and tuple(crop_shift.shape) != (B, len(self.cfg.crops), 2):
            raise BevkitError(f"crop_shift must be (B, n_crops, 2) = {(B, len(self.cfg.crops), 2)}"
                              f", got {tuple(crop_shift.shape)}")
        for k, crop in enumerate(self.cfg.crops):
            cam = images[:, self.cfg.cameras.index(crop[0])]
            box = crop_pixels(crop, W, H)
            if crop_shift is None:
                c0, r0, c1, r1 = box
                views.append(self._resize(cam[:, :, r0:r1, c0:c1])[:, None])
                continue
            cuts = []
            for b, (dx, dy) in enumerate(crop_shift[:, k].tolist()):
                c0, r0, c1, r1 = shifted_box(box, dx, dy, W, H)
                cuts.append(self._resize(cam[b:b + 1, :, r0:r1, c0:c1]))
            views.append(torch.cat(cuts)[:, None])
        x = torch.cat(views, 1).flatten(0, 1)
        return (x - self.mean) / self.std

    def forward(self, images: torch.Tensor, crop_shift: torch.Tensor | None = None
                ) -> torch.Tensor:
        feats = self.net.forward_head(
            self.net.forward_features(self.preprocess(images, crop_shift)), pre_logits=True)
        feats = feats.reshape(-1, self.cfg.n_views * feats.shape[-1])   # view-major
        return self.net.get_classifier()(feats).squeeze(-1)

    @torch.no_grad()
    def predict_proba(self, images: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self(images))


def build(preset: str = "cpu", **overrides) -> RedLightClassifier:
    """Convenience: ``RedLightClassifier(preset_config(preset, **overrides))``."""
    return RedLightClassifier(preset_config(preset, **overrides))


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# -------------------------------------------------------------------------------------------------
# loss and metrics
# -------------------------------------------------------------------------------------------------
def loss(logit: torch.Tensor, label: torch.Tensor,
         pos_weight: float = DEFAULT_POS_WEIGHT) -> torch.Tensor:
    """Mean BCE with logits; ``pos_weight`` multiplies the positive (label 1) term."""
    logit = logit.reshape(-1)
    label = label.reshape(-1).to(logit.dtype)
    if logit.shape != label.shape:
        raise BevkitError(f"{logit.numel()} logits for {label.numel()} labels")
    pw = torch.tensor(float(pos_weight), dtype=logit.dtype, device=logit.device)
    return F.binary_cross_entropy_with_logits(logit, label, pos_weight=pw)


def metrics(labels, scores, threshold: float = 0.5) -> dict:
    """Binary classification report from scikit-learn.

    ``labels`` in {0, 1}; ``scores`` probabilities (thresholded at ``threshold``: positive when
    ``score >= threshold``). Returns plain Python numbers: ``n``, ``n_pos``, ``n_neg``,
    ``threshold``, ``accuracy``, ``precision``, ``recall``, ``f1``, ``balanced_accuracy``,
    ``auroc`` and ``confusion`` (``[[tn, fp], [fn, tp]]``, rows true 0/1, columns predicted 0/1).

    Degenerate cases are reported, not raised: with one class in ``labels`` AUROC is undefined
    and is ``None``, and balanced accuracy is the recall of the class present; precision with no
    predicted positive and recall with no true positive are 0 (``zero_division=0``).
    """
    from sklearn import metrics as skm

    y = np.asarray(labels).reshape(-1)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if y.shape != s.shape:
        raise BevkitError(f"{y.size} labels for {s.size} scores")
    if y.size == 0:
        raise BevkitError("no samples to score")
    if not np.isin(y, (0, 1)).all():
        raise BevkitError("labels must be 0 or 1")
    y = y.astype(int)
    pred = (s >= threshold).astype(int)
    one_class = np.unique(y).size < 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # sklearn warns on the one-class case handled below
        out = {
            "n": int(y.size),
            "n_pos": int(y.sum()),
            "n_neg": int(y.size - y.sum()),
            "threshold": float(threshold),
            "accuracy": float(skm.accuracy_score(y, pred)),
            "precision": float(skm.precision_score(y, pred, zero_division=0)),
            "recall": float(skm.recall_score(y, pred, zero_division=0)),
            "f1": float(skm.f1_score(y, pred, zero_division=0)),
            "balanced_accuracy": float(skm.balanced_accuracy_score(y, pred)),
            "auroc": None if one_class else float(skm.roc_auc_score(y, s)),
            "confusion": skm.confusion_matrix(y, pred, labels=[0, 1]).tolist(),
        }
    if one_class:
        # recall of the class present (sklearn agrees, after a warning; made explicit here)
        present = int(y[0])
        out["balanced_accuracy"] = float((pred == present).mean())
    return out


def best_threshold(labels, scores) -> float:
    """The decision threshold (positive when ``score >= threshold``) that maximises F1 on
    ``labels`` / ``scores``.

    Exact: every distinct score is a candidate cut, F1 = 2 TP / (TP + FP + P) from cumulative
    counts down the sorted scores. Among equal F1s the highest cut wins (fewer alarms for the
    same F1). The threshold returned lies halfway between the lowest score kept and the next
    lower one, so scores a little off the calibration set's do not flip at the boundary.
    Without positives F1 is 0 at every cut and 0.5 is returned.
    """
    y = np.asarray(labels).reshape(-1).astype(bool)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if y.shape != s.shape or y.size == 0:
        raise BevkitError(f"{y.size} labels for {s.size} scores")
    if not y.any():
        return 0.5
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    tp = np.cumsum(y)
    fp = np.cumsum(~y)
    f1 = 2 * tp / (tp + fp + y.sum())
    f1[:-1][s[1:] == s[:-1]] = -1.0         # a cut can only fall between distinct scores
    i = int(np.argmax(f1))
    if i + 1 == s.size:
        return float(s[i])
    t = (s[i] + s[i + 1]) / 2
    return float(t if s[i + 1] < t <= s[i] else s[i])


# -------------------------------------------------------------------------------------------------
# the decision over time: a red held for a moment
# -------------------------------------------------------------------------------------------------
def hold_steps(hold_s: float, dt: float) -> int:
    """Frames a red decision is held after the classifier's last red frame, ``round(hold_s /
    dt)`` (0: no hold). A negative hold is refused."""
    if hold_s < 0 or dt <= 0:
        raise BevkitError(f"a red-light hold must be >= 0 s (got {hold_s}) at a positive step "
                          f"(got {dt} s)")
    return int(round(hold_s / dt))


class HeldDecision:
    """The red-light decision of one episode, frame by frame, with a hold: red at frame t when
    the classifier said red at any of the frames t - steps .. t. It bridges gaps of up to
    ``steps`` frames inside a red stretch -- a policy trained on the ground-truth channel, which
    never flickers, takes one missing frame at the stop line as green -- at the price of ``steps``
    frames of red after the light turns green. ``steps`` 0 is the raw decision. `reset` at each
    episode's start."""

    def __init__(self, steps: int):
        self.steps = int(steps)
        self.reset()

    def reset(self) -> None:
        self.since_red = None            # frames since the last raw red; None: none yet

    def __call__(self, red: bool) -> bool:
        if red:
            self.since_red = 0
        elif self.since_red is not None:
            self.since_red += 1
        return self.since_red is not None and self.since_red <= self.steps


def held(decisions, steps: int) -> np.ndarray:
    """`HeldDecision` over one episode's raw decisions in frame order -> bool array."""
    h = HeldDecision(steps)
    return np.array([h(bool(d)) for d in np.asarray(decisions).reshape(-1)], bool)


# -------------------------------------------------------------------------------------------------
# checkpoint guard
# -------------------------------------------------------------------------------------------------
def model_spec(cfg: RedLightConfig) -> dict:
    """What a checkpoint records so a later load can be checked (JSON-friendly);
    ``input_shape`` is per camera."""
    return {"model": "redlight",
            "backbone": cfg.backbone,
            "input_shape": [3, cfg.image_height, cfg.image_width],
            "cameras": list(cfg.cameras),
            "crops": [list(c) for c in cfg.crops],
            "classes": ["red_light"]}


def spec_cameras(spec: dict) -> tuple[str, ...] | None:
    """The cameras a checkpoint's spec names; specs written before ``cameras`` existed say
    ``"camera": "front"``. None when the spec names none."""
    if spec.get("cameras"):
        return tuple(spec["cameras"])
    return ("cam_front",) if spec.get("camera") == "front" else None


def check_compatible(spec: dict, expected: dict, who: str = "red-light checkpoint") -> None:
    """Refuse a checkpoint whose spec differs from ``expected`` (see `checkpoint.check_spec`)."""
    check_spec(spec, expected, who)


__all__ = ["RedLightConfig", "RedLightClassifier", "PRESETS", "preset_config", "build",
           "check_backbone", "loss",
           "metrics", "best_threshold", "n_params", "model_spec", "spec_cameras",
           "check_compatible", "DEFAULT_POS_WEIGHT", "FRONT_RIGHT", "FAR_LIGHT_CROP",
           "FAR_LIGHT_CROP_1TO1", "crop_pixels", "shifted_box", "hold_steps",
           "HeldDecision", "held"]
