"""`bevkit collect`: the perturbed autopilot drives, three cameras and the privileged BEV are
recorded, episodes go into sharded Parquet (SPEC 9, 10). With ``--driver`` frozen agents drive
instead, with their perception in the loop, and the autopilot only labels (`bevkit.data.drivers`).

Reproducibility: episode i of a dataset with seed S is fully determined by (S, i): its town
(round-robin over the town list), its World seed (`SeedSequence([S, i])`), its split, its noise
flags and its noiser's stream, and the World's own weather stream (sampled at reset, drifting
during the episode). Episodes are handed to worker processes one at a time, so the same bytes
come out per episode whatever the number of workers; only which shard holds which episode
differs.

Split: episodes are taken in blocks of 10 consecutive indices; in each block round(10 x
val_share) positions (a permutation seeded by (S, block)) are validation. Deterministic,
independent of the dataset's size (growing a dataset never moves an episode), exactly 10 % for
whole blocks. ``val_share=1`` makes every episode validation: a held-out test collection that
the evaluators read and the trainers refuse (their train split is empty).

An episode runs `episode_s` seconds of simulated time in endless-route mode with training traffic
density, and ends early at a collision, a route deviation or being blocked (`end_on`); the frame
with the ending event is kept. `--hours H` asks for ceil(H x 3600 / episode_s) episodes.

Resume: when the output folder holds a dataset with the same config (all of `CollectConfig` but
`episodes`, plus the resolved simulator config), collection resumes: stray ``*.tmp`` files (the
shards open at a kill) are deleted, closed shards missing from meta.json (a kill between rename
and metadata) are adopted from their footers, and only missing episodes are collected. A
different config is refused. Each worker has one open shard, so a kill loses at most one open
shard per worker.

Backends: `process` (the default) runs `--workers` local processes that each record and write
their own shards; `ray` (`bevkit.distributed`) runs episodes as Ray tasks that only record, and
the driver writes them into shards in episode order, exactly as one process does (docs/scale.md).
A stop (an error, a dead worker, a full disk, Ctrl-C) drops the shards still open, so what is
left validates as an incomplete dataset and the same command resumes it.
"""

from __future__ import annotations

import errno
import json
import math
import os
import queue
import shutil
import signal
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bevkit import BevkitError, __version__
from bevkit.config import Config, get_config
from bevkit.data import schema as S
from bevkit.data.drivers import AUTOPILOT, driver_of, make_driver, resolve_drivers
from bevkit.data.noiser import EpisodeNoiser, NoiseConfig, episode_flags
from bevkit.data.writer import (FrameBuffer, ShardWriter, encode_jpeg, pack_bev,
                                read_shard_episodes, shard_entry, write_episodes_atomic,
                                write_json_atomic)

END_ON = ("collision_vehicle", "collision_pedestrian", "collision_static", "route_deviation",
          "blocked")
SPLIT_BLOCK = 10
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


