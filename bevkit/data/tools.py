"""`bevkit dataset info | validate | show` (SPEC 10)."""

from __future__ import annotations

import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from bevkit import BevkitError
from bevkit.data import schema as S
from bevkit.data.dataset import open_shard, read_episodes, read_meta
from bevkit.data.writer import file_sha256, read_shard_episodes, unpack_bev


# ---------------------------------------------------------------------------------------------
# validate

def validate(root, deep: bool = False) -> dict:
    """Check schema, counts and hashes. Returns {"ok", "problems": [str], "checked": {...}};
    every problem names the file it is about. `deep` also decodes every JPEG and BEV blob."""
    from bevkit.data.collect import CollectConfig, split_of
    root = Path(root)
    problems: list[str] = []
    meta_p = root / S.META_FILE
    try:
        meta = read_meta(root)
    except BevkitError as e:
        return {"ok": False, "problems": [str(e)], "checked": {}}
    try:
        ccfg = CollectConfig.from_dict(meta["collect"])
        shards = list(meta["shards"])
        counts = meta["counts"]
    except Exception as e:  # noqa: BLE001
        return {"ok": False, "problems": [f"{meta_p}: malformed ({e})"], "checked": {}}
    ep_p = root / S.EPISODES_FILE
    try:
        ept = read_episodes(root)
    except Exception as e:  # noqa: BLE001
        return {"ok": False, "problems": [f"{ep_p}: unreadable ({e})"], "checked": {}}
    want = S.episode_schema()
    if ept.schema.names != want.names or any(
            not ept.schema.field(f.name).type.equals(f.type) for f in want):
        problems.append(f"{ep_p}: schema differs from version {S.SCHEMA_VERSION}'s episode schema")
        return {"ok": False, "problems": problems, "checked": {}}
    eps = ept.to_pylist()
    by_id: dict[int, dict] = {}
    for e in eps:
        if e["episode_id"] in by_id:
            problems.append(f"{ep_p}: episode {e['episode_id']} listed twice")
        by_id[e["episode_id"]] = e
    listed = {s["path"] for s in shards}
    shard_eps: dict[str, set] = defaultdict(set)
    for e in eps:
        shard_eps[e["shard"]].add(e["episode_id"])
        if e["shard"] not in listed:
            problems.append(f"{ep_p}: episode {e['episode_id']} is in {e['shard']}, a shard "
                            f"{S.META_FILE} does not list")
        if e["split"] != split_of(ccfg.seed, e["episode_id"], ccfg.val_share):
            problems.append(f"{ep_p}: episode {e['episode_id']} has split {e['split']}, the rule "
                            "gives the other")
        if e["frames"] != e["row_count"]:
            problems.append(f"{ep_p}: episode {e['episode_id']} frames {e['frames']} != "
                            f"row_count {e['row_count']}")
    seen_eps: Counter = Counter()
    total_rows = 0
    nbytes = 0
    for s in shards:
        rel = s["path"]
        p = root / rel
        if not p.exists():
            problems.append(f"{p}: listed in {S.META_FILE} but missing")
            continue
        size = p.stat().st_size
        nbytes += size
        if size != s.get("bytes"):
            problems.append(f"{p}: {size} bytes, {S.META_FILE} says {s.get('bytes')} "
                            "(truncated or edited)")
        if file_sha256(p) != s.get("sha256"):
            problems.append(f"{p}: sha256 differs from {S.META_FILE} (the file was edited or is "
                            "corrupt)")
        try:
            f = pq.ParquetFile(str(p))
        except Exception as e:  # noqa: BLE001
            problems.append(f"{p}: not a readable Parquet file ({e})")
            continue
        ver = (f.schema_arrow.metadata or {}).get(S.KV_SCHEMA_VERSION, b"?").decode()
        if ver != str(S.SCHEMA_VERSION):
            problems.append(f"{p}: schema version {ver}, expected {S.SCHEMA_VERSION}")
        mism = S.schema_mismatch(f.schema_arrow)
        if mism:
            problems.append(f"{p}: {mism}")
            continue
        if f.metadata.num_rows != s.get("rows"):
            problems.append(f"{p}: {f.metadata.num_rows} rows, {S.META_FILE} says {s.get('rows')}")
        total_rows += f.metadata.num_rows
        try:
            footer_ids = {int(e["episode_id"]) for e in read_shard_episodes(p)}
        except Exception as e:  # noqa: BLE001
            problems.append(f"{p}: footer lacks bevkit episode metadata ({e})")
            footer_ids = set()
        ids = set(s.get("episodes", []))
        if footer_ids != ids or shard_eps.get(rel, set()) != ids:
            problems.append(f"{p}: episodes disagree between footer {sorted(footer_ids)}, "
                            f"{S.META_FILE} {sorted(ids)} and {S.EPISODES_FILE} "
                            f"{sorted(shard_eps.get(rel, set()))}")
        seen_eps.update(ids)
        try:
            t = f.read(columns=["episode_id", "frame"] + (
                list(S.BINARY_COLUMNS) if deep else []))
        except Exception as e:  # noqa: BLE001
            problems.append(f"{p}: data unreadable ({e})")
            continue
        eid = t.column("episode_id").to_numpy()
        fr = t.column("frame").to_numpy()
        covered = np.zeros(len(eid), bool)
        for i in sorted(shard_eps.get(rel, set())):
            e = by_id[i]
            a, n = int(e["row_start"]), int(e["row_count"])
            if a < 0 or a + n > len(eid):
                problems.append(f"{p}: episode {i} rows {a}..{a + n} beyond the shard's "
                                f"{len(eid)} rows")
                continue
            if covered[a:a + n].any():
                problems.append(f"{p}: episode {i} overlaps another episode's rows")
            covered[a:a + n] = True
            if not (eid[a:a + n] == i).all() or not (fr[a:a + n] == np.arange(n)).all():
                problems.append(f"{p}: rows {a}..{a + n} are not episode {i} frames 0..{n - 1}")
        if not covered.all():
            problems.append(f"{p}: {int((~covered).sum())} rows belong to no listed episode")
        if deep:
            import cv2
            for name in S.CAMERA_COLUMNS:
                for k, b in enumerate(t.column(name).to_pylist()):
                    if cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) is None:
                        problems.append(f"{p}: row {k} {name} is not a decodable JPEG")
                        break
            lens = set(map(len, t.column("bev_layers").to_pylist()))
            if lens != {S.BEV_PACKED_BYTES}:
                problems.append(f"{p}: bev_layers blobs of {sorted(lens)} bytes, expected "
                                f"{S.BEV_PACKED_BYTES}")
    dup = [i for i, n in seen_eps.items() if n > 1]
    if dup:
        problems.append(f"{meta_p}: episodes {sorted(dup)} appear in more than one shard")
    data = root / S.DATA_DIR
    for p in sorted(data.rglob("*")) if data.exists() else []:
        if p.is_file() and p.relative_to(root).as_posix() not in listed:
            problems.append(f"{p}: not listed in {S.META_FILE} (an interrupted collection? "
                            "run bevkit collect again on this folder to resume)")
    if counts.get("episodes") != len(by_id):
        problems.append(f"{meta_p}: says {counts.get('episodes')} episodes, "
                        f"{S.EPISODES_FILE} has {len(by_id)}")
    n_frames = sum(int(e["frames"]) for e in eps)
    if counts.get("frames") != n_frames or total_rows != n_frames:
        problems.append(f"{meta_p}: frames disagree ({S.META_FILE} {counts.get('frames')}, "
                        f"{S.EPISODES_FILE} {n_frames}, shards {total_rows})")
    missing = sorted(set(range(ccfg.episodes)) - set(by_id))
    if missing:
        problems.append(f"{meta_p}: incomplete, {len(missing)} of {ccfg.episodes} episodes "
                        f"missing (e.g. {missing[:5]}); run bevkit collect again to resume")
    extra = sorted(set(by_id) - set(range(ccfg.episodes)))
    if extra:
        problems.append(f"{ep_p}: unexpected episode ids {extra[:5]}")
    return {"ok": not problems, "problems": problems,
            "checked": {"shards": len(shards), "episodes": len(by_id), "frames": n_frames,
                        "bytes": nbytes, "deep": deep}}


