"""`bevkit train simplebev`: the SimpleBEV multi-head segmenter on a bevkit dataset (SPEC 11).

Inputs are the three recorded cameras, area-resampled to the model's input size; targets are
the requested BEV layers pooled to the model's output size (`bevkit.data.dataset.POOL`: area for
road and vehicles, max for thin lanes and small walkers). Loss: BCE with logits and per-class
``pos_weight`` (pedestrian 15, lane 8, vehicle 5, road 1; ``--pos-weight lane=4`` overrides).
The voxel lifting uses the calibration recorded in the dataset, which the checkpoint keeps.

Augmentation keeps the geometry consistent: photometric jitter per camera (brightness, contrast,
colour gain) and, when the rig is mirror-symmetric (the SPEC 8 rig is), a left-right mirror of
the whole scene -- every image flipped, the left and right cameras swapped, the BEV masks
flipped -- which is again a valid scene seen by the same rig.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import numpy as np
import torch

from bevkit import BevkitError
from bevkit.data import schema as S
from bevkit.eval.iou import IoUStats
from bevkit.geometry import BEV_AREA_M
from bevkit.models import simplebev as sb
from bevkit.render.camera import CameraRig, default_rig
from bevkit.train.supervised import Task, TrainConfig

PRESETS = {
    # 2 cores: a step of 4 takes 0.56 s alone at 2 threads (grid 48) and ~1.3 s at 1 thread
    # when two runs share the machine; 1800 steps (7,200 samples, 0.22 epoch of the 1 h
    # dataset) then fit the 60-minute goal with the validations.
    "cpu": TrainConfig(preset="cpu", batch_size=4, lr=3e-3, max_steps=1800, max_minutes=58,
                       val_every=300, val_frames=240, threads=2),
    "paper": TrainConfig(preset="paper", batch_size=8, lr=5e-4, max_steps=25_000,
                         val_every=1000, val_frames=2000, num_workers=4, threads=8),
    "tiny": TrainConfig(preset="tiny", batch_size=2, lr=3e-3, max_steps=20, val_every=10,
                        val_frames=8, threads=1),
}


def calibration_hash(calib: dict) -> str:
    """Hash of a rig's geometry (rounded), so checkpoints and datasets can be compared."""
    rig = CameraRig.from_dict(calib)
    rows = [[c.name, c.width, c.height, round(c.fov_deg, 6), round(c.x, 6), round(c.y, 6),
             round(c.z, 6), round(c.yaw_deg, 6), round(c.pitch_deg, 6), round(c.roll_deg, 6)]
            for c in rig]
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]


def mirror_symmetric(rig: CameraRig) -> bool:
    """True when mirroring the scene left-right maps the rig onto itself with the first and
    last cameras swapped (and every camera mirror-symmetric in itself)."""
    cams = list(rig)
    for a, b in zip(cams, reversed(cams)):
        if (a.width, a.height, a.fov_deg, a.x, a.z, a.pitch_deg) != \
                (b.width, b.height, b.fov_deg, b.x, b.z, b.pitch_deg):
            return False
        if abs(a.y + b.y) > 1e-9 or abs(a.yaw_deg + b.yaw_deg) > 1e-9 or a.roll_deg or b.roll_deg:
            return False
    return True