@dataclass
class CollectConfig:
    """Everything that decides a dataset's content (serialised into meta.json)."""

    towns: list[str] = field(default_factory=lambda: [f"Town0{i}" for i in range(1, 7)])
    episodes: int = 12
    episode_s: float = 60.0
    seed: int = 0
    preset: str = "cpu"
    overrides: list[str] = field(default_factory=list)
    val_share: float = 0.1
    jpeg_quality: int = 92
    row_group_frames: int = 64
    shard_mb: float = 256.0
    end_on: list[str] = field(default_factory=lambda: list(END_ON))
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    # who drives (`bevkit.data.drivers`): the autopilot, or frozen agents in turn, seeing
    # `driver_obs` ("" = each agent's own pipeline) with the checkpoints in `driver_models`
    drivers: list[str] = field(default_factory=lambda: [AUTOPILOT])
    driver_obs: str = ""
    driver_models: dict = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.noise, dict):
            self.noise = NoiseConfig(**self.noise)
        if not self.towns:
            raise BevkitError("collect: give at least one town")
        if not self.drivers or any(not str(d).strip() for d in self.drivers):
            raise BevkitError("collect: --driver needs at least one name (autopilot or a "
                              "trained agent, e.g. --driver roach-cpu-s0,roach-cpu-s1)")
        if self.driver_obs and set(self.drivers) == {AUTOPILOT}:
            raise BevkitError("collect: --driver-obs is the pipeline an agent driver sees; "
                              "the autopilot reads the simulator (name agents with --driver)")
        if self.episodes < 0:
            raise BevkitError("collect: --episodes must be >= 0")
        if self.episode_s <= 0:
            raise BevkitError("collect: --seconds (episode length) must be positive")
        if not 90 <= self.jpeg_quality <= 95:
            raise BevkitError("collect: JPEG quality must be 90-95 (SPEC 10)")
        if not 32 <= self.row_group_frames <= 128:
            raise BevkitError("collect: row groups must hold 32-128 frames (SPEC 10)")
        if not 0.0 <= self.val_share <= 1.0:
            raise BevkitError(f"collect: val share must be in [0, 1] (1: an evaluation-only "
                              f"collection), not {self.val_share}")
        if not self.shard_mb > 0:
            raise BevkitError(f"collect: --shard-mb must be positive, got {self.shard_mb}")
        for s in (self.noise.lateral_share, self.noise.longitudinal_share):
            if not 0.0 <= s <= 1.0:
                raise BevkitError("collect: noise shares must be in [0, 1]")

    def sim_config(self) -> Config:
        return get_config(self.preset, self.overrides)

    def identity(self) -> dict:
        """What must match to resume (the target episode count may change)."""
        d = asdict(self)
        d.pop("episodes")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CollectConfig":
        return cls(**d)


@dataclass
class EpisodeSpec:
    index: int
    town: str
    seed: int
    split: str
    noise_lateral: bool
    noise_longitudinal: bool
    driver: str = AUTOPILOT


def split_of(seed: int, index: int, val_share: float) -> str:
    k = int(round(val_share * SPLIT_BLOCK))
    if k <= 0:
        return "train"
    block, pos = divmod(int(index), SPLIT_BLOCK)
    val = np.random.default_rng([int(seed), block, 202]).permutation(SPLIT_BLOCK)[:k]
    return "val" if pos in val else "train"


def episode_spec(c: CollectConfig, index: int) -> EpisodeSpec:
    seed = int(np.random.SeedSequence([int(c.seed), int(index)]).generate_state(1)[0])
    lat, lon = episode_flags(c.seed, index, c.noise)
    return EpisodeSpec(int(index), c.towns[index % len(c.towns)], seed,
                       split_of(c.seed, index, c.val_share), lat, lon,
                       driver_of(c.drivers, c.towns, index))


# ---------------------------------------------------------------------------------------------
# one episode

