"""The dataset's on-disk schema (SPEC 10): the one source of truth for column names, types, units
and the schema version. `datasets/README.md` documents the same table for people.

A dataset is a folder::

    meta.json                      schema version, config, calibration, BEV geometry, shards, counts
    episodes.parquet               one row per episode
    data/chunk-XXX/file-YYY.parquet   shards of many episodes (one row per frame)

Shard `k` lives at ``data/chunk-{k // 1000:03d}/file-{k % 1000:03d}.parquet`` (at most 1000 files per
folder). Each shard carries its schema version and its episodes' rows (JSON) in the Parquet
footer's key-value metadata, so a shard renamed but not yet listed in meta.json (a kill between the
two) can be adopted on resume.
"""

from __future__ import annotations

import pyarrow as pa

from bevkit import BevkitError
from bevkit.render.bev import BEV_LAYERS
from bevkit.render.camera import CAMERA_NAMES

SCHEMA_VERSION = 1
SUPPORTED_VERSIONS = (1,)
FORMAT_NAME = "bevkit-dataset"

BEV_SHAPE = (len(BEV_LAYERS), 192, 192)     # recorded at paper resolution, always
BEV_PX_PER_M = 5.0
BEV_PACKED_BYTES = BEV_SHAPE[0] * BEV_SHAPE[1] * BEV_SHAPE[2] // 8
CAMERA_SHAPE = (160, 320, 3)                 # H, W, C of every recorded camera (BGR in memory)
N_TARGETS = 5

WEATHER_FIELDS = ("sun_altitude_angle", "sun_azimuth_angle", "cloudiness", "precipitation",
                  "precipitation_deposits", "wetness", "fog_density", "fog_distance",
                  "wind_intensity")

META_FILE = "meta.json"
EPISODES_FILE = "episodes.parquet"
DATA_DIR = "data"
FILES_PER_CHUNK = 1000
KV_SCHEMA_VERSION = b"bevkit.schema_version"
KV_EPISODES = b"bevkit.episodes"

f32, f64 = pa.float32(), pa.float64()

