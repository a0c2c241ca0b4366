"""Reading a dataset: `BevDataset`, a map-style torch Dataset (SPEC 10).

- Only `episodes.parquet`, `meta.json` and the shards' footers (to refuse foreign files and
  other schema versions up front) are read when the dataset is built; shards are opened
  lazily, per process (each DataLoader worker opens its own handles on first use, and sets
  OpenCV to one thread).
- Only the columns the requested fields need are read, one row group at a time, and the last
  row groups read are kept (`cache_row_groups`, default 3; history stacks need up to two).
- Cameras: JPEG decoded with OpenCV, resampled to the preset with `cv2.INTER_AREA`, RGB,
  uint8 (n_cameras, 3, H, W). `fast_decode=True` lets libjpeg decode at 1/2, 1/4 or 1/8 scale
  when the preset size is exactly that (DCT-domain scaling, close to area averaging; faster).
- BEV: layers unpacked from the bits at 192 px and pooled to the preset size by an integer
  factor: area (mean >= 0.5) for road, route, vehicle and the stop-zone layers; max for lane,
  lane_broken and pedestrian, so thin and small things survive (override with `pool`).
- "bev": the ROACH 15-channel stack from frames t-15, t-10, t-5, t of the same episode
  (`bevkit.render.bev.history_indices`, `roach_stack`), at the preset size.
- Unknown schema versions are refused with a clear `BevkitError`.

Fields (the `fields` argument) and what each sample holds:

| field | value | columns read |
|---|---|---|
| cameras | uint8 (n_cam, 3, H, W) RGB at the preset camera size | cam_* |
| masks | float32 (C, S, S), the `mask_classes` (default road, lane, vehicle, pedestrian) | bev_layers |
| layers | bool (9, S, S), all layers | bev_layers |
| bev | float32 (15, S, S) ROACH stack with history | bev_layers |
| red_light | float32 () | red_light |
| targets | float32 (5, 2) next targets, ego frame, metres (from GNSS + compass) | target_ego |
| control | float32 (3,) expert's clean steer, throttle, brake (the label) | expert_* |
| executed | float32 (3,) executed steer, throttle, brake | steer, throttle, brake |
| measurements | float32 (6,) ROACH: throttle, steer, brake, gear/5, vx, vy (executed controls) | ... |

Every sample also holds `episode_id` and `frame` (int64).

For throughput, iterate with `RowGroupShuffleSampler`: it shuffles row groups and the frames
inside each, so consecutive indices (one DataLoader batch) hit the same cached row group. Plain
random shuffling reads one row group per sample.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from bevkit import BevkitError
from bevkit.data import schema as S
from bevkit.render.bev import BEV_LAYERS, LAYER_INDEX, history_indices, roach_stack

try:
    import torch
    from torch.utils.data import ConcatDataset, Dataset, Sampler
except ImportError:  # pragma: no cover
    torch = None
    ConcatDataset, Dataset, Sampler = object, object, object

FIELDS = ("cameras", "masks", "layers", "bev", "red_light", "targets", "control", "executed",
          "measurements")
MASK_CLASSES = ("road", "lane", "vehicle", "pedestrian")
POOL = {"road": "area", "route": "area", "lane": "max", "lane_broken": "max", "vehicle": "area",
        "pedestrian": "max", "tl_green": "area", "tl_yellow": "area", "tl_red": "area"}
_FIELD_COLUMNS = {
    "masks": ("bev_layers",), "layers": ("bev_layers",), "bev": ("bev_layers",),
    "red_light": ("red_light",), "targets": ("target_ego",),
    "control": ("expert_steer", "expert_throttle", "expert_brake"),
    "executed": ("steer", "throttle", "brake"),
    "measurements": ("throttle", "steer", "brake", "gear", "vel_x", "vel_y"),
}


_WHAT_IS_A_DATASET = "give a folder written by bevkit collect"


def read_meta(root: Path) -> dict:
    from bevkit.config import check_version as check_config_version
    root = Path(root)
    p = root / S.META_FILE
    if not root.is_dir():
        raise BevkitError(f"'{root}' is not a bevkit dataset: no such folder; "
                          f"{_WHAT_IS_A_DATASET}")
    if not p.is_file():
        raise BevkitError(f"'{root}' is not a bevkit dataset: no {S.META_FILE}; "
                          f"{_WHAT_IS_A_DATASET}")
    try:
        meta = json.loads(p.read_text())
    except ValueError as e:
        raise BevkitError(f"{p}: not valid JSON ({e}); {_WHAT_IS_A_DATASET}") from None
    if not isinstance(meta, dict) or meta.get("format") != S.FORMAT_NAME:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise BevkitError(f"{p}: not a bevkit dataset (format {got!r}); {_WHAT_IS_A_DATASET}")
    S.check_version(meta.get("schema_version"), str(p))
    check_config_version((meta.get("config") or {}).get("schema_version", 1), str(p))
    return meta


def read_episodes(root: Path):
    p = Path(root) / S.EPISODES_FILE
    if not p.exists():
        raise BevkitError(f"'{root}': no {S.EPISODES_FILE}")
    try:
        t = pq.read_table(p)
    except Exception as e:  # noqa: BLE001  (any unreadable file means the same to the user)
        raise BevkitError(f"{p}: not a readable Parquet file ({e}); run bevkit dataset "
                          "validate") from None
    raw = (t.schema.metadata or {}).get(S.KV_SCHEMA_VERSION)
    if raw is not None:
        S.check_version(int(raw), str(p))
    if raw is None or tuple(t.schema.names) != S.EPISODE_NAMES:
        raise BevkitError(f"{p}: not a bevkit episodes table (columns {t.schema.names[:4]}...); "
                          "run bevkit dataset validate, or re-collect the dataset")
    return t


def open_shard(path: Path) -> pq.ParquetFile:
    """Open one shard, refusing a missing or foreign file and other schema versions."""
    try:
        f = pq.ParquetFile(str(path))
    except Exception as e:  # noqa: BLE001
        raise BevkitError(f"{path}: cannot open shard ({e}); run bevkit dataset validate") \
            from None
    S.check_shard_schema(f.schema_arrow, str(path))
    return f


def pool_layers(layers: np.ndarray, size: int, names=BEV_LAYERS, pool: dict | None = None
                ) -> np.ndarray:
    """bool (C, 192, 192) -> bool (C, size, size) by integer-factor area or max pooling."""
    n = layers.shape[-1]
    if size == n:
        return layers.astype(bool, copy=False)
    if n % size:
        raise BevkitError(f"BEV size {size} must divide the recorded {n} px")
    f = n // size
    pool = {**POOL, **(pool or {})}
    src = layers.view(np.uint8) if layers.dtype == bool else (layers != 0).view(np.uint8)
    count = np.zeros(layers.shape[:-2] + (size, size), np.uint8 if f < 16 else np.int32)
    for i in range(f):                 # strided sums: much faster than reshape + reduce
        for j in range(f):
            count += src[..., i::f, j::f]
    is_max = np.array([pool.get(name, "area") == "max" for name in names])
    thresh = np.where(is_max, 1, (f * f + 1) // 2).astype(count.dtype)
    return count >= thresh.reshape((-1, 1, 1))


class BevDataset(Dataset):
    """Map-style dataset over the frames of one split (see the module docstring)."""

    def __init__(self, root, split: str = "train", fields=("cameras", "masks"),
                 preset="cpu", mask_classes=MASK_CLASSES, cameras=S.CAMERA_COLUMNS,
                 camera_size: tuple[int, int] | None = None, bev_size: int | None = None,
                 pool: dict | None = None, fast_decode: bool = False, cache_row_groups: int = 3,
                 episodes=None):
        from bevkit.config import Config, get_config
        self.root = Path(root)
        self.meta = read_meta(self.root)
        cfg = preset if isinstance(preset, Config) else get_config(preset)
        unknown = set(fields) - set(FIELDS)
        if unknown:
            raise BevkitError(f"unknown field(s) {sorted(unknown)}; choose from {FIELDS}")
        bad = [c for c in mask_classes if c not in LAYER_INDEX]
        if bad:
            raise BevkitError(f"unknown mask class(es) {bad}; choose from {BEV_LAYERS}")
        bad = [c for c in cameras if c not in S.CAMERA_COLUMNS]
        if bad:
            raise BevkitError(f"unknown camera(s) {bad}; choose from {S.CAMERA_COLUMNS}")
        if split not in ("train", "val", "all"):
            raise BevkitError(f"split must be train, val or all, got '{split}'")
        self.fields = tuple(fields)
        self.cameras = tuple(cameras)
        self.mask_classes = tuple(mask_classes)
        self.mask_idx = np.array([LAYER_INDEX[c] for c in self.mask_classes])
        self.camera_size = tuple(camera_size or (cfg.cameras.width, cfg.cameras.height))
        self.bev_size = int(bev_size or cfg.bev.size_px)
        self.pool = dict(pool or {})
        self.fast_decode = bool(fast_decode)
        self.cache_row_groups = max(1, int(cache_row_groups))
        cols = {"episode_id", "frame"}
        if "cameras" in self.fields:
            cols.update(self.cameras)
        for f in self.fields:
            cols.update(_FIELD_COLUMNS.get(f, ()))
        self.columns = [c for c in S.COLUMN_NAMES if c in cols]
        ep = read_episodes(self.root).to_pydict()
        keep = [k for k in range(len(ep["episode_id"]))
                if (split == "all" or ep["split"][k] == split)
                and (episodes is None or ep["episode_id"][k] in set(episodes))]
        self.shards = sorted({ep["shard"][k] for k in keep})
        sidx = {s: i for i, s in enumerate(self.shards)}
        self.ep_id = np.array([ep["episode_id"][k] for k in keep], np.int64)
        self.ep_town = [ep["town"][k] for k in keep]
        self.ep_shard = np.array([sidx[ep["shard"][k]] for k in keep], np.int64)
        self.ep_row = np.array([ep["row_start"][k] for k in keep], np.int64)
        self.ep_frames = np.array([ep["frames"][k] for k in keep], np.int64)
        self.ep_start = np.concatenate([[0], np.cumsum(self.ep_frames)]).astype(np.int64)
        self.rg_frames = int(self.meta.get("collect", {}).get("row_group_frames", 64))
        self._pid = None
        for rel in self.shards:      # footers only: refuse unreadable data before any work
            open_shard(self.root / rel)

    # -- process-local state (never pickled) ---------------------------------------------------
    def __getstate__(self):
        d = dict(self.__dict__)
        for k in ("_files", "_rg_starts", "_cache"):
            d.pop(k, None)
        d["_pid"] = None
        return d

    def _ensure_open(self):
        if self._pid != os.getpid():
            cv2.setNumThreads(1)
            self._files: dict[int, pq.ParquetFile] = {}
            self._rg_starts: dict[int, np.ndarray] = {}
            self._cache: OrderedDict = OrderedDict()
            self._pid = os.getpid()

    def _file(self, s: int) -> pq.ParquetFile:
        f = self._files.get(s)
        if f is None:
            f = open_shard(self.root / self.shards[s])
            md = f.metadata
            self._rg_starts[s] = np.cumsum([0] + [md.row_group(g).num_rows
                                                  for g in range(md.num_row_groups)])
            self._files[s] = f
        return f

    def _row_group(self, s: int, g: int) -> dict:
        key = (s, g)
        c = self._cache.get(key)
        if c is not None:
            self._cache.move_to_end(key)
            return c
        t = self._file(s).read_row_group(g, columns=self.columns)
        c = {}
        for name in self.columns:
            col = t.column(name)
            if name in S.BINARY_COLUMNS:
                c[name] = col.to_pylist()
            elif name == "target_ego":
                c[name] = col.combine_chunks().flatten().to_numpy().reshape(-1, 2 * S.N_TARGETS)
            else:
                c[name] = col.to_numpy()
        self._cache[key] = c
        while len(self._cache) > self.cache_row_groups:
            self._cache.popitem(last=False)
        return c

    def _locate(self, s: int, row: int) -> tuple[dict, int]:
        self._file(s)
        starts = self._rg_starts[s]
        g = int(np.searchsorted(starts, row, side="right") - 1)
        return self._row_group(s, g), row - int(starts[g])

    # -- decoding ------------------------------------------------------------------------------
    def _decode(self, data: bytes) -> np.ndarray:
        W, H = self.camera_size
        buf = np.frombuffer(data, np.uint8)
        flag = cv2.IMREAD_COLOR
        if self.fast_decode:
            for k, fl in ((2, cv2.IMREAD_REDUCED_COLOR_2), (4, cv2.IMREAD_REDUCED_COLOR_4),
                          (8, cv2.IMREAD_REDUCED_COLOR_8)):
                if (W * k, H * k) == (S.CAMERA_SHAPE[1], S.CAMERA_SHAPE[0]):
                    flag = fl
        img = cv2.imdecode(buf, flag)
        if img is None:
            raise BevkitError(f"{self.root}: a camera image does not decode (corrupt JPEG)")
        if img.shape[1] != W or img.shape[0] != H:
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        return img[:, :, ::-1]

    def _layers(self, rg, r) -> np.ndarray:
        from bevkit.data.writer import unpack_bev
        return unpack_bev(rg["bev_layers"][r])

    # -- the Dataset ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.ep_start[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Global index -> (position of the episode in this dataset, frame)."""
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(index)
        e = int(np.searchsorted(self.ep_start, index, side="right") - 1)
        return e, int(index - self.ep_start[e])

    def __getitem__(self, index: int) -> dict:
        self._ensure_open()
        e, f = self.locate(int(index))
        s, row0 = int(self.ep_shard[e]), int(self.ep_row[e])
        rg, r = self._locate(s, row0 + f)
        out = {"episode_id": torch.tensor(int(self.ep_id[e])), "frame": torch.tensor(f)}
        if int(rg["frame"][r]) != f or int(rg["episode_id"][r]) != int(self.ep_id[e]):
            raise BevkitError(f"{self.root / self.shards[s]}: row {row0 + f} is not episode "
                              f"{self.ep_id[e]} frame {f}; run bevkit dataset validate")
        if "cameras" in self.fields:
            imgs = np.stack([self._decode(rg[c][r]) for c in self.cameras])
            out["cameras"] = torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2)))
        need_layers = {"masks", "layers", "bev"} & set(self.fields)
        if need_layers:
            cur = self._layers(rg, r)
            if "masks" in self.fields:
                m = pool_layers(cur[self.mask_idx], self.bev_size, self.mask_classes, self.pool)
                out["masks"] = torch.from_numpy(m.astype(np.float32))
            if "layers" in self.fields:
                out["layers"] = torch.from_numpy(pool_layers(cur, self.bev_size,
                                                             pool=self.pool))
            if "bev" in self.fields:
                hist = []
                for fh in history_indices(f):
                    if fh == f:
                        hist.append(cur)
                    else:
                        rgh, rh = self._locate(s, row0 + fh)
                        hist.append(self._layers(rgh, rh))
                h = pool_layers(np.stack(hist), self.bev_size, pool=self.pool)
                out["bev"] = torch.from_numpy(roach_stack(h))
        if "red_light" in self.fields:
            out["red_light"] = torch.tensor(float(rg["red_light"][r]))
        if "targets" in self.fields:
            out["targets"] = torch.from_numpy(
                rg["target_ego"][r].reshape(S.N_TARGETS, 2).astype(np.float32))
        if "control" in self.fields:
            out["control"] = torch.tensor([float(rg[c][r]) for c in _FIELD_COLUMNS["control"]])
        if "executed" in self.fields:
            out["executed"] = torch.tensor([float(rg[c][r]) for c in _FIELD_COLUMNS["executed"]])
        if "measurements" in self.fields:
            out["measurements"] = torch.tensor(
                [float(rg["throttle"][r]), float(rg["steer"][r]), float(rg["brake"][r]),
                 float(rg["gear"][r]) / 5.0, float(rg["vel_x"][r]), float(rg["vel_y"][r])])
        return out

    # -- grouping for samplers -----------------------------------------------------------------
    def row_groups(self) -> list[np.ndarray]:
        """Global indices grouped by shard row group (the writer's rule: an episode of n frames
        is split into ceil(n / row_group_frames) equal row groups)."""
        from bevkit.data.writer import row_group_size
        groups = []
        for e in range(len(self.ep_id)):
            n = int(self.ep_frames[e])
            size = row_group_size(n, self.rg_frames)
            for a in range(0, n, size):
                groups.append(np.arange(a, min(n, a + size)) + int(self.ep_start[e]))
        return groups


