"""`bevkit train redlight`: the red-light classifier on a bevkit dataset (SPEC 11, thesis 4.3).

Input: the dataset cameras named by the model config's ``cameras`` (``paper``: ``cam_front``,
the thesis' input; ``cpu`` and ``tiny``: ``cam_front`` and ``cam_right``; ``bevkit train redlight
--cameras ...`` overrides), area-resampled by the reader to the model's input size
(``image_width x image_height`` of the preset's `RedLightConfig`: 320x160 in ``paper``, 160x80 in
``cpu``, 64x32 in ``tiny``), or delivered at the recorded 320x160 when the config cuts crops
(the cpu preset since session 8, `redlight.FAR_LIGHT_CROP`; the model resizes the whole views
itself). A resumed run keeps the backbone, cameras, crops (and the calibration episodes) its
``train.json`` records, so an older front-only run resumes as front-only. Label: the recorded
``red_light`` flag, "the ego is inside the stop zone of a red light on a lane it travels along"
(the simulator's rule, `bevkit.sim.infractions.InfractionMonitor.affected_by_red`).

Loss: BCE with logits and ``pos_weight`` 2.0 (`redlight.loss`); AdamW with a OneCycle schedule and
gradient clipping (the shared loop). The best checkpoint is kept by validation F1 at 0.5
(`redlight.metrics`, scikit-learn).

Augmentation is photometric only (brightness, contrast, colour gain per image,
`bevkit.train.simplebev.photometric`): no mirror, because light positions are side-specific
(near-side lights stand on the right of the approach, far-side ones across the junction).

Crop jitter (``crop_jitter`` (dx, dy), `bevkit train redlight --crop-jitter DX,DY`, pixels of
the recorded image; default none): during training each frame's crop boxes move by whole
pixels drawn uniformly from [-dx, dx] x [-dy, dy] (stopping at the image's edge), so the model
has to find the lamp inside the box rather than learn where it usually sits (session 13: moving
the box by 0.03 of its width under unchanged weights swung a stop's score between 0.02 and
0.39). Validation and the closed loop cut the boxes where the config puts them. Choose the
box so that every lamp stays inside it under the largest move, or the move flips labels.

Turn jitter (``turn_jitter`` degrees, `bevkit train redlight --turn-jitter DEG`; default none):
during training every camera image of a frame is warped as if the ego's heading were off by an
angle drawn uniformly from [-DEG, DEG] (`bevkit.render.camera.turn_views`: the homography of a
rotation about the vertical axis, exact up to the cameras' 1.3 m lever arm), the same angle for
all of the frame's cameras. Unlike crop jitter, the whole scene moves together (road, markings,
every lamp, the other camera), so a lamp keeps its place relative to the road that says whose
light it is, and only its place in the image changes, as it does when a car stops a few degrees
askew (session 12: a far-side stop missed whole, the ego turned 5.5 degrees, its lamp 15 px left
of every training lamp). The label does not change: it depends on the ego's position, not its
heading. The rig comes from the dataset's recorded calibration, scaled to the fed size.

Shuffle buffer: the loop's `RowGroupShuffleSampler` serves each batch from one row group (a
few seconds of one episode), so a batch's labels are nearly all 0 or all 1 and the red-light
episodes arrive in bursts; on the cpu run that made the loss swing between 0.01 and 1.5 per
few hundred samples, BatchNorm's running statistics follow the bursts and validation F1 stayed
0. The task therefore decorrelates the stream itself, like a tf.data shuffle buffer:
each incoming batch goes into a buffer of ``shuffle_buffer`` frames (cpu 4096, ~7 episodes,
~160 MB of 160x80 images, 1.3 GB at 320x160 with crops) and the step trains on as many frames
drawn uniformly from the buffer (once it is full the incoming frames take the drawn frames'
slots; while it fills, frames may be drawn twice).
The draws use the rng the loop passes in, so a run is reproducible; the buffer is not part
of ``last.pt``, so a resumed run refills it (not bit-identical to an uninterrupted one).
``shuffle_buffer=0`` turns it off. It runs in `augment`, i.e. only with augmentation on.

Decision threshold: the closed loop (`bevkit.env.perception`) calls a frame red when the
probability is at least best.json's ``threshold``, 0.5 by default: the operating point the loss
sets (BCE with ``pos_weight``). After training the best checkpoint is also *calibrated*: the
threshold that maximises F1 (`redlight.best_threshold`, one for every town: the model is never
told the light style) on a calibration subset of the *train* split, never the val split: every
``CALIB_STRIDE``-th frame of ``calib_episodes`` train episodes held out of training (chosen
round-robin over the towns so both light styles are in it; cpu 6 of the 54 train episodes).
With ``calib_episodes=0`` (the tiny preset, whose datasets have one or two train episodes) it
uses the train frames themselves, which the model has seen, so that threshold is optimistic.
best.json records it under ``calibration`` (``threshold``, F1 there and at 0.5, ``applied``);
``apply_calibration=True`` (`bevkit train redlight --apply-calibrated-threshold`) makes it the
decision threshold. It is not applied by default because with a calibration set of 6 episodes
one hard stop decides it: three cpu runs calibrated to 0.120, 0.054 and 0.009 (one stop in
dense fog, which the model scores near 0) and each time cost val F1 against 0.5 (session 7:
0.664 against 0.974; `reports/cpu/redlight/README.md`). `bevkit eval redlight` reports both.
Checkpoints from before this choice recorded the calibrated value as ``threshold`` and keep it.

Hold: best.json's ``hold_s`` (``hold_s=S``, `bevkit train redlight --hold-s S`; 0 and absent:
none) makes the closed loop keep a red decision for S seconds after the classifier's last red
frame (`redlight.HeldDecision`, frames = round(S / dt)), so that a flicker of a few frames while
the ego stands at the line does not read as green. It is a decision rule, like the threshold:
set on a finished run it only rewrites best.json (with the calibration, a minute or two);
`bevkit eval redlight` reports the metrics with it over each episode's frames in order.

Class balance: red-light frames are a minority (about 13 % of the cpu dataset). When the
dataset folder is known (``data=...``, which ``bevkit train redlight`` passes), the positives
of the train split (less the calibration episodes) are counted from the ``red_light`` column
with plain pyarrow before training (a fraction of a second), printed, and recorded in every
validation result (``train_frames``, ``train_positives``, ``train_positive_share`` in
best.json's ``val``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bevkit import BevkitError
from bevkit.models import redlight as rl
from bevkit.train.supervised import Task, TrainConfig, recorded_run

# every 2nd frame (0.2 s apart): neighbouring frames are nearly identical
CALIB_STRIDE = 2
CALIB_EPISODES = {"paper": 24, "cpu": 6, "tiny": 0}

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
    # peak lr 3e-4: at 1e-3 the first two-camera run collapsed to a constant output
    "cpu": TrainConfig(preset="cpu", batch_size=16, optimizer="adamw", lr=3e-4,
                       schedule="onecycle", weight_decay=1e-2, max_steps=2000, max_minutes=44,
                       val_every=300, val_frames=600, threads=1),
    "tiny": TrainConfig(preset="tiny", batch_size=4, optimizer="adamw", lr=2e-3,
                        schedule="onecycle", max_steps=12, val_every=6, val_frames=8,
                        threads=1),
}


def class_balance(root, split: str = "train", exclude=()) -> dict:
    """Frames and red-light positives of a split (less the episodes ``exclude``), from the
    ``red_light`` column (pyarrow only)."""
    from bevkit.data.dataset import open_shard, read_episodes
    root = Path(root)
    ep = read_episodes(root).to_pydict()
    keep = [k for k in range(len(ep["episode_id"]))
            if (split == "all" or ep["split"][k] == split)
            and ep["episode_id"][k] not in set(exclude)]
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


def train_balance(roots, calib_episodes: int = 0) -> dict:
    """`class_balance` of the train split over one or several dataset folders, less each one's
    ``calib_episodes`` calibration episodes."""
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    parts = [class_balance(r, "train", calibration_episodes(r, calib_episodes)) for r in roots]
    frames, positives = sum(p["frames"] for p in parts), sum(p["positives"] for p in parts)
    return {"split": "train", "frames": frames, "positives": positives,
            "positive_share": positives / frames if frames else 0.0}


def calibration_episodes(root, n: int) -> list[int]:
    """The ``n`` train episodes held out for the threshold calibration: round-robin over the
    towns (sorted), the lowest episode ids first, so every town (both light styles) is in."""
    from bevkit.data.dataset import read_episodes
    if n <= 0:
        return []
    ep = read_episodes(Path(root)).to_pydict()
    by_town: dict[str, list[int]] = {}
    for k in sorted(range(len(ep["episode_id"])), key=lambda k: ep["episode_id"][k]):
        if ep["split"][k] == "train":
            by_town.setdefault(ep["town"][k], []).append(int(ep["episode_id"][k]))
    total = sum(len(v) for v in by_town.values())
    if n >= total:
        raise BevkitError(f"{root}: the threshold calibration holds out {n} train episodes but "
                          f"the train split has {total}; collect more episodes or pass "
                          "--calib-episodes 0 (calibrate on the training frames)")
    picks: list[int] = []
    for rank in range(max(len(v) for v in by_town.values())):
        picks += [v[rank] for _, v in sorted(by_town.items()) if rank < len(v)]
    return sorted(picks[:n])


def check_cameras(cameras, available, who: str, where: str) -> None:
    """Refuse a model that reads a camera ``where`` (the dataset, the rig) does not have."""
    missing = [c for c in cameras if c not in tuple(available)]
    if missing:
        raise BevkitError(f"{who} reads the camera(s) {missing}, which {where} lacks (it has "
                          f"{list(available)}); use a model trained on those cameras "
                          f"(`bevkit train redlight --cameras {','.join(available)}`)")


def dataset_cameras(meta: dict) -> tuple[str, ...]:
    return tuple(meta.get("cameras", {}).get("names", ()))


def threshold_of(rec: dict) -> float:
    """A checkpoint record's decision threshold: the calibrated one, else 0.5 (older runs)."""
    t = rec.get("threshold")
    return 0.5 if t is None else float(t)


