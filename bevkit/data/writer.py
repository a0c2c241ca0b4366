"""Writing a dataset (SPEC 10): shards of many episodes, atomic metadata.

- One `pq.ParquetWriter` per open shard, one `write_table` per episode, split into row groups of
  32-64 frames (an episode of n frames gets ceil(n / 64) equal row groups; episodes shorter than 32
  frames one row group). Row groups never span two episodes.
- The shard is written to ``file-YYY.parquet.tmp``, closed (its footer then holds the schema
  version and its episodes' rows as JSON), fsynced and atomically renamed to ``file-YYY.parquet``.
- `meta.json` and `episodes.parquet` are rewritten atomically (temporary file + `os.replace`)
  after every shard closes, by the collector's main process only.
- Compression: zstd (level 3) for every column except the JPEG camera columns, which are stored
  uncompressed (JPEG does not compress further) and without dictionary encoding; dictionary
  encoding only for the small numeric/string columns; column statistics only for non-binary
  columns (min/max of JPEG blobs would bloat the footer).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bevkit.data import schema as S

ROW_GROUP_MAX = 64
ZSTD_LEVEL = 3


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def write_json_atomic(path: Path, obj) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def write_episodes_atomic(path: Path, rows: list[dict]) -> None:
    table = episodes_table(rows)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    write_bytes_atomic(path, sink.getvalue().to_pybytes())


def episodes_table(rows: list[dict]) -> pa.Table:
    rows = sorted(rows, key=lambda r: r["episode_id"])
    sch = S.episode_schema()
    return pa.table({f.name: pa.array([r[f.name] for r in rows], f.type) for f in sch},
                    schema=sch)


def file_sha256(path: Path, bufsize: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(bufsize)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def row_group_size(n: int, max_rows: int = ROW_GROUP_MAX) -> int:
    """Equal row groups of at most max_rows (>= max_rows / 2 when n >= max_rows / 2)."""
    if n <= 0:
        return 1
    groups = math.ceil(n / max_rows)
    return math.ceil(n / groups)


def _leaf(name: str, tp: pa.DataType) -> str:
    return f"{name}.list.element" if pa.types.is_list(tp) or pa.types.is_fixed_size_list(tp) \
        else name


def writer_options() -> dict:
    comp, level, dic, stats = {}, {}, [], []
    for name, tp, _, _ in S.FRAME_COLUMNS:
        leaf = _leaf(name, tp)
        comp[leaf] = "none" if name in S.CAMERA_COLUMNS else "zstd"
        if comp[leaf] == "zstd":
            level[leaf] = ZSTD_LEVEL
        if name not in S.BINARY_COLUMNS:
            stats.append(leaf)
            if not pa.types.is_floating(tp) or name.startswith("weather_"):
                dic.append(leaf)
    return {"compression": comp, "compression_level": level, "use_dictionary": dic,
            "write_statistics": stats}


# ---------------------------------------------------------------------------------------------
# frames -> table

def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def pack_bev(layers: np.ndarray) -> bytes:
    layers = np.asarray(layers, bool)
    if layers.shape != S.BEV_SHAPE:
        raise ValueError(f"BEV layers must be {S.BEV_SHAPE} (paper resolution), got {layers.shape}")
    return np.packbits(layers.reshape(-1)).tobytes()


def unpack_bev(data: bytes) -> np.ndarray:
    a = np.unpackbits(np.frombuffer(data, np.uint8), count=int(np.prod(S.BEV_SHAPE)))
    return a.reshape(S.BEV_SHAPE).view(bool)


class FrameBuffer:
    """Collects one episode's frames (dicts of column -> value) and builds its Arrow table."""

    def __init__(self):
        self.cols: dict[str, list] = {n: [] for n in S.COLUMN_NAMES}
        self.n = 0

    def append(self, row: dict) -> None:
        for n in S.COLUMN_NAMES:
            self.cols[n].append(row[n])
        self.n += 1

    def __len__(self):
        return self.n

    def to_table(self) -> pa.Table:
        sch = S.frame_schema()
        arrays = []
        for f in sch:
            vals = self.cols[f.name]
            if pa.types.is_fixed_size_list(f.type):
                size = f.type.list_size
                flat = np.asarray(vals, dtype=f.type.value_type.to_pandas_dtype()).reshape(-1)
                if flat.size != size * len(vals):
                    raise ValueError(f"column {f.name}: each value needs {size} numbers")
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat, f.type.value_type),
                                                                size))
            else:
                arrays.append(pa.array(vals, f.type))
        return pa.Table.from_arrays(arrays, schema=sch)


# ---------------------------------------------------------------------------------------------
# shards

class ShardWriter:
    """One open shard: episodes are appended; `close()` renames it into place atomically."""

    def __init__(self, root: Path, number: int, row_group_max: int = ROW_GROUP_MAX):
        self.root = Path(root)
        self.number = int(number)
        self.rel = S.shard_path(self.number)
        self.path = self.root / self.rel
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.row_group_max = int(row_group_max)
        self.rows = 0
        self.episodes: list[dict] = []
        self._w: pq.ParquetWriter | None = None

    def _open(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._w = pq.ParquetWriter(str(self.tmp), S.frame_schema(), **writer_options())

    @property
    def nbytes(self) -> int:
        try:
            return self.tmp.stat().st_size
        except OSError:
            return 0

    def write_episode(self, table: pa.Table, record: dict) -> dict:
        if self._w is None:
            self._open()
        n = table.num_rows
        self._w.write_table(table, row_group_size=row_group_size(n, self.row_group_max))
        record = dict(record, shard=self.rel, row_start=self.rows, row_count=n)
        self.rows += n
        self.episodes.append(record)
        return record

    def close(self) -> dict | None:
        """Finish the shard; returns its entry for meta.json (None if nothing was written)."""
        if self._w is None:
            return None
        # the schema version is already in the footer (schema metadata)
        self._w.add_key_value_metadata({
            S.KV_EPISODES.decode(): json.dumps(self.episodes, sort_keys=True)})
        self._w.close()
        self._w = None
        with open(self.tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(self.tmp, self.path)
        fsync_dir(self.path.parent)
        return shard_entry(self.root, self.rel, self.rows, self.episodes)

    def abort(self):
        if self._w is not None:
            try:
                self._w.close()
            except Exception:
                pass
            self._w = None
        self.tmp.unlink(missing_ok=True)


def shard_entry(root: Path, rel: str, rows: int, episodes: list[dict]) -> dict:
    path = Path(root) / rel
    return {"path": rel, "rows": int(rows), "bytes": path.stat().st_size,
            "sha256": file_sha256(path), "episodes": sorted(int(e["episode_id"]) for e in episodes)}


def read_shard_episodes(path: Path) -> list[dict]:
    """The episode rows a closed shard carries in its footer (for adopting orphans)."""
    raw = (pq.read_metadata(str(path)).metadata or {}).get(S.KV_EPISODES)
    if raw is None:
        raise ValueError("no bevkit episode metadata in the footer")
    return json.loads(raw)
