"""`bevkit train redlight`: the red-light classifier on a bevkit dataset (SPEC 11, thesis 4.3).

Input: the front camera only (``cameras=("cam_front",)``), area-resampled by the reader to the
model's input size (``image_width x image_height`` of the preset's `RedLightConfig`: 320x160 in
``paper``, 160x80 in ``cpu``, 64x32 in ``tiny``). Label: the recorded ``red_light`` flag, "the ego
is inside the stop zone of a red light on a lane it travels along" (the simulator's rule,
`bevkit.sim.infractions.InfractionMonitor.affected_by_red`).

Loss: BCE with logits and ``pos_weight`` 2.0 (`redlight.loss`); AdamW with a OneCycle schedule and
gradient clipping (the shared loop). The best checkpoint is kept by validation F1 at 0.5
(`redlight.metrics`, scikit-learn).

Augmentation is photometric only (brightness, contrast, colour gain per image,
`bevkit.train.simplebev.photometric`): no mirror, because light positions are side-specific
(near-side lights stand on the right of the approach, far-side ones across the junction).

Shuffle buffer: the loop's `RowGroupShuffleSampler` serves each batch from one row group (a
few seconds of one episode), so a batch's labels are nearly all 0 or all 1 and the red-light
episodes arrive in bursts; on the cpu run that made the loss swing between 0.01 and 1.5 per
few hundred samples, BatchNorm's running statistics follow the bursts and validation F1 stayed
0. The task therefore decorrelates the stream itself, like a tf.data shuffle buffer:
each incoming batch goes into a buffer of ``shuffle_buffer`` frames (cpu 4096, ~7 episodes,
~160 MB of 160x80 images) and the step trains on as many frames drawn uniformly from the
buffer (once it is full the incoming frames take the drawn frames' slots; while it fills,
frames may be drawn twice).
The draws use the rng the loop passes in, so a run is reproducible; the buffer is not part
of ``last.pt``, so a resumed run refills it (not bit-identical to an uninterrupted one).
``shuffle_buffer=0`` turns it off. It runs in `augment`, i.e. only with augmentation on.

Class balance: red-light frames are a minority (about 13 % of the cpu dataset). When the
dataset folder is known (``data=...``, which ``bevkit train redlight`` passes), the positives
of the train split are counted from the ``red_light`` column with plain pyarrow before
training (a fraction of a second), printed, and recorded in every validation result
(``train_frames``, ``train_positives``, ``train_positive_share`` in best.json's ``val``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bevkit import BevkitError
from bevkit.models import redlight as rl
from bevkit.train.supervised import Task, TrainConfig

CAMERA = "cam_front"

PRESETS = {
    # paper: efficientnet_b0 at 320x160; ~3 epochs of the 648k-frame paper train split
    "paper": TrainConfig(preset="paper", batch_size=32, optimizer="adamw", lr=1e-3,
                         schedule="onecycle", weight_decay=1e-2, max_steps=60_000,
                         val_every=2000, val_frames=4000, num_workers=4, threads=8),
    # cpu: resnet18 at 160x80, measured on the shared 2-core machine at 1 thread: ~1.1 s per
    # step of 16 with two other jobs running, ~1.3 s with three (the front-camera read is
    # ~0.9 ms a frame). The reported run did its 2000 steps (32k samples, ~1 epoch) in 26.8 min
    # (19.9 samples/s, two to three other jobs); a 1600-step run with three other jobs took
    # 36.7 min. With more load the 44-minute guard stops it before the OneCycle ends.
    "cpu": TrainConfig(preset="cpu", batch_size=16, optimizer="adamw", lr=1e-3,
                       schedule="onecycle", weight_decay=1e-2, max_steps=2000, max_minutes=44,
                       val_every=300, val_frames=600, threads=1),
    "tiny": TrainConfig(preset="tiny", batch_size=4, optimizer="adamw", lr=2e-3,
                        schedule="onecycle", max_steps=12, val_every=6, val_frames=8,
                        threads=1),
}


def class_balance(root, split: str = "train") -> dict:
    """Frames and red-light positives of a split, from the ``red_light`` column (pyarrow only)."""
    from bevkit.data.dataset import open_shard, read_episodes
    root = Path(root)
    ep = read_episodes(root).to_pydict()
    keep = [k for k in range(len(ep["episode_id"])) if split == "all" or ep["split"][k] == split]
    frames = positives = 0
    by_shard: dict[str, list[int]] = {}
    for k in keep:
        by_shard.setdefault(ep["shard"][k], []).append(k)
    for shard, ks in by_shard.items():
        lab = open_shard(root / shard).read(columns=["red_light"]).column("red_light")
        lab = np.asarray(lab.to_numpy(zero_copy_only=False), bool)
        for k in ks:
            a, n = int(ep["row_start"][k]), int(ep["frames"][k])
            frames += n
            positives += int(lab[a:a + n].sum())
    return {"split": split, "frames": frames, "positives": positives,
            "positive_share": positives / frames if frames else 0.0}


class ShuffleBuffer:
    """A shuffle buffer over batches of dicts of tensors (see the module docstring): a fixed
    array of ``size`` slots; while it fills, incoming frames take free slots and the output is
    drawn from the filled ones; once full, the drawn slots are replaced by the incoming frames."""

    def __init__(self, size: int):
        self.size = int(size)
        self.items: dict[str, torch.Tensor] | None = None
        self.filled = 0

    def __len__(self):
        return self.filled

    def __call__(self, batch: dict, rng: np.random.Generator) -> dict:
        n = len(batch["frame"])
        if self.size <= n:
            return batch
        keys = [k for k, v in batch.items() if torch.is_tensor(v) and len(v) == n]
        if self.items is None:
            self.items = {k: torch.empty((self.size,) + tuple(batch[k].shape[1:]),
                                         dtype=batch[k].dtype) for k in keys}
        if self.filled < self.size:
            k = min(n, self.size - self.filled)
            for key in keys:
                self.items[key][self.filled:self.filled + k] = batch[key][:k]
            self.filled += k
            pick = torch.from_numpy(rng.choice(self.filled, size=n, replace=False))
            out = {key: v[pick] for key, v in self.items.items()}
            if k < n:                            # the rest replaces drawn slots
                for key in keys:
                    self.items[key][pick[:n - k]] = batch[key][k:]
        else:
            pick = torch.from_numpy(rng.choice(self.size, size=n, replace=False))
            out = {key: v[pick] for key, v in self.items.items()}
            for key in keys:
                self.items[key][pick] = batch[key]
        return {**batch, **out}


class RedLightTask(Task):
    name = "redlight"
    metric = "f1"

    def __init__(self, preset: str, options: dict):
        super().__init__(preset, options)
        self.cfg = rl.preset_config(preset, **dict(options.get("model") or {}))
        self.pos_weight = float(options.get("pos_weight") or rl.DEFAULT_POS_WEIGHT)
        self.data = options.get("data")
        self.balance: dict | None = None
        self.buffer = ShuffleBuffer(int(options.get("shuffle_buffer", 0) or 0))

    def check_data(self, meta: dict) -> None:
        names = tuple(meta.get("cameras", {}).get("names", ()))
        if CAMERA not in names:
            raise BevkitError(f"the red-light classifier needs the camera '{CAMERA}'; the dataset "
                              f"has {list(names)}")
        cols = [c.get("name") for c in meta.get("columns", [])]
        if cols and "red_light" not in cols:
            raise BevkitError("the dataset records no 'red_light' column")
        if self.data is not None:
            self.balance = class_balance(self.data, "train")
            b = self.balance
            print(f"redlight: train split {b['frames']} frames, {b['positives']} red-light "
                  f"positives ({100 * b['positive_share']:.1f} %), pos_weight "
                  f"{self.pos_weight:g}", flush=True)

    def dataset_kwargs(self) -> dict:
        return {"fields": ("cameras", "red_light"), "cameras": (CAMERA,),
                "camera_size": (self.cfg.image_width, self.cfg.image_height),
                "fast_decode": True}

    def build_model(self):
        return rl.RedLightClassifier(self.cfg)

    def model_spec(self, model, meta: dict) -> dict:
        return rl.model_spec(self.cfg)

    def augment(self, batch, rng):
        from bevkit.train.simplebev import photometric
        batch = self.buffer(batch, rng)
        imgs = photometric(batch["cameras"].float() / 255.0, rng)
        return {**batch, "cameras": imgs}

    def forward(self, model, batch):
        x = batch["cameras"][:, 0]
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        return model(x)

    def loss(self, out, batch):
        return rl.loss(out, batch["red_light"], self.pos_weight)

    def val_start(self):
        return {"labels": [], "scores": []}

    def val_update(self, acc, out, batch):
        acc["labels"].append(batch["red_light"].detach().cpu().numpy())
        acc["scores"].append(torch.sigmoid(out.detach().float()).cpu().numpy())
        return acc

    def val_result(self, acc):
        y = np.concatenate(acc["labels"]) if acc["labels"] else np.zeros(0)
        s = np.concatenate(acc["scores"]) if acc["scores"] else np.zeros(0)
        res = rl.metrics(y > 0.5, s)
        if self.balance is not None:
            res.update({"train_frames": self.balance["frames"],
                        "train_positives": self.balance["positives"],
                        "train_positive_share": self.balance["positive_share"]})
        return res


def expected_spec(input_shape=None) -> dict:
    """What a red-light checkpoint must record (and, when given, its input (3, H, W))."""
    exp = {"model": "redlight", "camera": "front", "classes": ["red_light"]}
    if input_shape is not None:
        exp["input_shape"] = list(input_shape)
    return exp


def load(run, meta: dict | None = None, input_shape=None, device="cpu"):
    """(model in eval mode, record) of a trained red-light run. A checkpoint of another model,
    or one whose input shape (3, H, W) differs from ``input_shape``, is refused; with a dataset
    ``meta`` the dataset must record the front camera."""
    from bevkit.models.checkpoint import check_spec
    from bevkit.train.supervised import load_weights, read_record
    folder, rec = read_record(run, "redlight")
    who = f"red-light checkpoint {folder}"
    spec = rec.get("model_spec") or {}
    check_spec(spec, expected_spec(input_shape), who)
    cfg = rl.RedLightConfig.from_dict(rec["model_config"])
    check_spec(spec, {"input_shape": [3, cfg.image_height, cfg.image_width],
                      "backbone": cfg.backbone}, who)
    if meta is not None:
        names = tuple(meta.get("cameras", {}).get("names", ()))
        if CAMERA not in names:
            raise BevkitError(f"{who} needs the camera '{CAMERA}'; the dataset has {list(names)}")
    model = rl.RedLightClassifier(replace(cfg, pretrained=None))
    load_weights(model, folder, who)
    return model.to(device).eval(), rec


SHUFFLE_BUFFER = {"paper": 16384, "cpu": 4096, "tiny": 16}


def task_and_config(preset: str, data=None, pos_weight=None, model=None, shuffle_buffer=None,
                    **changes):
    """(RedLightTask, TrainConfig) of a preset; ``changes`` with value None are ignored.
    ``data`` (the dataset folder) lets the task count the train split's positives."""
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    opts = {"data": None if data is None else str(data), "model": dict(model or {}),
            "pos_weight": rl.DEFAULT_POS_WEIGHT if pos_weight is None else float(pos_weight),
            "shuffle_buffer": int(SHUFFLE_BUFFER[preset] if shuffle_buffer is None
                                  else shuffle_buffer)}
    cfg = replace(PRESETS[preset], options=opts,
                  **{k: v for k, v in changes.items() if v is not None})
    return RedLightTask(preset, opts), cfg


__all__ = ["RedLightTask", "ShuffleBuffer", "SHUFFLE_BUFFER", "PRESETS", "class_balance", "expected_spec", "load",
           "task_and_config", "CAMERA"]
