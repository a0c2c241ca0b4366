"""Watching the simulator: `bevkit sim video` and `bevkit sim cameras`.

The ego drives its route with the simple route follower; every frame shows the colour BEV beside
the top-down town view around the ego (and, with cameras, the three rendered cameras above)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from bevkit import BevkitError
from bevkit.config import Config
from bevkit.geometry import BevGrid
from bevkit.render.bev import BevRenderer, colourise
from bevkit.render.video import VideoComposer, VideoWriter
from bevkit.sim.follower import RouteFollower
from bevkit.sim.world import World


def _camera_row(cam_renderer, snap, weather, width):
    from bevkit.render.scene import montage
    img = montage(cam_renderer.render(snap, weather))
    h = int(round(img.shape[0] * width / img.shape[1])) // 2 * 2
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)


def write_sim_video(town: str, cfg: Config, seed: int, seconds: float, out: Path,
                    cameras: bool = False, weather: str | None = None) -> dict:
    if seconds <= 0:
        raise BevkitError("--seconds must be positive")
    world = World(town, cfg, seed=seed, weather=weather)
    grid = BevGrid(cfg.bev.size_px, cfg.bev.px_per_m)
    bev = BevRenderer(world.town, grid, cfg.sim.light_range_m)
    composer = VideoComposer(world.town, grid, renderer=bev)
    follower = RouteFollower(cfg.sim.target_speed_mps)
    cam = None
    if cameras:
        from bevkit.render.scene import CameraRenderer
        cam = CameraRenderer(world.town, seed=seed)
    counts = Counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    steps = int(round(seconds / cfg.sim.dt))
    with VideoWriter(out, fps=int(round(1 / cfg.sim.dt))) as vw:
        for _ in tqdm(range(steps), desc=f"sim {town}", unit="step"):
            events = world.step(follower(world))
            counts.update(e["type"] for e in events)
            snap = world.snapshot()
            frame = composer.frame(snap, text=[f"red light: {'yes' if snap.affected_by_red else 'no'}"],
                                   town_name=town)
            if cam is not None:
                frame = np.vstack([_camera_row(cam, snap, world.weather, frame.shape[1]),
                                   frame])
            vw.write(frame)
    return {"out": str(out), "town": town, "seconds": seconds, "frames": steps,
            "route_completed_m": world.route_completed_m, "events": dict(counts),
            "npc_collisions": int(world.traffic.collisions)}


def write_camera_montage(town: str, cfg: Config, seed: int, weather: str, out: Path,
                         warmup_s: float = 5.0) -> None:
    from bevkit.render.scene import CameraRenderer, montage
    world = World(town, cfg, seed=seed, weather=weather)
    follower = RouteFollower(cfg.sim.target_speed_mps)
    for _ in range(int(warmup_s / cfg.sim.dt)):
        world.step(follower(world))
    snap = world.snapshot()
    grid = BevGrid(cfg.bev.size_px, cfg.bev.px_per_m)
    bev_img = colourise(BevRenderer(world.town, grid, cfg.sim.light_range_m).layers(snap), grid,
                        snap.ego_size)
    images = CameraRenderer(world.town, seed=seed).render(snap, world.weather)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), montage(images, bev_img)):
        raise BevkitError(f"could not write '{out}'; use a .png or .jpg path in a writable folder")