# ---------------------------------------------------------------------------------------------
# info

def _sun_bin(alt: np.ndarray) -> np.ndarray:
    return np.where(alt < -6, "night", np.where(alt < 15, "twilight", "day"))


def info(root) -> dict:
    root = Path(root)
    meta = read_meta(root)
    eps = read_episodes(root).to_pylist()
    dt = float(meta.get("dt", 0.1))
    cols = ["episode_id", "weather_name", "weather_sun_altitude_angle", "weather_fog_density",
            "weather_precipitation", "noisy", "noise_lat_on", "noise_lon_on", "red_light"]
    parts = []
    for s in meta["shards"]:
        parts.append(open_shard(root / s["path"]).read(columns=cols).to_pydict())
    cat = {c: np.concatenate([np.asarray(p[c]) for p in parts]) if parts else np.zeros(0)
           for c in cols}
    n = len(cat["episode_id"])
    by = defaultdict(lambda: {"episodes": 0, "frames": 0})
    for e in eps:
        for key in (f"{e['town']}/{e['split']}", f"{e['town']}/all", f"all/{e['split']}",
                    "all/all"):
            by[key]["episodes"] += 1
            by[key]["frames"] += int(e["frames"])
    table = {k: dict(v, hours=v["frames"] * dt / 3600) for k, v in sorted(by.items())}
    drivers = _drivers(meta.get("collect") or {}, eps)
    share = (lambda m: float(np.mean(m)) if n else 0.0)
    nbytes = sum(int(s["bytes"]) for s in meta["shards"])
    hours = n * dt / 3600
    return {
        "path": str(root), "schema_version": meta["schema_version"],
        "episodes": len(eps), "frames": n, "hours": hours,
        "complete": bool(meta["counts"].get("complete")),
        "target_episodes": meta["counts"].get("target_episodes"),
        "by_town_split": table,
        "weather_frames": dict(Counter(map(str, cat["weather_name"])).most_common()),
        "light_frames": dict(Counter(map(str, _sun_bin(cat["weather_sun_altitude_angle"])))),
        "fog_frames_share": share(cat["weather_fog_density"] > 20),
        "rain_frames_share": share(cat["weather_precipitation"] > 20),
        "noisy_frames_share": share(cat["noisy"]),
        "lateral_noise_frames_share": share(cat["noise_lat_on"]),
        "longitudinal_noise_frames_share": share(cat["noise_lon_on"]),
        "noisy_episodes": {"lateral": sum(e["noise_lateral"] for e in eps),
                           "longitudinal": sum(e["noise_longitudinal"] for e in eps)},
        "red_light_frames_share": share(cat["red_light"]),
        "outcomes": dict(Counter(e["outcome"] for e in eps)),
        "drivers": drivers,
        "bytes": nbytes, "bytes_per_frame": nbytes / n if n else 0.0,
        "bytes_per_hour": nbytes / hours if hours else 0.0, "shards": len(meta["shards"]),
    }


