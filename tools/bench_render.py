"""Benchmark the CPU camera renderer (SPEC 8): all three 320x160 cameras for one frame of a busy
scene (60 vehicles, 100 pedestrians near the ego, plus the town's buildings and props), one
thread.

    python tools/bench_render.py [--json] [--town Town03] [--frames 200] [--weather noon]

The ego drives along a lane (0.6 m per frame) so every frame has a new pose; the weather is
fixed per measurement (its light maps are cached per quantised weather; the cost of a weather
change is reported separately as `weather_change_ms`). Reported times are medians over frames.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bevkit.render.camera import CameraRig, default_rig  # noqa: E402
from bevkit.render.demo import busy_snapshot, ego_at_light  # noqa: E402
from bevkit.render.scene import CameraRenderer  # noqa: E402
from bevkit.render.weather import preset  # noqa: E402
from bevkit.sim.layouts import get_town  # noqa: E402


def _poses(town, n, step=0.6):
    _, _, lane = ego_at_light(town, 0, 60.0)
    L = town.lanes.length[lane]
    s = (L - 60.0 + step * np.arange(n)) % max(L - 5.0, 1.0)
    return town.lanes.position(np.full(n, lane), s)


def _frames(renderer, snap, poses, weather, frames):
    xy, hd = poses
    times, stages = [], []
    for i in range(frames):
        snap.ego_xy = xy[i]
        snap.ego_yaw = float(hd[i])
        snap.t = 0.1 * i
        t = time.perf_counter()
        renderer.render(snap, weather)
        times.append(time.perf_counter() - t)
        stages.append(dict(renderer.stage_ms))
    return np.array(times) * 1e3, stages


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--town", default="Town03")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--weather", default="noon")
    ap.add_argument("--vehicles", type=int, default=60)
    ap.add_argument("--pedestrians", type=int, default=100)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    town = get_town(args.town)
    t0 = time.perf_counter()
    r = CameraRenderer(town, profile=True)
    init_s = time.perf_counter() - t0
    xy, yaw, _ = ego_at_light(town, 0, 60.0)
    snap = busy_snapshot(town, 0, args.vehicles, args.pedestrians, xy, yaw, radius=100.0)
    poses = _poses(town, args.frames)
    w = preset(args.weather)
    _frames(r, snap, poses, w, 10)                    # warm-up: caches, weather maps
    ms, stages = _frames(r, snap, poses, w, args.frames)
    med = float(np.median(ms))
    keys = [k for k in stages[0] if k != "faces_drawn"]
    stage = {k: round(float(np.median([s[k] for s in stages])), 3) for k in keys}
    out = {
        "town": args.town, "weather": args.weather, "frames": args.frames,
        "vehicles": int(len(snap.veh_xy)), "pedestrians": int(len(snap.ped_xy)),
        "buildings": int(len(town.buildings)), "props": int(len(town.props)),
        "resolution": [320, 160], "threads": 1,
        "rig_ms": round(med, 3), "rig_ms_p10": round(float(np.percentile(ms, 10)), 3),
        "rig_ms_p90": round(float(np.percentile(ms, 90)), 3),
        "frames_per_s": round(1000.0 / med, 1),
        "faces_drawn": int(np.median([s["faces_drawn"] for s in stages])),
        "stage_ms": stage,
        "init_s": round(init_s, 2),
    }
    # per camera: a one-camera rig of each, same scene and poses
    per_cam = {}
    for cam in default_rig():
        rc = CameraRenderer(town, CameraRig((cam,)), profile=True)
        _frames(rc, snap, poses, w, 5)
        m, _ = _frames(rc, snap, poses, w, max(20, args.frames // 4))
        per_cam[cam.name] = round(float(np.median(m)), 3)
    out["per_camera_ms"] = per_cam
    # other weathers (steady) and the cost of a weather change (light maps rebuilt)
    by_w = {}
    for name in ("noon", "sunset", "night", "fog", "rain"):
        pw = preset(name)
        _frames(r, snap, poses, pw, 3)
        m, _ = _frames(r, snap, poses, pw, max(20, args.frames // 4))
        by_w[name] = round(float(np.median(m)), 3)
    out["rig_ms_by_weather"] = by_w
    rng = np.random.default_rng(0)
    changes = []
    wx = preset("rain")
    for _ in range(5):
        wx = wx.drift(rng, 30.0)
        t = time.perf_counter()
        r.render(snap, wx)
        changes.append(time.perf_counter() - t)
    out["weather_change_ms"] = round(float(np.median(changes)) * 1e3, 2)
    # realistic: the weather drifts every frame (dt 0.1 s), caches rebuild when it moved enough
    xy_, hd_ = poses
    wd = preset("rain")
    dm = []
    for i in range(args.frames * 2):
        wd = wd.drift(rng, 0.1)
        snap.ego_xy, snap.ego_yaw, snap.t = xy_[i % len(xy_)], float(hd_[i % len(hd_)]), 0.1 * i
        t = time.perf_counter()
        r.render(snap, wd)
        dm.append(time.perf_counter() - t)
    out["rig_ms_drifting_rain_mean"] = round(float(np.mean(dm)) * 1e3, 3)
    out["goal_rig_ms"] = 4.0
    out["meets_goal"] = bool(med <= 4.0)
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>20}: {v}")


if __name__ == "__main__":
    main()
