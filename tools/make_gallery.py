"""Write docs/gallery/*.png and docs/gallery.md: the three cameras above the privileged BEV for
noon, sunset, night, fog and rain in Town01 (near-side lights) and Town03 (far-side lights).

    python tools/make_gallery.py [--out docs]

Scenes are hand-made snapshots (`bevkit.render.demo.busy_snapshot`): vehicles on lanes and
pedestrians on sidewalks around an ego that waits 12 m before a signalised stop line, its light
red, so every montage shows roads, markings, cars, pedestrians and a lit traffic light.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from bevkit.geometry import BevGrid  # noqa: E402
from bevkit.render.demo import busy_snapshot, ego_at_light  # noqa: E402
from bevkit.render.scene import CameraRenderer, montage  # noqa: E402
from bevkit.render.weather import preset  # noqa: E402
from bevkit.sim.layouts import get_town  # noqa: E402

WEATHERS = ("noon", "sunset", "night", "fog", "rain")
TOWNS = {"Town01": (2, 12.0), "Town03": (3, 14.0)}    # light index, metres before its stop line


def bev_image(town, snap):
    """The BEV colour image: bevkit.render.bev if present, else the top-down town map."""
    grid = BevGrid(192, 5.0)
    try:
        from bevkit.render.bev import BevRenderer, colourise
        layers = BevRenderer(town, grid).layers(snap)
        return colourise(layers, grid, snap.ego_size), "bev"
    except ImportError:
        from bevkit.render.topdown import draw_town
        aff = grid.world_to_px_affine(snap.ego_xy, snap.ego_yaw)
        return draw_town(town, aff, (192, 192), snap.light_state, 5.0), "topdown"


def label(img, text):
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "docs"))
    args = ap.parse_args(argv)
    out = os.path.abspath(args.out)
    os.makedirs(os.path.join(out, "gallery"), exist_ok=True)
    rows = []
    kinds = set()
    for tn, (li, before) in TOWNS.items():
        town = get_town(tn)
        r = CameraRenderer(town)
        xy, yaw, _ = ego_at_light(town, li, before)
        states = np.zeros(len(town.lights), np.int64)
        states[li] = 2
        snap = busy_snapshot(town, 7, 40, 60, xy, yaw, radius=70.0, light_state=states)
        bev, kind = bev_image(town, snap)
        kinds.add(kind)
        for wn in WEATHERS:
            imgs = r.render(snap, preset(wn))
            for name, im in imgs.items():
                label(im, name)
            m = montage(imgs, bev)
            label(m[160:], f"{tn} {wn}: {kind}")
            fn = f"{tn}_{wn}.png"
            cv2.imwrite(os.path.join(out, "gallery", fn), m)
            rows.append((tn, wn, fn))
            print("wrote", fn)
    lines = [
        "# Camera gallery",
        "",
        "The three 320x160 cameras of SPEC 8 (left +60 deg, front, right -60 deg; 100 deg FOV, "
        "2.3 m high, 1.3 m ahead of the ego reference point) rendered on the CPU by "
        "`bevkit.render.scene.CameraRenderer`, above the privileged BEV of the same frame "
        f"({'BEV layers from bevkit.render.bev' if 'bev' in kinds else 'top-down town map'}"
        ", 192 px, 5 px/m, heading up). The ego waits before a red light; Town01 has "
        "near-side (European) lights at the stop line on the right, Town03 far-side (US) lights "
        "across the junction. Regenerate with `python tools/make_gallery.py`.",
        "",
    ]
    lines += [
        "How it is drawn (details in the module docstrings of `bevkit/render/`):",
        "",
        "- cameras (`camera.py`): pinhole, f = (W/2)/tan(hfov/2), principal point at the image "
        "centre ((W-1)/2, (H-1)/2), OpenCV camera axes (x right, y down, z forward), + yaw = "
        "left; `CameraRig.to_dict()` is the calibration written into datasets;",
        "- ground (`ground.py`): a top-down texture per town (8 px/m, mip levels down to 1 px/m),"
        " perspective-warped per camera with cv2.warpPerspective; light, fog, wet gloss, the "
        "ego's headlight pool and street-lamp pools are per-pixel maps cached per weather;",
        "- boxes (`scene.py`): vehicles, pedestrians, buildings, props, signal housings with three"
        " lamps; depth order from pairwise ray tests on footprints (exact for disjoint convex "
        "footprints), back-face culling, near-plane clipping, painter's fill;",
        "- weather (`weather.py`): CARLA-style parameters, presets, per-episode sampling and "
        "drift; every frame's parameters go into the dataset via `Weather.to_dict()`.",
        "",
    ]
    for tn in TOWNS:
        lines += [f"## {tn}", ""]
        for t, wn, fn in rows:
            if t == tn:
                lines += [f"**{wn}**", "", f"![{tn} {wn}](gallery/{fn})", ""]
    with open(os.path.join(out, "gallery.md"), "w") as f:
        f.write("\n".join(lines))
    print("wrote gallery.md")


if __name__ == "__main__":
    main()
