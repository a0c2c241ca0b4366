"""`bevkit train route`: the route-generation transformer on a bevkit dataset (SPEC 11, thesis
4.2.1).

One dataset read per frame gives the inputs and the target: the ``masks`` field with the BEV
layers ``("road", "lane", "route")`` pooled to the model's size (area for road and route, max
for the thin lane markings, `bevkit.data.dataset.POOL`), and the ``targets`` field, the next
five target waypoints in the ego frame (metres, x forward, y left), computed at collection from
GNSS and compass (`bevkit.sim.sensors.targets_in_ego`), not from privileged poses. The model sees
road and lane (channels 0-1) and the waypoints; the route layer (channel 2) is the target.

Training follows SPEC 11: BCE with logits (`route_transformer.loss`), Adam at a constant lr of
1e-3. The ``paper`` preset runs 40 epochs of the SPEC 2 paper dataset (20 h at 10 Hz with 10 %
val: 648,000 training frames; 40 epochs at batch 32 = 810,000 steps) -- on another dataset
size pass ``--steps`` (epochs x train frames / batch). The ``cpu`` preset is sized by
measurement on a shared 2-core machine (see `PRESETS`).

Augmentation: a left-right mirror of the whole sample with probability 0.5 -- the masks flipped
along their last axis (the BEV raster is centred left-right on the ego, so column c maps to
column S-1-c) and the waypoints' y negated -- drawn from the rng the loop passes in (a pure
function of (seed, step)). The mirrored scene drives on the other side of the road; the lane
choice then has to come from the waypoints rather than from a keep-right prior.

Ego shift (``--ego-shift M``, off by default): with probability ``shift_p`` (default 0.5) a
sample is seen from an ego moved sideways by a whole number of BEV pixels, up to M metres, with
the same heading (`ego_shift`). Every layer moves the other way across the raster, the columns
it uncovers are empty (not seen), and the waypoints' y drops by the same distance. For the
ground-truth layers this is exactly the frame the raster would show from there, apart from the
uncovered band. Why: the autopilot keeps the ego on its route, so the collected frames almost
never show an ego a lane away from it, and a model trained on them learnt to draw the route
through the ego's own lane whatever the waypoints say (Town06 in `reports/cpu/route/dagger.md`:
the agent, one lane off, followed that channel for 90 s). Shifted samples are the states a lane
away, with the route label where it truly is.

Shuffle buffer (`bevkit.train.redlight.ShuffleBuffer`, ``shuffle_buffer`` frames: cpu 4096):
the loop's row-group sampler serves each batch from a few seconds of one episode, and on the
first cpu run (Adam at a constant 1e-3) validation IoU peaked at 0.80 after 1000 steps and
then drifted down to 0.68 while the training loss kept falling -- the weights chase the
latest episodes (long straight roads, then a run of turns). BatchNorm was not the cause (batch
statistics at evaluation gave the same IoU). Training steps therefore draw their frames from a
buffer of recent frames spanning several episodes; the masks are kept as uint8 (binary) in it.

Validation metric ``iou``: route IoU at 0.5 summed over the validation frames
(`bevkit.eval.iou.IoUStats(["route"])`), the figure `bevkit eval route` reports.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from bevkit import BevkitError
from bevkit.eval.iou import IoUStats
from bevkit.geometry import BEV_AREA_M
from bevkit.models import route_transformer as rt
from bevkit.train.supervised import Task, TrainConfig

MASK_CLASSES = ("road", "lane", "route")     # inputs road, lane; target route
INPUT_CLASSES = ("road", "lane")
PAPER_EPOCHS = 40
PAPER_TRAIN_FRAMES = 648_000                 # 20 h x 3600 s x 10 Hz x 0.9
PAPER_BATCH = 32

PRESETS = {
    # paper: SPEC 11, Adam 1e-3, 40 epochs of the paper dataset (see the module docstring)
    "paper": TrainConfig(preset="paper", batch_size=PAPER_BATCH, optimizer="adam", lr=1e-3,
                         schedule="constant",
                         max_steps=math.ceil(PAPER_EPOCHS * PAPER_TRAIN_FRAMES / PAPER_BATCH),
                         val_every=5000, val_frames=4000, num_workers=4, threads=8),
    # cpu: measured on the 2-core machine at 1 thread: a train step of 16 takes ~0.5 s with
    # two other jobs running and ~0.67 s with three (the dataset read is ~0.6 ms a frame).
    # The reported run (four jobs on the two cores) did 3955 steps (63k samples, 1.95 epochs
    # of the 32,400-frame cpu dataset, 23.9 samples/s) in its 44-minute guard; 4000 steps
    # take ~35 min with fewer jobs. Constant lr: a stop by the guard is a clean stop.
    "cpu": TrainConfig(preset="cpu", batch_size=16, optimizer="adam", lr=1e-3,
                       schedule="constant", max_steps=4000, max_minutes=44, val_every=500,
                       val_frames=600, threads=1),
    "tiny": TrainConfig(preset="tiny", batch_size=4, optimizer="adam", lr=1e-3,
                        schedule="constant", max_steps=12, val_every=6, val_frames=8,
                        threads=1),
}


def mirror(masks: torch.Tensor, waypoints: torch.Tensor, flip: torch.Tensor):
    """Left-right mirror of the samples where ``flip`` (B,) is true: masks (B, C, S, S) flipped
    along the last axis, waypoints (B, N, 2) with y negated. Returns new tensors."""
    masks, waypoints = masks.clone(), waypoints.clone()
    if flip.any():
        masks[flip] = masks[flip].flip(-1)
        waypoints[flip, :, 1] = -waypoints[flip, :, 1]
    return masks, waypoints


def ego_shift(masks: torch.Tensor, waypoints: torch.Tensor, shift_px: torch.Tensor,
              px_per_m: float):
    """The samples seen from an ego moved sideways by ``shift_px`` (B,) whole BEV pixels (left
    positive), same heading. A point's ego-frame y drops by the shift, and its column
    (u = u0 - y * px_per_m, `bevkit.geometry.BevGrid`) grows by it: every mask moves right by
    ``shift_px`` columns, the uncovered columns are zero, and the waypoints' y drops by
    ``shift_px / px_per_m``. Returns new tensors."""
    out, wp = masks.clone(), waypoints.clone()
    for i in torch.nonzero(shift_px).flatten().tolist():
        s = int(shift_px[i])
        out[i] = 0
        if s > 0:
            out[i, ..., s:] = masks[i, ..., :-s]
        else:
            out[i, ..., :s] = masks[i, ..., -s:]
        wp[i, :, 1] -= s / px_per_m
    return out, wp


class RouteTask(Task):
    name = "route"
    metric = "iou"

    def __init__(self, preset: str, options: dict):
        super().__init__(preset, options)
        self.cfg = rt.preset_config(preset, **dict(options.get("model") or {}))
        self.flip_p = float(options.get("flip_p", 0.5))
        self.pos_weight = options.get("pos_weight")
        self.shift_m = float(options.get("shift_m", 0.0) or 0.0)
        self.shift_p = float(options.get("shift_p", 0.5))
        if self.shift_m < 0 or not 0.0 <= self.shift_p <= 1.0:
            raise BevkitError(f"--ego-shift {self.shift_m:g} with probability {self.shift_p:g}: "
                              "give a distance in metres >= 0 and a probability in [0, 1]")
        from bevkit.train.redlight import ShuffleBuffer
        self.buffer = ShuffleBuffer(int(options.get("shuffle_buffer", 0) or 0))

    def check_data(self, meta: dict) -> None:
        bev = meta.get("bev", {})
        missing = [c for c in MASK_CLASSES if c not in bev.get("layers", ())]
        if missing:
            raise BevkitError(f"the route model needs the BEV layers {list(MASK_CLASSES)}; the "
                              f"dataset records no {missing}")
        check_area(self.cfg, meta, "the route model")

    def dataset_kwargs(self) -> dict:
        return {"fields": ("masks", "targets"), "mask_classes": MASK_CLASSES,
                "bev_size": self.cfg.bev_px}

    def build_model(self):
        return rt.RouteTransformer(self.cfg)

    def model_spec(self, model, meta: dict) -> dict:
        return rt.model_spec(self.cfg)

    def augment(self, batch, rng):
        if self.buffer.size > 0:
            batch = self.buffer({**batch, "masks": (batch["masks"] > 0.5).to(torch.uint8)}, rng)
            batch = {**batch, "masks": batch["masks"].float()}
        flip = torch.from_numpy(rng.random(len(batch["frame"])) < self.flip_p)
        masks, wp = mirror(batch["masks"], batch["targets"], flip)
        if self.shift_m > 0:     # drawn only when on, so runs without it keep their stream
            n, k = len(flip), self.cfg.px_per_m
            on = rng.random(n) < self.shift_p
            px = np.rint(rng.uniform(-self.shift_m, self.shift_m, n) * k) * on
            masks, wp = ego_shift(masks, wp, torch.from_numpy(px.astype(np.int64)), k)
        return {**batch, "masks": masks, "targets": wp}

    def forward(self, model, batch):
        return model(batch["masks"][:, :2], batch["targets"])

    def loss(self, out, batch):
        return rt.loss(out, batch["masks"][:, 2:3], self.pos_weight)

    def val_start(self):
        return IoUStats(["route"])

    def val_update(self, acc, out, batch):
        return acc.update(out, batch["masks"][:, 2:3])

    def val_result(self, acc):
        r = acc.result()
        c = r["classes"]["route"]
        return {"iou": float(c["iou"] or 0.0), "precision": c["precision"],
                "recall": c["recall"], "best_threshold": c["best_threshold"],
                "best_iou": c["best_iou"], "frames": r["frames"]}


def check_area(cfg: rt.RouteTransformerConfig, meta: dict, who: str) -> None:
    area = float(meta.get("bev", {}).get("area_m", BEV_AREA_M))
    mine = cfg.bev_px / cfg.px_per_m
    if abs(area - mine) > 1e-6:
        raise BevkitError(f"{who} covers {mine:g} m of BEV ({cfg.bev_px} px at "
                          f"{cfg.px_per_m:g} px/m); the dataset's BEV covers {area:g} m")


def expected_spec(input_shape=None) -> dict:
    """What a route checkpoint must record to take ego-frame waypoints (and, when given, masks
    of ``input_shape`` (2, S, S))."""
    exp = {"model": "route_transformer", "n_waypoints": rt.N_WAYPOINTS,
           "waypoint_frame": "ego_m", "classes": ["route"]}
    if input_shape is not None:
        exp["input_shape"] = list(input_shape)
    return exp


def load(run, meta: dict | None = None, input_shape=None, device="cpu"):
    """(model in eval mode, record) of a trained route run. A checkpoint of another model, one
    whose input shape differs from ``input_shape`` or whose BEV area differs from the dataset
    of ``meta`` is refused with a `BevkitError`."""
    from bevkit.models.checkpoint import check_spec
    from bevkit.train.supervised import load_weights, read_record
    folder, rec = read_record(run, "route")
    who = f"route checkpoint {folder}"
    spec = rec.get("model_spec") or {}
    check_spec(spec, expected_spec(input_shape), who)
    cfg = rt.RouteTransformerConfig.from_dict(rec["model_config"])
    check_spec(spec, {"input_shape": [2, cfg.bev_px, cfg.bev_px]}, who)
    if meta is not None:
        check_area(cfg, meta, who)
    model = rt.RouteTransformer(cfg)
    load_weights(model, folder, who)
    return model.to(device).eval(), rec


SHUFFLE_BUFFER = {"paper": 16384, "cpu": 4096, "tiny": 16}


def task_and_config(preset: str, flip_p=None, model=None, shuffle_buffer=None, shift_m=None,
                    shift_p=None, **changes):
    """(RouteTask, TrainConfig) of a preset; ``changes`` with value None are ignored. The ego
    shift is recorded only when on, so runs without it keep their recorded options."""
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    opts = {"flip_p": 0.5 if flip_p is None else float(flip_p), "model": dict(model or {}),
            "shuffle_buffer": int(SHUFFLE_BUFFER[preset] if shuffle_buffer is None
                                  else shuffle_buffer)}
    if shift_m:
        opts.update(shift_m=float(shift_m), shift_p=0.5 if shift_p is None else float(shift_p))
    elif shift_p is not None:
        raise BevkitError("--ego-shift-p needs --ego-shift METRES (the largest sideways move)")
    cfg = replace(PRESETS[preset], options=opts,
                  **{k: v for k, v in changes.items() if v is not None})
    return RouteTask(preset, opts), cfg


__all__ = ["RouteTask", "PRESETS", "SHUFFLE_BUFFER", "MASK_CLASSES", "INPUT_CLASSES", "mirror",
           "ego_shift", "expected_spec", "load", "task_and_config", "check_area"]
