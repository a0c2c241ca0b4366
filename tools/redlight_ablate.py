"""What a red-light checkpoint's decision at some stops rests on (issue 6 diagnosis): the mean
score of an episode's red frames with parts of the input set to grey, with the far-side crop
box moved sideways, and with every view turned as if the ego's heading differed, all under
unchanged weights.

    python tools/redlight_ablate.py --ckpt runs/RED --data datasets/cpu-far-test --episodes 25 \
        [--split val] [--stride 4] [--shifts 0,-0.03,-0.06] [--turns 0,5.5,-5.5] [--json]

Grey inputs (0.5 in [0, 1] units, the image mean): the right camera; the front camera outside
the crop box; both; the front camera left of the box. A score that rises when some context is
greyed says that context pulls the decision down. Box shifts move every crop's x0 by the given
fractions of the image width. A score that swings as the box moves says the model has learned
where the lamp usually sits, not to find it. Turns (degrees, + = left) warp every camera's
image by `bevkit.render.camera.turn_views`, the whole scene moving together (the box stays):
a score that recovers when a stop's views are turned back by the ego's heading error says the
heading is what the model failed on. Every ``--stride``-th red frame of the episodes is
scored, in one batch.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import torch

GREY = 0.5


def red_frames(data, split: str, episodes: list[int], model, stride: int) -> torch.Tensor:
    """(B, N, 3, H, W) float images in [0, 1] of every ``stride``-th red frame."""
    from bevkit.data.dataset import BevDataset
    cfg = model.cfg
    ds = BevDataset(data, split, episodes=episodes, fields=("cameras", "red_light"),
                    cameras=cfg.cameras, camera_size=cfg.camera_size, fast_decode=True)
    idx = [i for i in range(len(ds)) if ds[i]["red_light"] > 0.5][::stride]
    if not idx:
        raise SystemExit(f"episodes {episodes} of {data} ({split}) hold no red-light frame")
    return torch.stack([torch.as_tensor(ds[i]["cameras"]) for i in idx]).float() / 255.0


@torch.no_grad()
def mean_score(model, x: torch.Tensor) -> float:
    return round(float(torch.sigmoid(model(x)).mean()), 3)


def grey_variants(model, x: torch.Tensor) -> dict:
    cams = model.cfg.cameras
    out = {"as_recorded": mean_score(model, x)}
    if "cam_right" in cams:
        v = x.clone()
        v[:, cams.index("cam_right")] = GREY
        out["right_camera_grey"] = mean_score(model, v)
    if "cam_front" in cams and model.cfg.crops:
        from bevkit.models.redlight import crop_pixels
        f = cams.index("cam_front")
        c0, r0, c1, r1 = crop_pixels(model.cfg.crops[0], x.shape[-1], x.shape[-2])
        v = x.clone()
        v[:, f] = GREY
        v[:, f, :, r0:r1, c0:c1] = x[:, f, :, r0:r1, c0:c1]
        out["front_grey_outside_the_box"] = mean_score(model, v)
        if "cam_right" in cams:
            v[:, cams.index("cam_right")] = GREY
            out["both_grey_outside_the_box"] = mean_score(model, v)
        v = x.clone()
        v[:, f, :, :, :c0] = GREY
        out["front_grey_left_of_the_box"] = mean_score(model, v)
    return out


def box_shifts(model, x: torch.Tensor, shifts: list[float]) -> dict:
    from bevkit.models.redlight import RedLightClassifier
    out = {}
    for dx in shifts:
        crops = tuple((c, min(max(x0 + dx, 0.0), 1.0 - w), y0, w, h)
                      for c, x0, y0, w, h in model.cfg.crops)
        moved = RedLightClassifier(replace(model.cfg, crops=crops, pretrained=None))
        moved.load_state_dict(model.state_dict())
        out[f"{dx:+.3f}"] = mean_score(moved.eval(), x)
    return out


def turns(model, x: torch.Tensor, degrees: list[float], calibration: dict) -> dict:
    from bevkit.render.camera import CameraRig, turn_views
    rig = CameraRig.from_dict(calibration).scaled(x.shape[-1], x.shape[-2])
    cams = [rig[c] for c in model.cfg.cameras]
    u8 = (x * 255.0).round().to(torch.uint8).numpy()
    out = {}
    for deg in degrees:
        v = torch.from_numpy(np.stack([turn_views(f, cams, deg) for f in u8])).float() / 255.0
        out[f"{deg:+.1f}"] = mean_score(model, v)
    return out


def main(argv=None) -> dict:
    from bevkit.train.redlight import load
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", default="checkpoints/redlight-cpu")
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--episodes", required=True, help="comma-separated episode ids")
    ap.add_argument("--stride", type=int, default=4, help="score every k-th red frame")
    ap.add_argument("--shifts", default="0,-0.03,-0.06,-0.09,-0.12",
                    help="crop-box x0 shifts, fractions of the image width")
    ap.add_argument("--turns", default="",
                    help="degrees to turn every view by (+ = left), comma-separated")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    model, _ = load(a.ckpt)
    episodes = [int(e) for e in a.episodes.split(",")]
    x = red_frames(a.data, a.split, episodes, model, max(1, a.stride))
    out = {"ckpt": a.ckpt, "data": a.data, "episodes": episodes, "frames": int(len(x)),
           "grey": grey_variants(model, x)}
    if model.cfg.crops:
        out["box_shift"] = box_shifts(model, x, [float(s) for s in a.shifts.split(",")])
    if a.turns:
        from bevkit.data.dataset import read_meta
        cal = read_meta(a.data)["cameras"]["calibration"]
        out["turn_deg"] = turns(model, x, [float(t) for t in a.turns.split(",")], cal)
    print(json.dumps(out, indent=1 if a.json else None))
    return out


if __name__ == "__main__":
    main()