def _drivers(collect: dict, eps: list[dict]) -> dict:
    """{driver: episodes, frames, outcomes} by `bevkit.data.drivers.driver_of`."""
    from bevkit.data.drivers import AUTOPILOT, driver_of
    names, towns = collect.get("drivers") or [AUTOPILOT], collect.get("towns") or ["?"]
    out: dict = {}
    for e in eps:
        d = out.setdefault(driver_of(names, towns, e["episode_id"]),
                           {"episodes": 0, "frames": 0, "outcomes": Counter()})
        d["episodes"] += 1
        d["frames"] += int(e["frames"])
        d["outcomes"][e["outcome"]] += 1
    return {k: dict(v, outcomes=dict(v["outcomes"])) for k, v in out.items()}


def format_info(d: dict) -> str:
    lines = [f"{d['path']}: {d['episodes']} episodes, {d['frames']} frames, {d['hours']:.3f} h"
             f" ({'complete' if d['complete'] else 'INCOMPLETE'}, target {d['target_episodes']}"
             f" episodes), schema v{d['schema_version']}, {d['shards']} shard(s)",
             "", f"{'town':8} {'split':6} {'episodes':>8} {'frames':>8} {'hours':>8}"]
    for k, v in d["by_town_split"].items():
        town, split = k.split("/")
        lines.append(f"{town:8} {split:6} {v['episodes']:8d} {v['frames']:8d} {v['hours']:8.3f}")
    n = max(1, d["frames"])
    lines += ["", "weather (frames by start preset): " + ", ".join(
        f"{k} {100 * v / n:.0f} %" for k, v in d["weather_frames"].items()),
        "light: " + ", ".join(f"{k} {100 * v / n:.0f} %" for k, v in d["light_frames"].items())
        + f"; fog > 20: {100 * d['fog_frames_share']:.0f} %, rain > 20: "
        f"{100 * d['rain_frames_share']:.0f} %",
        f"noisy frames: {100 * d['noisy_frames_share']:.1f} % (lateral "
        f"{100 * d['lateral_noise_frames_share']:.1f} %, longitudinal "
        f"{100 * d['longitudinal_noise_frames_share']:.1f} %); noisy episodes: lateral "
        f"{d['noisy_episodes']['lateral']}, longitudinal {d['noisy_episodes']['longitudinal']}",
        f"red-light frames: {100 * d['red_light_frames_share']:.1f} %",
        "episode outcomes: " + ", ".join(f"{k} {v}" for k, v in d["outcomes"].items()),
        "drivers: " + "; ".join(
            f"{k} {v['episodes']} episodes, {v['frames']} frames ("
            + ", ".join(f"{o} {m}" for o, m in v["outcomes"].items()) + ")"
            for k, v in d.get("drivers", {}).items()),
        f"size: {d['bytes'] / 1e6:.1f} MB, {d['bytes_per_frame'] / 1e3:.1f} kB/frame, "
        f"{d['bytes_per_hour'] / 1e9:.2f} GB/hour"]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# show