def hold_of(rec: dict) -> float:
    """A checkpoint record's red hold in seconds (module docstring); 0 for older runs."""
    return float(rec.get("hold_s") or 0.0)


@torch.no_grad()
def score(model, ds, indices, batch_size: int = 16, device="cpu", desc: str = "",
          progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(labels int 0/1, probabilities float64) of the frames ``indices`` of ``ds``."""
    from torch.utils.data import DataLoader, Subset
    from tqdm import tqdm
    labels, scores = [], []
    was_training = model.training
    model.eval()
    for batch in tqdm(DataLoader(Subset(ds, list(indices)), batch_size=batch_size), desc=desc,
                      unit="batch", disable=not progress):
        x = batch["cameras"].to(device).float() / 255.0
        scores.append(torch.sigmoid(model(x)).float().cpu().numpy())
        labels.append(batch["red_light"].numpy())
    model.train(was_training)
    return ((np.concatenate(labels) > 0.5).astype(int),
            np.concatenate(scores).astype(np.float64))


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
        self.calib_episodes = int(options.get("calib_episodes") or 0)
        self.apply_calibration = bool(options.get("apply_calibration"))
        self.hold_s = float(options.get("hold_s") or 0.0)
        self.crop_jitter = crop_jitter_of(options.get("crop_jitter"), self.cfg)
        self.turn_jitter = turn_jitter_of(options.get("turn_jitter"))
        self.turn_cameras = None                 # the rig at the fed size, from check_data
        if self.hold_s < 0:                       # refused before training, not at its end
            raise BevkitError(f"--hold-s must be >= 0 s (got {self.hold_s:g}); 0 is no hold")
        self.held_out: dict[str, list[int]] = {}     # dataset folder -> calibration episodes

    def canonical_model_config(self, d: dict) -> dict:
        try:                 # fills fields added since the run started (front-only 'cameras')
            return rl.RedLightConfig.from_dict(d).to_dict()
        except (BevkitError, TypeError):
            return d

    def init_config(self, d: dict) -> dict:
        """``--init`` may start from a run whose crop boxes sit elsewhere (the same cameras
        and count of crops, so the same views in the same order): a box's place and size only
        choose the pixels that are resized to the model's input."""
        return {**d, "crops": [c[0] for c in d.get("crops") or []]}

    def check_data(self, meta: dict) -> None:
        check_cameras(self.cfg.cameras, dataset_cameras(meta), "the red-light classifier",
                      "the dataset")
        if self.turn_jitter and self.turn_cameras is None:
            from bevkit.render.camera import CameraRig
            rig = CameraRig.from_dict(meta["cameras"]["calibration"]).scaled(
                *self.cfg.camera_size)
            self.turn_cameras = [rig[c] for c in self.cfg.cameras]
        cols = [c.get("name") for c in meta.get("columns", [])]
        if cols and "red_light" not in cols:
            raise BevkitError("the dataset records no 'red_light' column")
        if self.data is not None and self.balance is None:    # once, over all the datasets
            self.balance = train_balance(self.data, self.calib_episodes)
            b = self.balance
            print(f"redlight: train split {b['frames']} frames, {b['positives']} red-light "
                  f"positives ({100 * b['positive_share']:.1f} %), pos_weight "
                  f"{self.pos_weight:g}", flush=True)

    def train_episodes(self, root) -> list[int] | None:
        from bevkit.data.dataset import read_episodes
        held = self.held_out[str(root)] = calibration_episodes(root, self.calib_episodes)
        if not held:
            return None
        ep = read_episodes(Path(root)).to_pydict()
        return [int(e) for e, sp in zip(ep["episode_id"], ep["split"])
                if sp == "train" and int(e) not in held]

    def finish(self, out: Path, roots: list[Path], device) -> None:
        """Calibrate best.pt's decision threshold (module docstring) into best.json, on the
        calibration episodes of every dataset trained on."""
        import json
        from bevkit.data.dataset import open_split
        model, rec = load(out, device=device)
        held = [self.held_out.get(str(r)) or None for r in roots]
        ds = open_split(roots, "train", episodes=held, preset=self.preset,
                        **self.dataset_kwargs())
        idx = range(0, len(ds), CALIB_STRIDE)
        y, s = score(model, ds, idx, device=device)
        t = rl.best_threshold(y, s)
        episodes = (held[0] if len(roots) == 1 else
                    {str(r): h for r, h in zip(roots, held) if h}) or "all (seen in training)"
        cal = {"split": "train", "stride": CALIB_STRIDE, "frames": len(idx),
               "positives": int(y.sum()), "held_out": any(held),
               "episodes": episodes, "threshold": t,
               "f1": rl.metrics(y, s, t)["f1"], "f1_at_0.5": rl.metrics(y, s, 0.5)["f1"],
               "applied": self.apply_calibration}
        rec.update(threshold=t if self.apply_calibration else 0.5, calibration=cal,
                   hold_s=self.hold_s)
        tmp = out / "best.json.tmp"              # atomic, as the loop writes it
        tmp.write_text(json.dumps(rec, indent=2, sort_keys=True, default=float))
        tmp.replace(out / "best.json")
        print(f"redlight: calibrated threshold {t:.3f} on {len(idx)} train frames "
              f"({cal['positives']} red-light): F1 {cal['f1']:.3f} (at 0.5: "
              f"{cal['f1_at_0.5']:.3f}); decision threshold {rec['threshold']:.3f}"
              f"{'' if self.apply_calibration else ' (--apply-calibrated-threshold applies it)'}"
              f"; hold {self.hold_s:g} s", flush=True)

    def dataset_kwargs(self) -> dict:
        return {"fields": ("cameras", "red_light"), "cameras": self.cfg.cameras,
                "camera_size": self.cfg.camera_size, "fast_decode": True}

    def build_model(self):
        return rl.RedLightClassifier(self.cfg)

    def model_spec(self, model, meta: dict) -> dict:
        return rl.model_spec(self.cfg)

    def augment(self, batch, rng):
        from bevkit.train.simplebev import photometric
        batch = self.buffer(batch, rng)
        if self.turn_jitter:                     # each frame's views turned (module docstring)
            batch = {**batch, "cameras": self.turned(batch["cameras"], rng)}
        imgs = photometric(batch["cameras"].float() / 255.0, rng)
        out = {**batch, "cameras": imgs}
        if any(self.crop_jitter):                # each frame's boxes moved (module docstring)
            dx, dy = self.crop_jitter
            shape = (len(imgs), len(self.cfg.crops))
            out["crop_shift"] = torch.from_numpy(np.stack(
                [rng.integers(-dx, dx + 1, shape), rng.integers(-dy, dy + 1, shape)], -1))
        return out

    def turned(self, cameras: torch.Tensor, rng) -> torch.Tensor:
        """(B, N, 3, H, W) uint8 views, each frame's turned by its own angle in
        [-turn_jitter, turn_jitter] degrees."""
        from bevkit.render.camera import turn_views
        if self.turn_cameras is None:
            raise BevkitError("turn jitter needs the dataset's camera calibration; the task "
                              "reads it in check_data, which was not called")
        x = cameras.numpy()
        angles = rng.uniform(-self.turn_jitter, self.turn_jitter, len(x))
        return torch.from_numpy(np.stack([turn_views(f, self.turn_cameras, a)
                                          for f, a in zip(x, angles)]))

    def forward(self, model, batch):
        x = batch["cameras"]                     # (B, N, 3, H, W), the config's cameras
        if x.dtype == torch.uint8:
            x = x.float() / 255.0
        return model(x, batch.get("crop_shift"))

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
    """What a red-light checkpoint must record (and, when given, its input (3, H, W) per
    camera)."""
    exp = {"model": "redlight", "classes": ["red_light"]}
    if input_shape is not None:
        exp["input_shape"] = list(input_shape)
    return exp


def load(run, meta: dict | None = None, input_shape=None, device="cpu", cameras=None):
    """(model in eval mode, record) of a trained red-light run. A checkpoint of another model,
    or one whose input shape (3, H, W) differs from ``input_shape``, is refused; so is one that
    reads a camera the dataset of ``meta``, or the camera names ``cameras`` (a rig), lacks.
    The checkpoint decides its cameras (``model.cfg.cameras``)."""
    from bevkit.models.checkpoint import check_spec
    from bevkit.train.supervised import load_weights, read_record
    folder, rec = read_record(run, "redlight")
    who = f"red-light checkpoint {folder}"
    spec = rec.get("model_spec") or {}
    check_spec(spec, expected_spec(input_shape), who)
    cfg = rl.RedLightConfig.from_dict(rec["model_config"])
    own = rl.model_spec(cfg)          # what its config implies; specs before crops lack them
    check_spec(spec, {k: own[k] for k in ("input_shape", "backbone")
                      + (("crops",) if cfg.crops or spec.get("crops") else ())}, who)
    if rl.spec_cameras(spec) != cfg.cameras:
        raise BevkitError(f"{who}: its spec names the cameras {rl.spec_cameras(spec)}, its "
                          f"model config {list(cfg.cameras)}; the record is inconsistent")
    if meta is not None:
        check_cameras(cfg.cameras, dataset_cameras(meta), who, "the dataset")
    if cameras is not None:
        check_cameras(cfg.cameras, cameras, who, "the camera rig")
    model = rl.RedLightClassifier(replace(cfg, pretrained=None))
    load_weights(model, folder, who)
    return model.to(device).eval(), rec


SHUFFLE_BUFFER = {"paper": 16384, "cpu": 4096, "tiny": 16}
CROP_JITTER = {"paper": (0, 0), "cpu": (0, 0), "tiny": (0, 0)}   # pixels; docstring


def crop_jitter_of(value, cfg: rl.RedLightConfig) -> tuple[int, int]:
    """``crop_jitter`` (dx, dy) pixels, checked: non-negative integers, and only for a model
    that cuts crops."""
    if value is None:
        return (0, 0)
    try:
        dx, dy = (int(v) for v in value)
        ok = dx >= 0 and dy >= 0 and [dx, dy] == [float(v) for v in value]
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise BevkitError(f"--crop-jitter must be two non-negative whole pixel counts DX,DY "
                          f"(e.g. 16,8), got {value!r}")
    if (dx or dy) and not cfg.crops:
        raise BevkitError("--crop-jitter moves the crop boxes, and this model cuts none; add "
                          "a --crop or drop --crop-jitter")
    return (dx, dy)


def turn_jitter_of(value) -> float:
    """``turn_jitter`` degrees, checked: a finite number in [0, 30]."""
    if value is None:
        return 0.0
    try:
        deg = float(value)
    except (TypeError, ValueError):
        deg = float("nan")
    if not 0.0 <= deg <= 30.0:
        raise BevkitError(f"--turn-jitter must be a number of degrees in [0, 30] (e.g. 6), got "
                          f"{value!r}")
    return deg


def recorded_choices(out) -> dict:
    """The backbone, cameras, crops and training options a red-light run folder's
    ``train.json`` records ({} for a new folder); runs from before these options were
    front-only and calibrated on their training frames."""
    run = recorded_run(out) if out is not None else {}
    if run.get("task") != "redlight":
        return {}
    opts = (run.get("train") or {}).get("options") or {}
    mc = run.get("model_config") or {}
    return {"backbone": mc.get("backbone"),
            "cameras": list(mc.get("cameras") or ["cam_front"]),
            "crops": mc.get("crops") or [],
            "calib_episodes": int(opts.get("calib_episodes") or 0),
            "apply_calibration": bool(opts.get("apply_calibration")),
            "hold_s": float(opts.get("hold_s") or 0.0),
            "crop_jitter": list(opts.get("crop_jitter") or [0, 0]),
            "turn_jitter": float(opts.get("turn_jitter") or 0.0)}


def task_and_config(preset: str, data=None, pos_weight=None, model=None, shuffle_buffer=None,
                    backbone=None, cameras=None, crops=None, calib_episodes=None,
                    apply_calibration=None, hold_s=None, crop_jitter=None, turn_jitter=None,
                    out=None, **changes):
    """(RedLightTask, TrainConfig) of a preset; ``changes`` with value None are ignored.
    ``data`` (the dataset folder, or a list of them) lets the task count the train split's
    positives.
    ``backbone``, ``cameras``, ``crops``, ``calib_episodes``, ``apply_calibration``,
    ``hold_s``, ``crop_jitter`` and ``turn_jitter`` default to what the run folder ``out``
    records when it holds a run (so a resume keeps them), else to the preset's (the calibrated
    threshold is not applied)."""
    if preset not in PRESETS:
        raise BevkitError(f"unknown preset '{preset}'; choose one of {sorted(PRESETS)}")
    rec = recorded_choices(out)
    model = dict(model or {})
    backbone = backbone if backbone is not None else rec.get("backbone")
    if backbone is not None:
        model["backbone"] = rl.check_backbone(str(backbone))
    cameras = cameras if cameras is not None else rec.get("cameras")
    if cameras is not None:
        model["cameras"] = list(cameras)
    crops = crops if crops is not None else rec.get("crops")
    if crops is not None:
        model["crops"] = [list(c) for c in crops]
    if calib_episodes is None:
        calib_episodes = rec.get("calib_episodes", CALIB_EPISODES[preset])
    if apply_calibration is None:
        apply_calibration = rec.get("apply_calibration", False)
    if hold_s is None:
        hold_s = rec.get("hold_s", 0.0)
    if crop_jitter is None:
        crop_jitter = rec.get("crop_jitter", CROP_JITTER[preset])
    if turn_jitter is None:
        turn_jitter = rec.get("turn_jitter", 0.0)
    opts = {"data": None if data is None else (
                str(data) if isinstance(data, (str, Path)) else [str(d) for d in data]),
            "model": model,
            "pos_weight": rl.DEFAULT_POS_WEIGHT if pos_weight is None else float(pos_weight),
            "shuffle_buffer": int(SHUFFLE_BUFFER[preset] if shuffle_buffer is None
                                  else shuffle_buffer),
            "calib_episodes": int(calib_episodes), "apply_calibration": bool(apply_calibration),
            "hold_s": float(hold_s), "crop_jitter": list(crop_jitter),
            "turn_jitter": turn_jitter_of(turn_jitter)}
    cfg = replace(PRESETS[preset], options=opts,
                  **{k: v for k, v in changes.items() if v is not None})
    return RedLightTask(preset, opts), cfg


__all__ = ["RedLightTask", "ShuffleBuffer", "SHUFFLE_BUFFER", "PRESETS", "CALIB_EPISODES",
           "CALIB_STRIDE", "CROP_JITTER", "class_balance", "train_balance",
           "calibration_episodes", "check_cameras", "turn_jitter_of",
           "dataset_cameras", "expected_spec", "load", "recorded_choices", "score",
           "task_and_config", "threshold_of", "hold_of"]