class EpisodeRecorder:
    """Per-process caches (BEV renderers per town, drivers) and the frame loop."""

    def __init__(self, c: CollectConfig):
        self.c = c
        self.cfg = c.sim_config()
        self._bev = {}
        self._drivers = {}

    def _driver(self, name: str):
        if name not in self._drivers:
            self._drivers[name] = make_driver(name, self.c.driver_obs,
                                              self.c.driver_models.get(name, {}), self.cfg)
        return self._drivers[name]

    def _bev_renderer(self, town):
        from bevkit.geometry import BevGrid
        from bevkit.render.bev import BevRenderer
        if town.name not in self._bev:
            self._bev[town.name] = BevRenderer(town, BevGrid(S.BEV_SHAPE[1], S.BEV_PX_PER_M),
                                               self.cfg.sim.light_range_m)
        return self._bev[town.name]

    def record(self, spec: EpisodeSpec, progress=None):
        """-> (pyarrow Table of the frames, episode row without shard fields)."""
        from bevkit.data.autopilot import INFRACTIONS, Autopilot
        from bevkit.render.scene import CameraRenderer
        c, cfg = self.c, self.cfg
        driver = self._driver(spec.driver)
        world = driver.start(spec.town, spec.seed, cfg)
        cams = CameraRenderer(world.town, seed=spec.seed)   # fresh: no weather-map history
        bev = self._bev_renderer(world.town)
        pilot = Autopilot(cfg)
        noiser = EpisodeNoiser(c.noise, np.random.default_rng([int(c.seed), spec.index, 303]),
                               spec.noise_lateral, spec.noise_longitudinal)
        n_frames = int(round(c.episode_s / cfg.sim.dt))
        end_on = set(c.end_on)
        buf = FrameBuffer()
        weather_start = world.weather.to_dict()
        events: list[dict] = []
        outcome, infractions, noisy = "ok", 0, 0
        ending = False
        for k in range(n_frames):
            snap = world.snapshot()
            layers = bev.layers(snap)
            imgs = cams.render(snap, world.weather)
            clean = pilot(world)           # the label, whoever drives
            ex, pert = noiser(driver.control(world, clean), float(world.ego.speed),
                              float(world.t))
            ex = ex.clipped()
            noisy += bool(pert.any)
            buf.append(self._row(spec, k, world, snap, layers, imgs, clean, ex, pert, events))
            if progress is not None and (k + 1) % 50 == 0:
                progress(50)
            if ending:
                break
            events = world.step(ex)
            infractions += sum(e["type"] in INFRACTIONS for e in events)
            hit = [e["type"] for e in events if e["type"] in end_on]
            if hit:
                outcome, ending = hit[0], True
        if progress is not None and len(buf) % 50:
            progress(len(buf) % 50)
        n = len(buf)
        record = {
            "episode_id": spec.index, "town": spec.town, "split": spec.split, "seed": spec.seed,
            "frames": n, "duration_s": float(n * cfg.sim.dt),
            "vehicles": int(len(world.traffic.xy)), "pedestrians": int(len(world.peds.xy)),
            "weather_start": json.dumps(weather_start, sort_keys=True),
            "weather_end": json.dumps(world.weather.to_dict(), sort_keys=True),
            "noise_lateral": spec.noise_lateral, "noise_longitudinal": spec.noise_longitudinal,
            "noisy_frames": int(noisy), "outcome": outcome, "infractions": int(infractions),
            "route_completed_m": float(world.route_completed_m)}
        return buf.to_table(), record

    def _row(self, spec, k, world, snap, layers, imgs, clean, ex, pert, events) -> dict:
        c = self.c
        ego = world.ego
        r = world.reading
        v = float(ego.speed)
        beta = math.atan(0.5 * math.tan(float(getattr(ego, "steering_angle", 0.0))))
        local, gnss, rel = world.next_targets(S.N_TARGETS)
        w = world.weather.to_dict()
        row = {
            "episode_id": spec.index, "frame": k, "t": float(world.t),
            "bev_layers": pack_bev(layers),
            "ego_x": float(ego.position[0]), "ego_y": float(ego.position[1]),
            "ego_yaw": float(ego.heading), "speed": v,
            "vel_x": v * math.cos(beta), "vel_y": v * math.sin(beta),
            "expert_steer": clean.steer, "expert_throttle": clean.throttle,
            "expert_brake": clean.brake,
            "steer": ex.steer, "throttle": ex.throttle, "brake": ex.brake,
            "gear": int(ego.gear),
            "gnss_lat": float(r["gnss"][0]), "gnss_lon": float(r["gnss"][1]),
            "gnss_alt": float(r["gnss"][2]), "compass": float(r["compass"]),
            "accel_x": float(r["accel"][0]), "accel_y": float(r["accel"][1]),
            "accel_z": float(r["accel"][2]),
            "gyro_x": float(r["gyro"][0]), "gyro_y": float(r["gyro"][1]),
            "gyro_z": float(r["gyro"][2]),
            "target_gnss": np.asarray(gnss, np.float64).reshape(-1),
            "target_ego": np.asarray(rel, np.float32).reshape(-1),
            "target_local": np.asarray(local, np.float64).reshape(-1),
            "red_light": bool(snap.affected_by_red),
            "route_completed_m": float(world.route_completed_m),
            "route_distance_m": float(world.distance_to_route()),
            "weather_name": str(w.get("name", "custom")),
            "noisy": bool(pert.any), "noise_lat_on": bool(pert.lateral_on),
            "noise_lon_on": bool(pert.longitudinal_on), "noise_steer": float(pert.steer),
            "noise_long": float(pert.long),
            "events": json.dumps(events, sort_keys=True, default=_json_default),
        }
        for name in S.CAMERA_COLUMNS:
            row[name] = encode_jpeg(imgs[name], c.jpeg_quality)
        for kf in S.WEATHER_FIELDS:
            row[f"weather_{kf}"] = float(w[kf])
        return row


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