def read_frame(root, episode: int, frame: int, columns=None) -> dict:
    root = Path(root)
    read_meta(root)
    eps = {e["episode_id"]: e for e in read_episodes(root).to_pylist()}
    if episode not in eps:
        raise BevkitError(f"{root}: no episode {episode}; choose --episode in "
                          f"{min(eps, default=None)}..{max(eps, default=None)}")
    e = eps[episode]
    if not 0 <= frame < e["frames"]:
        raise BevkitError(f"episode {episode} has no frame {frame}; choose --frame in "
                          f"0..{e['frames'] - 1}")
    f = open_shard(root / e["shard"])
    row = int(e["row_start"]) + frame
    start = 0
    for g in range(f.metadata.num_row_groups):
        nr = f.metadata.row_group(g).num_rows
        if row < start + nr:
            t = f.read_row_group(g, columns=columns)
            return {k: v[0] for k, v in t.slice(row - start, 1).to_pydict().items()} | \
                {"town": e["town"], "split": e["split"]}
        start += nr
    raise BevkitError(f"{root / e['shard']}: row {row} beyond the file")


def show(root, episode: int, frame: int, out) -> Path:
    import cv2
    from bevkit.geometry import BevGrid
    from bevkit.render.bev import colourise, labelled_layers
    from bevkit.render.scene import montage
    r = read_frame(root, episode, frame)
    imgs = {c: cv2.imdecode(np.frombuffer(r[c], np.uint8), cv2.IMREAD_COLOR)
            for c in S.CAMERA_COLUMNS}
    layers = unpack_bev(r["bev_layers"])
    grid = BevGrid(S.BEV_SHAPE[1], S.BEV_PX_PER_M)
    from bevkit.sim.ego import EGO_LENGTH, EGO_WIDTH
    top = montage(imgs, colourise(layers, grid, (EGO_LENGTH, EGO_WIDTH)))
    tiles = labelled_layers(layers, tile_px=top.shape[1] // 5, grid=grid,
                            ego_size=(EGO_LENGTH, EGO_WIDTH))
    if tiles.shape[1] != top.shape[1]:
        tiles = cv2.resize(tiles, (top.shape[1], int(tiles.shape[0] * top.shape[1] /
                                                     tiles.shape[1])))
    img = np.vstack([top, tiles])
    bar = np.full((22, img.shape[1], 3), 24, np.uint8)
    text = (f"{r['town']} ep {episode} frame {frame} t={r['t']:.1f}s v={r['speed']:.1f}m/s "
            f"steer {r['expert_steer']:+.2f}/{r['steer']:+.2f} red={int(r['red_light'])} "
            f"noisy={int(r['noisy'])} {r['weather_name']}")
    cv2.putText(bar, text, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (230, 230, 230), 1,
                cv2.LINE_AA)
    img = np.vstack([bar, img])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise BevkitError(f"could not write '{out}'; use a .png or .jpg path in a writable folder")
    return out


# ---------------------------------------------------------------------------------------------
# CLI handlers (arguments in bevkit/cli.py)

def cli_info(args) -> int:
    d = info(args.path)
    print(json.dumps(d, indent=2) if args.json else format_info(d))
    return 0


def cli_validate(args) -> int:
    # a path that is no folder is a typo (exit 2); a folder that is no valid dataset, the verdict
    if not Path(args.path).is_dir():
        raise BevkitError(f"'{args.path}' is not a folder; give a dataset folder written by "
                          "bevkit collect")
    res = validate(args.path, deep=args.deep)
    if args.json:
        print(json.dumps(res, indent=2))
    if res["ok"]:
        c = res["checked"]
        if not args.json:
            print(f"{args.path}: valid ({c['shards']} shard(s), {c['episodes']} episodes, "
                  f"{c['frames']} frames, hashes match)")
        return 0
    if not args.json:
        for p in res["problems"]:
            print(f"invalid: {p}", file=sys.stderr)
    return 1


def cli_show(args) -> int:
    out = show(args.path, int(args.episode), int(args.frame), args.out)
    print(f"wrote {out}", file=sys.stderr)
    return 0