# (name, type, unit, description). Order is the column order of every shard.
FRAME_COLUMNS: list[tuple[str, pa.DataType, str, str]] = [
    ("episode_id", pa.int32(), "", "episode index in the dataset (0..N-1), see episodes.parquet"),
    ("frame", pa.int32(), "", "frame index in the episode, 0.. (10 Hz)"),
    ("t", f32, "s", "simulated time since the episode's start"),
    ("cam_left", pa.binary(), "JPEG", "left camera (+60 deg yaw), 320x160 JPEG"),
    ("cam_front", pa.binary(), "JPEG", "front camera, 320x160 JPEG"),
    ("cam_right", pa.binary(), "JPEG", "right camera (-60 deg yaw), 320x160 JPEG"),
    ("bev_layers", pa.binary(), "bits",
     "np.packbits of bool (9, 192, 192) C-order, layers in meta.json bev.layers order"),
    ("ego_x", f64, "m", "ego reference point (footprint centre), town frame x (east)"),
    ("ego_y", f64, "m", "ego reference point, town frame y (north)"),
    ("ego_yaw", f32, "rad", "ego heading, counter-clockwise from +x (east)"),
    ("speed", f32, "m/s", "ego speed"),
    ("vel_x", f32, "m/s", "ego velocity, ego frame x (forward)"),
    ("vel_y", f32, "m/s", "ego velocity, ego frame y (left)"),
    ("expert_steer", f32, "[-1,1]", "autopilot's clean steer (the label; + steers right)"),
    ("expert_throttle", f32, "[0,1]", "autopilot's clean throttle (the label)"),
    ("expert_brake", f32, "[0,1]", "autopilot's clean brake (the label)"),
    ("steer", f32, "[-1,1]", "executed steer (with perturbation; drove the car)"),
    ("throttle", f32, "[0,1]", "executed throttle"),
    ("brake", f32, "[0,1]", "executed brake"),
    ("gear", pa.int8(), "", "gear (1 forward; no reverse)"),
    ("gnss_lat", f64, "deg", "GNSS latitude (with sensor noise)"),
    ("gnss_lon", f64, "deg", "GNSS longitude"),
    ("gnss_alt", f64, "m", "GNSS altitude"),
    ("compass", f32, "rad", "compass: from north, clockwise (CARLA)"),
    ("accel_x", f32, "m/s^2", "IMU accelerometer, ego frame x"),
    ("accel_y", f32, "m/s^2", "IMU accelerometer, ego frame y"),
    ("accel_z", f32, "m/s^2", "IMU accelerometer, ego frame z (9.81 at rest)"),
    ("gyro_x", f32, "rad/s", "IMU gyroscope, ego frame x"),
    ("gyro_y", f32, "rad/s", "IMU gyroscope, ego frame y"),
    ("gyro_z", f32, "rad/s", "IMU gyroscope, ego frame z (yaw rate, counter-clockwise)"),
    ("target_gnss", pa.list_(f64, N_TARGETS * 3), "deg, deg, m",
     "next 5 route targets as (lat, lon, alt) x 5, flattened"),
    ("target_ego", pa.list_(f32, N_TARGETS * 2), "m",
     "next 5 route targets in the ego frame (x fwd, y left) from GNSS + compass, (x, y) x 5"),
    ("target_local", pa.list_(f64, N_TARGETS * 2), "m",
     "next 5 route targets, town frame (privileged), (x, y) x 5"),
    ("red_light", pa.bool_(), "", "ego affected by a red light (SPEC 4; the classifier label)"),
    ("route_completed_m", f32, "m", "metres along the route to the last passed point"),
    ("route_distance_m", f32, "m", "distance of the ego to the dense route"),
    ("weather_name", pa.string(), "", "weather preset the episode started from"),
] + [(f"weather_{k}", f32, "deg" if k.startswith("sun_") else ("m" if k == "fog_distance"
                                                                  else "0-100"),
      f"weather parameter {k} (CARLA names)") for k in WEATHER_FIELDS] + [
    ("noisy", pa.bool_(), "", "a perturbation is on (the executed action differs from the "
                              "expert's; with an agent driver it differs anyway)"),
    ("noise_lat_on", pa.bool_(), "", "lateral (spike) perturbation active on this frame"),
    ("noise_lon_on", pa.bool_(), "", "longitudinal (throttle) perturbation active on this frame"),
    ("noise_steer", f32, "[-1,1]", "steer added by the lateral perturbation (after speed scaling)"),
    ("noise_long", f32, "[-1,1]",
     "longitudinal perturbation: > 0 added to throttle, < 0 its magnitude added to brake"),
    ("events", pa.string(), "JSON",
     "infraction/events detected at this frame's time, a JSON list of objects ('[]' if none)"),
]

CAMERA_COLUMNS = tuple(CAMERA_NAMES)
BINARY_COLUMNS = CAMERA_COLUMNS + ("bev_layers",)
COLUMN_NAMES = tuple(c[0] for c in FRAME_COLUMNS)
COLUMN_UNITS = {c[0]: c[2] for c in FRAME_COLUMNS}


def frame_schema() -> pa.Schema:
    fields = [pa.field(n, t, nullable=False, metadata={"unit": u, "doc": d})
              for n, t, u, d in FRAME_COLUMNS]
    return pa.schema(fields, metadata={KV_SCHEMA_VERSION: str(SCHEMA_VERSION).encode()})