# ---------------------------------------------------------------------------------------------
# workers

def _die_with_parent():
    """Linux: SIGKILL this worker when its parent dies (a killed collection leaves no orphans)."""
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except Exception:
        pass


class _Work:
    """The loop a worker runs: take episode indices, record, write, report. The Ray backend's
    driver uses only `write` and `close` (its tasks record)."""

    def __init__(self, c: CollectConfig, root: Path, send, alloc_shard, parent_pid=None):
        self.c, self.root, self.send, self.alloc = c, Path(root), send, alloc_shard
        self.parent_pid = parent_pid
        self._rec: EpisodeRecorder | None = None
        self.writer: ShardWriter | None = None

    def _alive(self) -> bool:
        return self.parent_pid is None or os.getppid() == self.parent_pid

    def episode(self, index: int):
        if self._rec is None:
            self._rec = EpisodeRecorder(self.c)
        spec = episode_spec(self.c, index)
        table, record = self._rec.record(spec, progress=lambda n: self.send(("frames", n)))
        self.write(index, table, record)

    def write(self, index: int, table, record: dict):
        """Append an episode to the open shard; the shard closes at --shard-mb."""
        if self.writer is None:
            self.writer = ShardWriter(self.root, self.alloc(), self.c.row_group_frames)
        self.writer.write_episode(table, record)
        self.send(("episode", index))
        if self.writer.nbytes >= self.c.shard_mb * 1e6:
            self.close()

    def close(self):
        if self.writer is not None:
            entry = self.writer.close()
            if entry is not None:
                self.send(("shard", entry, self.writer.episodes))
            self.writer = None


def _worker_main(c_dict, root, tasks, results, counter, parent_pid):
    _die_with_parent()
    import cv2
    cv2.setNumThreads(1)
    c = CollectConfig.from_dict(c_dict)

    def alloc():
        with counter.get_lock():
            k = counter.value
            counter.value += 1
        return k

    work = _Work(c, root, results.put, alloc, parent_pid)
    try:
        while True:
            try:
                i = tasks.get(timeout=1.0)
            except queue.Empty:
                if not work._alive():
                    return
                continue
            if i is None:
                break
            if not work._alive():
                return
            work.episode(int(i))
        work.close()
        results.put(("done",))
    except BaseException as e:
        if work.writer is not None:
            work.writer.abort()   # first: on a full disk this frees the space it held
        if isinstance(e, OSError) and e.errno in DISK_FULL:
            results.put(("disk_full", e.errno, e.strerror or str(e)))
        else:
            results.put(("error", traceback.format_exc()))


# ---------------------------------------------------------------------------------------------
# the dataset folder

