"""Writes the pictures docs/sim.md shows: each town's map and a labelled BEV of a busy frame."""

from __future__ import annotations

from pathlib import Path

import cv2

from bevkit.config import get_config
from bevkit.geometry import BevGrid
from bevkit.render.bev import BevRenderer, labelled_layers, roach_stack, stack_to_bgr
from bevkit.render.topdown import town_map
from bevkit.sim.follower import RouteFollower
from bevkit.sim.layouts import TOWNS, get_town
from bevkit.sim.world import World

OUT = Path(__file__).resolve().parents[1] / "docs" / "img"


def main():
    (OUT / "towns").mkdir(parents=True, exist_ok=True)
    for name in TOWNS:
        town = get_town(name)
        img = town_map(town, 1.0 if max(town.bounds[1] - town.bounds[0]) > 700 else 1.5,
                       [0] * len(town.lights))
        cv2.imwrite(str(OUT / "towns" / f"{name}.png"), img)
    cfg = get_config("paper")
    world = World("Town03", cfg, seed=4)
    follower = RouteFollower()
    grid = BevGrid(cfg.bev.size_px, cfg.bev.px_per_m)
    bev = BevRenderer(world.town, grid)
    history = []
    for _ in range(400):
        world.step(follower(world))
        history.append(bev.layers(world.snapshot()))
    cv2.imwrite(str(OUT / "bev_layers.png"), labelled_layers(history[-1]))
    stack = roach_stack([history[-16], history[-11], history[-6], history[-1]])
    cv2.imwrite(str(OUT / "roach_stack.png"), stack_to_bgr(stack))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