EPISODE_COLUMNS: list[tuple[str, pa.DataType, str]] = [
    ("episode_id", pa.int32(), "episode index 0..N-1"),
    ("town", pa.string(), "Town01..Town06"),
    ("split", pa.string(), "'train' or 'val'"),
    ("seed", pa.int64(), "the World's seed for this episode (derived from the dataset seed)"),
    ("frames", pa.int32(), "number of frames (rows)"),
    ("duration_s", pa.float32(), "frames x dt"),
    ("vehicles", pa.int32(), "NPC vehicles"),
    ("pedestrians", pa.int32(), "pedestrians"),
    ("weather_start", pa.string(), "Weather.to_dict() at frame 0, JSON"),
    ("weather_end", pa.string(), "Weather.to_dict() at the last frame, JSON"),
    ("noise_lateral", pa.bool_(), "lateral perturbations switched on for this episode"),
    ("noise_longitudinal", pa.bool_(), "longitudinal perturbations switched on"),
    ("noisy_frames", pa.int32(), "frames with a perturbation active"),
    ("shard", pa.string(), "shard path relative to the dataset folder"),
    ("row_start", pa.int64(), "first row of the episode in its shard"),
    ("row_count", pa.int32(), "rows of the episode in its shard (= frames)"),
    ("outcome", pa.string(), "'ok' (time limit reached) or the event that ended the episode"),
    ("infractions", pa.int32(), "infraction events in the episode"),
    ("route_completed_m", pa.float32(), "metres of route completed"),
]
EPISODE_NAMES = tuple(c[0] for c in EPISODE_COLUMNS)


def episode_schema() -> pa.Schema:
    return pa.schema([pa.field(n, t, nullable=False, metadata={"doc": d})
                      for n, t, d in EPISODE_COLUMNS],
                     metadata={KV_SCHEMA_VERSION: str(SCHEMA_VERSION).encode()})


def shard_path(k: int) -> str:
    """Relative path of shard number k."""
    return f"{DATA_DIR}/chunk-{k // FILES_PER_CHUNK:03d}/file-{k % FILES_PER_CHUNK:03d}.parquet"


def shard_number(rel: str) -> int:
    parts = rel.replace("\\", "/").split("/")
    return int(parts[-2].split("-")[1]) * FILES_PER_CHUNK + int(parts[-1].split("-")[1].split(".")[0])


def check_version(version, where: str) -> None:
    """Refuse a schema version this bevkit cannot read, with a clear message."""
    if version not in SUPPORTED_VERSIONS:
        raise BevkitError(
            f"{where}: dataset schema version {version!r} is not supported by this bevkit "
            f"(it reads version(s) {', '.join(map(str, SUPPORTED_VERSIONS))}); "
            "use the bevkit release that wrote it, or re-collect the dataset")


def schema_mismatch(actual: pa.Schema) -> str | None:
    """None if `actual` has the frame schema's names and types, else what differs."""
    want = frame_schema()
    names = actual.names
    if tuple(names) != COLUMN_NAMES:
        missing = [n for n in COLUMN_NAMES if n not in names]
        extra = [n for n in names if n not in COLUMN_NAMES]
        return f"columns differ (missing {missing}, unexpected {extra})" if (missing or extra) \
            else "columns are out of order"
    for f in want:
        a = actual.field(f.name)
        if not a.type.equals(f.type):
            return f"column {f.name} has type {a.type}, expected {f.type}"
    return None


def check_shard_schema(actual: pa.Schema, where: str) -> None:
    """Refuse a shard this bevkit cannot read: another schema version, or not a bevkit shard."""
    raw = (actual.metadata or {}).get(KV_SCHEMA_VERSION)
    if raw is None:
        problem = "no bevkit schema version in its footer"
    else:
        try:
            version = int(raw)
        except ValueError:
            version = raw.decode(errors="replace")
        check_version(version, where)
        problem = schema_mismatch(actual)
    if problem:
        raise BevkitError(f"{where}: not a bevkit dataset shard ({problem}); run "
                          "bevkit dataset validate on the dataset, or re-collect it")


def bev_meta() -> dict:
    from bevkit.geometry import BEV_AREA_M, BEV_BEHIND_M
    return {"layers": list(BEV_LAYERS), "shape": list(BEV_SHAPE), "px_per_m": BEV_PX_PER_M,
            "area_m": BEV_AREA_M, "behind_m": BEV_BEHIND_M, "packing": "np.packbits, C order, "
            "big bit order (bit 7 of byte 0 is layer 0, row 0, column 0)",
            "orientation": "heading up, ego centred left-right, row 0 is the far edge"}