class DatasetState:
    """meta.json + episodes.parquet of a dataset being collected (main process only)."""

    def __init__(self, root: Path, c: CollectConfig):
        self.root = Path(root)
        self.c = c
        self.cfg = c.sim_config()
        self.shards: list[dict] = []
        self.episodes: dict[int, dict] = {}
        self.created = time.strftime("%Y-%m-%dT%H:%M:%S")

    def add_shard(self, entry: dict, episodes: list[dict]):
        self.shards.append(entry)
        for e in episodes:
            self.episodes[int(e["episode_id"])] = e

    def frames(self) -> int:
        return sum(int(e["frames"]) for e in self.episodes.values())

    def meta(self) -> dict:
        from bevkit.render.camera import default_rig
        eps = self.episodes.values()
        per_split = {s: {"episodes": sum(e["split"] == s for e in eps),
                         "frames": sum(int(e["frames"]) for e in eps if e["split"] == s)}
                     for s in ("train", "val")}
        done = len(self.episodes)
        return {
            "format": S.FORMAT_NAME, "schema_version": S.SCHEMA_VERSION,
            "bevkit_version": __version__, "created": self.created,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "preset": self.c.preset, "collect": asdict(self.c), "config": self.cfg.to_dict(),
            "dt": self.cfg.sim.dt, "towns": list(self.c.towns),
            "cameras": {"names": list(S.CAMERA_COLUMNS), "width": S.CAMERA_SHAPE[1],
                        "height": S.CAMERA_SHAPE[0], "encoding": "JPEG",
                        "jpeg_quality": self.c.jpeg_quality,
                        "calibration": default_rig().to_dict()},
            "bev": S.bev_meta(),
            "split": {"val_share": self.c.val_share, "block": SPLIT_BLOCK,
                      "rule": "per block of 10 consecutive episode ids, round(10 x val_share) "
                              "positions from a permutation seeded by (seed, block) are val",
                      "train": sorted(i for i, e in self.episodes.items() if e["split"] == "train"),
                      "val": sorted(i for i, e in self.episodes.items() if e["split"] == "val")},
            "counts": {"target_episodes": self.c.episodes, "episodes": done,
                       "frames": self.frames(), "complete": done >= self.c.episodes
                       and all(i in self.episodes for i in range(self.c.episodes)),
                       "per_split": per_split},
            "shards": sorted(self.shards, key=lambda s: s["path"]),
            "columns": [{"name": n, "type": str(t), "unit": u} for n, t, u, _ in S.FRAME_COLUMNS],
        }

    def save(self):
        self.root.mkdir(parents=True, exist_ok=True)
        write_episodes_atomic(self.root / S.EPISODES_FILE, list(self.episodes.values()))
        write_json_atomic(self.root / S.META_FILE, self.meta())


def _plain(x):
    return json.loads(json.dumps(x))


def _diff(a, b, prefix="") -> list[str]:
    out = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    if a != b:
        out.append(f"{prefix.rstrip('.')}: {a!r} -> {b!r}")
    return out


def open_dataset_for_collect(root: Path, c: CollectConfig, resume_required: bool = False,
                             log=print) -> DatasetState:
    """Start or resume: check the config, tidy the folder, adopt orphan shards."""
    root = Path(root)
    st = DatasetState(root, c)
    meta_path = root / S.META_FILE
    if not meta_path.exists():
        if resume_required:
            raise BevkitError(f"--resume: '{root}' holds no dataset (no {S.META_FILE}); "
                              "drop --resume to start a new one")
        if root.exists() and any(root.iterdir()):
            raise BevkitError(f"'{root}' exists and is not a bevkit dataset (no {S.META_FILE}); "
                              "choose an empty or new --out folder")
        root.mkdir(parents=True, exist_ok=True)
        st.save()
        return st
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise BevkitError(f"{meta_path}: unreadable ({e}); move the folder away and "
                          "re-collect") from None
    S.check_version(meta.get("schema_version"), str(meta_path))
    old = CollectConfig.from_dict(meta["collect"])
    diffs = _diff(_plain(old.identity()), _plain(c.identity()), "") + _diff(
        _plain(meta.get("config")), _plain(st.cfg.to_dict()), "config.")
    if diffs:
        raise BevkitError(
            f"'{root}' was collected with a different config, refusing to mix: "
            + "; ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else "")
            + ". Use the same options to resume, or another --out")
    st.created = meta.get("created", st.created)
    listed = {s["path"]: s for s in meta.get("shards", [])}
    seen: set[int] = set()
    data = root / S.DATA_DIR
    for tmp in sorted(data.rglob("*.tmp")) if data.exists() else []:
        log(f"resume: removing the interrupted shard {tmp.relative_to(root)}")
        tmp.unlink()
    for rel, entry in sorted(listed.items()):
        p = root / rel
        if not p.exists():
            log(f"resume: listed shard {rel} is missing; its episodes are collected again")
            continue
        try:
            eps = read_shard_episodes(p)
        except Exception as e:  # noqa: BLE001
            raise BevkitError(f"{p}: unreadable footer ({e}); run bevkit dataset validate") \
                from None
        st.add_shard(entry, eps)
        seen.update(int(e["episode_id"]) for e in eps)
    for p in sorted(data.rglob("*.parquet")) if data.exists() else []:
        rel = p.relative_to(root).as_posix()
        if rel in listed:
            continue
        try:
            eps = read_shard_episodes(p)
        except Exception:  # noqa: BLE001
            log(f"resume: removing unreadable unlisted shard {rel}")
            p.unlink()
            continue
        ids = {int(e["episode_id"]) for e in eps}
        if ids & seen:
            log(f"resume: removing {rel}: its episodes are already in other shards")
            p.unlink()
            continue
        log(f"resume: adopting closed shard {rel} ({len(ids)} episodes)")
        st.add_shard(shard_entry(root, rel, sum(int(e["row_count"]) for e in eps), eps), eps)
        seen |= ids
    st.save()
    return st