class ConcatBevDataset(ConcatDataset):
    """Several datasets read as one (training on more than one collection): torch's
    ConcatDataset, plus the `row_groups` of every part at its offset, so
    `RowGroupShuffleSampler` mixes row groups of all parts. The parts must give the same
    fields (the caller builds them with the same arguments)."""

    def __init__(self, parts: list[BevDataset]):
        super().__init__(parts)
        self.parts = list(parts)

    def row_groups(self) -> list[np.ndarray]:
        offsets = [0] + [int(c) for c in self.cumulative_sizes[:-1]]
        return [g + off for part, off in zip(self.parts, offsets) for g in part.row_groups()]


def open_split(roots, split: str, episodes=None, **kw):
    """The ``split`` of one dataset folder, or of several as one `ConcatBevDataset`.
    ``episodes``: None, or per root the episode ids to keep (a list of the same length)."""
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    episodes = episodes if episodes is not None else [None] * len(roots)
    parts = [BevDataset(r, split, episodes=e, **kw) for r, e in zip(roots, episodes)]
    return parts[0] if len(parts) == 1 else ConcatBevDataset(parts)


class RowGroupShuffleSampler(Sampler):
    """Shuffles row groups, then the frames inside each: random order, cache-friendly reads.
    With ``window`` = W > 1 the shuffled groups are taken W at a time and the frames of those W
    groups are shuffled together, so consecutive samples (one batch) come from W places instead
    of a few seconds of one episode; give the dataset ``cache_row_groups >= W`` to read each
    group once. Call `set_epoch(k)` for a new order each epoch."""

    def __init__(self, dataset: BevDataset | ConcatBevDataset, shuffle: bool = True,
                 seed: int = 0, window: int = 1):
        self.groups = dataset.row_groups()
        self.shuffle = shuffle
        self.seed = int(seed)
        self.window = max(1, int(window))
        self.epoch = 0

    def set_epoch(self, epoch: int):
        self.epoch = int(epoch)

    def __len__(self):
        return int(sum(len(g) for g in self.groups))

    def __iter__(self):
        if not self.shuffle:
            for g in self.groups:
                yield from g.tolist()
            return
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.groups))
        if self.window == 1:
            for gi in order:
                yield from rng.permutation(self.groups[gi]).tolist()
            return
        for k in range(0, len(order), self.window):
            block = np.concatenate([self.groups[gi] for gi in order[k:k + self.window]])
            yield from rng.permutation(block).tolist()


__all__ = ["BevDataset", "ConcatBevDataset", "open_split", "RowGroupShuffleSampler", "pool_layers", "read_meta", "read_episodes",
           "open_shard", "FIELDS", "MASK_CLASSES", "POOL"]