def photometric(images: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """images (B, N, 3, H, W) float in [0, 1]: brightness, contrast and colour gain per image."""
    B, N = images.shape[:2]
    bright = torch.from_numpy(rng.uniform(0.75, 1.25, (B, N, 1, 1, 1))).float()
    contrast = torch.from_numpy(rng.uniform(0.75, 1.25, (B, N, 1, 1, 1))).float()
    gain = torch.from_numpy(rng.uniform(0.92, 1.08, (B, N, 3, 1, 1))).float()
    mean = images.mean(dim=(2, 3, 4), keepdim=True)
    x = (images - mean) * contrast + mean
    return (x * bright * gain).clamp_(0.0, 1.0)


class SimpleBEVTask(Task):
    name = "simplebev"
    metric = "miou"

    def __init__(self, preset: str, options: dict):
        super().__init__(preset, options)
        classes = tuple(options.get("classes") or sb.THESIS_CLASSES_4)
        over = {k: v for k, v in options.get("model", {}).items()}
        self.cfg = sb.preset_config(preset, classes=classes, **over)
        self.pos_weight = sb.pos_weight_for(self.cfg.classes, options.get("pos_weight"))
        self.rig = default_rig()
        self.flip = True

    def check_data(self, meta: dict) -> None:
        cams = meta.get("cameras", {})
        if tuple(cams.get("names", ())) != S.CAMERA_COLUMNS:
            raise BevkitError(f"SimpleBEV needs the cameras {S.CAMERA_COLUMNS}; the dataset has "
                              f"{cams.get('names')}")
        layers = meta.get("bev", {}).get("layers", ())
        bad = [c for c in self.cfg.classes if c not in layers]
        if bad:
            raise BevkitError(f"the dataset records no BEV layer {bad}; choose --classes from "
                              f"{', '.join(layers)}")
        self.rig = CameraRig.from_dict(cams["calibration"])
        self.flip = mirror_symmetric(self.rig)

    def dataset_kwargs(self) -> dict:
        return {"fields": ("cameras", "masks"), "mask_classes": self.cfg.classes,
                "camera_size": (self.cfg.image_width, self.cfg.image_height),
                "bev_size": self.cfg.out_size, "fast_decode": True}

    def build_model(self):
        return sb.SimpleBEV(self.cfg, self.rig)

    def model_spec(self, model, meta: dict) -> dict:
        return model_spec(self.cfg, self.rig)

    def augment(self, batch, rng):
        imgs = batch["cameras"].float() / 255.0
        imgs = photometric(imgs, rng)
        masks = batch["masks"]
        if self.flip:
            flip = torch.from_numpy(rng.random(imgs.shape[0]) < 0.5)
            if flip.any():
                imgs[flip] = imgs[flip].flip(1).flip(-1)       # swap left/right, mirror each
                masks = masks.clone()
                masks[flip] = masks[flip].flip(-1)
        return {**batch, "cameras": imgs, "masks": masks}

    def forward(self, model, batch):
        x = batch["cameras"]
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        return model(x)

    def loss(self, out, batch):
        return sb.loss(out, batch["masks"], self.pos_weight.to(out.device))

    def val_start(self):
        return IoUStats(self.cfg.classes)

    def val_update(self, acc, out, batch):
        return acc.update(out, batch["masks"])

    def val_result(self, acc):
        return acc.result()


def model_spec(cfg: sb.SimpleBEVConfig, rig: CameraRig) -> dict:
    return {"model": "simplebev", "classes": list(cfg.classes),
            "input_shape": [len(rig), 3, cfg.image_height, cfg.image_width],
            "cameras": list(rig.names), "calibration": rig.to_dict(),
            "calibration_hash": calibration_hash(rig.to_dict()),
            "output_shape": [cfg.n_classes, cfg.out_size, cfg.out_size],
            "bev_area_m": BEV_AREA_M}


def expected_spec(meta: dict, classes=None) -> dict:
    """What a SimpleBEV checkpoint must record to run on the dataset of ``meta``."""
    cams = meta.get("cameras", {})
    exp = {"model": "simplebev", "cameras": list(cams.get("names", ())),
           "calibration_hash": calibration_hash(cams["calibration"]),
           "bev_area_m": float(meta.get("bev", {}).get("area_m", BEV_AREA_M))}
    if classes:
        exp["classes"] = list(classes)
    return exp


def load(run, meta: dict | None = None, classes=None, device="cpu"):
    """(model in eval mode, record) of a trained SimpleBEV run; with a dataset ``meta`` (and
    optionally the ``classes`` the caller needs) a mismatched checkpoint is refused."""
    from bevkit.models.checkpoint import check_spec
    from bevkit.train.supervised import load_weights, read_record
    folder, rec = read_record(run, "simplebev")
    spec = rec["model_spec"]
    if meta is not None:
        check_spec(spec, expected_spec(meta, classes), f"SimpleBEV checkpoint {folder}")
    elif classes:
        check_spec(spec, {"classes": list(classes)}, f"SimpleBEV checkpoint {folder}")
    cfg = sb.SimpleBEVConfig.from_dict(rec["model_config"])
    model = sb.SimpleBEV(cfg, CameraRig.from_dict(spec["calibration"]))
    load_weights(model, folder, f"SimpleBEV checkpoint {folder}")
    return model.to(device).eval(), rec


def task_and_config(preset: str, classes=None, pos_weight=None, **changes):
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    opts = {"classes": list(classes) if classes else None, "pos_weight": pos_weight or {}}
    cfg = replace(PRESETS[preset], options=opts,
                  **{k: v for k, v in changes.items() if v is not None})
    return SimpleBEVTask(preset, opts), cfg


__all__ = ["SimpleBEVTask", "PRESETS", "model_spec", "expected_spec", "load", "task_and_config",
           "calibration_hash", "mirror_symmetric", "photometric"]