def next_shard_number(root: Path) -> int:
    data = Path(root) / S.DATA_DIR
    nums = [S.shard_number(p.relative_to(root).as_posix()) for p in data.rglob("*.parquet")] \
        if data.exists() else []
    return max(nums, default=-1) + 1


# ---------------------------------------------------------------------------------------------
# the collector

def collect(root: Path, c: CollectConfig, workers: int = 1, resume_required: bool = False,
            progress: bool = True, log=None, backend: str = "process",
            address: str | None = None) -> dict:
    """Collect (or resume) the dataset at `root`; returns its meta.json content.

    `backend` "process" runs `workers` local processes; "ray" runs the episodes as Ray tasks on
    the cluster at `address` (or a local one of `workers` CPUs)."""
    from tqdm import tqdm

    from bevkit.distributed import check_backend
    log = log or (lambda s: print(s, file=sys.stderr))
    check_backend(backend, address)
    if workers < 1:
        raise BevkitError("--workers must be >= 1")
    root = Path(root)
    st = open_dataset_for_collect(root, c, resume_required, log)
    todo = [i for i in range(c.episodes) if i not in st.episodes]
    n_ep = int(round(c.episode_s / st.cfg.sim.dt))
    done_frames = st.frames()
    total = done_frames + len(todo) * n_ep
    if not todo:
        log(f"{root}: all {c.episodes} episodes are there; nothing to collect")
        return st.meta()
    where = (f"on the Ray cluster at {address}" if address else
             f"on a local Ray cluster of {workers} CPU(s)") if backend == "ray" \
        else f"with {workers} worker(s)"
    log(f"{root}: collecting {len(todo)} episodes ({len(st.episodes)} already there) {where}")
    bar = tqdm(total=total, initial=done_frames, unit="frame", disable=not progress,
               desc="collect", dynamic_ncols=True, smoothing=0.1)
    frames = done_frames
    dt = st.cfg.sim.dt

    def handle(msg):
        nonlocal frames
        kind = msg[0]
        if kind == "frames":
            frames += msg[1]
            bar.update(msg[1])
            bar.set_postfix_str(f"{frames * dt / 3600:.3f} h", refresh=False)
        elif kind == "shard":
            st.add_shard(msg[1], msg[2])
            st.save()
        elif kind == "disk_full":
            raise OSError(msg[1], msg[2])
        elif kind == "error":
            raise RuntimeError("a collection worker failed:\n" + msg[1])

    first = next_shard_number(root)
    stopped = True
    try:
        if backend == "ray":
            _collect_ray(root, c, workers, todo, first, handle, address)
        elif workers == 1:
            _collect_serial(root, c, todo, first, handle)
        else:
            _collect_parallel(root, c, workers, todo, first, handle)
        stopped = False
    except OSError as e:
        if e.errno not in DISK_FULL:
            raise
        free = shutil.disk_usage(root).free / 1e6
        raise BevkitError(
            f"{root}: the disk is full ({e.strerror or e}; {free:.0f} MB free now); collection "
            f"stopped with {len(st.episodes)} of {c.episodes} episodes in closed shards, which "
            "are kept: free some space and run the same command again to finish") from None
    finally:
        bar.close()
        if stopped:
            _drop_open_shards(root)
    meta = st.meta()
    log(f"{root}: {meta['counts']['episodes']} episodes, {meta['counts']['frames']} frames "
        f"({meta['counts']['frames'] * dt / 3600:.3f} h), {len(meta['shards'])} shard(s)")
    return meta


def _drop_open_shards(root: Path):
    """After a stop, delete the shards still open (`*.tmp`; their episodes are collected again
    on resume), so that what is left validates. Only this collector writes in `root`."""
    data = Path(root) / S.DATA_DIR
    for tmp in data.rglob("*.parquet.tmp") if data.exists() else []:
        tmp.unlink(missing_ok=True)


def _shard_counter(first: int):
    counter = [first]

    def alloc():
        counter[0] += 1
        return counter[0] - 1
    return alloc


def _collect_serial(root, c, todo, first, handle):
    import cv2
    cv2.setNumThreads(1)
    work = _Work(c, root, handle, _shard_counter(first))
    try:
        for i in todo:
            work.episode(i)
        work.close()
    except BaseException:
        if work.writer is not None:
            work.writer.abort()   # an interrupted shard: drop it (resume redoes it)
        raise


def _exit_reason(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _collect_parallel(root, c, workers, todo, first, handle):
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    tasks, results = ctx.Queue(), ctx.Queue()
    counter = ctx.Value("q", first)
    for i in todo:
        tasks.put(i)
    n = min(workers, len(todo))
    for _ in range(n):
        tasks.put(None)
    procs = [ctx.Process(target=_worker_main, daemon=True,
                         args=(asdict(c), str(root), tasks, results, counter, os.getpid()))
             for _ in range(n)]
    for p in procs:
        p.start()
    finished = 0
    try:
        while finished < n:
            # a worker that died (killed, out of memory) stops the collection at once: its
            # open shard is lost and its episode would never be reported
            dead = [p for p in procs if p.exitcode not in (0, None)]
            if dead:
                raise BevkitError(
                    f"a collection worker died ({_exit_reason(dead[0].exitcode)}); the closed "
                    "shards are kept: run the same command again to finish")
            try:
                msg = results.get(timeout=1.0)
            except queue.Empty:
                continue
            if msg[0] == "done":
                finished += 1
            else:
                handle(msg)
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
        # episode indices nobody will take: without this, exiting waits forever for the
        # queue's feeder thread to push them into a pipe no one reads
        tasks.cancel_join_thread()
        # a shard another worker closed just before the stop is still listed
        while True:
            try:
                msg = results.get(timeout=0.1)
            except (queue.Empty, OSError, ValueError):
                break
            if msg[0] == "shard":
                try:
                    handle(msg)
                except OSError:
                    break     # a full disk: resume adopts the shard from its footer


# the Ray backend: tasks record, the driver writes

_RECORDERS: dict[str, EpisodeRecorder] = {}


def _record_task(c_dict: dict, index: int):
    """A Ray task: episode `index` -> (Arrow table, episode row). The recorder and its BEV
    renderers per town stay in the worker process from one task to the next."""
    import cv2
    cv2.setNumThreads(1)
    key = json.dumps(c_dict, sort_keys=True)
    if key not in _RECORDERS:
        _RECORDERS.clear()
        _RECORDERS[key] = EpisodeRecorder(CollectConfig.from_dict(c_dict))
    rec = _RECORDERS[key]
    return rec.record(episode_spec(rec.c, index))


def _collect_ray(root, c, workers, todo, first, handle, address):
    """Episodes stream back as they finish (`ray.wait`) and are written in episode order by
    this process alone, through the same `_Work.write` as --workers 1: the dataset is
    byte-identical to a one-process collection whatever the cluster, a re-run task (its worker
    died) cannot write twice, and the workers need no shared file system."""
    from bevkit.distributed import cancel, cluster_cpus, ray_cluster, remote, result
    with ray_cluster(address, workers) as ray:
        task = remote(ray, _record_task)
        c_dict = asdict(c)
        # enough in flight to keep every CPU busy while the driver waits for the next episode
        # in order; finished episodes wait in Ray's object store, not in this process
        window = 2 * cluster_cpus(ray)
        work = _Work(c, root, handle, _shard_counter(first))
        running: dict = {}                 # ObjectRef -> episode index
        finished: dict[int, object] = {}   # episode index -> ObjectRef, not yet written
        submitted = 0
        try:
            for i in todo:
                while i not in finished:
                    while submitted < len(todo) and len(running) + len(finished) < window:
                        running[task.remote(c_dict, todo[submitted])] = todo[submitted]
                        submitted += 1
                    done, _ = ray.wait(list(running), num_returns=1)
                    for ref in done:
                        finished[running.pop(ref)] = ref
                table, record = result(ray, finished.pop(i), f"episode {i}",
                                       "; the closed shards are kept: run the same command "
                                       "again to finish")
                handle(("frames", int(record["frames"])))
                work.write(i, table, record)
            work.close()
        except BaseException:
            cancel(ray, list(running))
            if work.writer is not None:
                work.writer.abort()
            raise


def episodes_for_hours(hours: float, episode_s: float) -> int:
    if hours <= 0:
        raise BevkitError("--hours must be positive")
    return int(math.ceil(hours * 3600.0 / episode_s - 1e-9))


def cli_collect(args) -> int:
    """Handler of `bevkit collect` (arguments defined in bevkit/cli.py)."""
    from bevkit.sim.layouts import parse_towns
    root = Path(args.out)
    existing = None
    if (root / S.META_FILE).exists():
        try:
            existing = json.loads((root / S.META_FILE).read_text())
        except ValueError:
            existing = None
    if args.episodes is None and args.hours is None:
        if existing is None:
            raise BevkitError("give --episodes N or --hours H")
        n = int(existing["collect"]["episodes"])
    elif args.episodes is not None:
        n = int(args.episodes)
    else:
        n = episodes_for_hours(float(args.hours), float(args.seconds))
    noise = NoiseConfig(lateral_share=args.noise_lateral, longitudinal_share=args.noise_longitudinal)
    drivers = [d.strip() for d in str(getattr(args, "driver", AUTOPILOT)).split(",")]
    driver_obs = str(getattr(args, "driver_obs", "") or "")
    c = CollectConfig(towns=parse_towns(args.towns), episodes=n, episode_s=float(args.seconds),
                      seed=int(args.seed), preset=args.preset, overrides=list(args.overrides),
                      val_share=float(args.val_share), jpeg_quality=int(args.jpeg_quality),
                      shard_mb=float(args.shard_mb), noise=noise, drivers=drivers,
                      driver_obs=driver_obs)
    # agents, their pipeline and its checkpoints are checked here, before any episode
    c.driver_models = resolve_drivers(c.drivers, c.driver_obs, getattr(args, "models", None),
                                      c.sim_config())
    meta = collect(root, c, workers=int(args.workers), resume_required=bool(args.resume),
                   progress=not args.quiet, backend=getattr(args, "backend", "process"),
                   address=getattr(args, "address", None))
    print(json.dumps({"out": str(root), **meta["counts"], "shards": len(meta["shards"])}))
    return 0


__all__ = ["CollectConfig", "EpisodeSpec", "EpisodeRecorder", "episode_spec", "split_of",
           "collect", "cli_collect", "episodes_for_hours", "open_dataset_for_collect"]
