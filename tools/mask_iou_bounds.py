"""How much IoU a near-perfect prediction keeps, per BEV class (issue 5).

Thin classes lose IoU fast to small errors: a lane marking 1-2 px wide that is predicted one pixel
off overlaps its ground truth little. This tool scores *perturbed ground truth* against the ground
truth with `bevkit eval iou`'s own statistics (`bevkit.eval.iou.IoUStats`, summed over the split),
so the thesis' targets can be read against what the raster allows:

- `shift_1px`: the mask moved by one BEV pixel (the four directions summed as four predictions);
- `dilate_1px`: the mask grown by one pixel (3x3 cross), a prediction painted too wide;
- `erode_1px`: the mask thinned by one pixel (3x3 cross);
- `voxel_grid`: the mask pooled to the SimpleBEV voxel grid of the preset and blown back up
  (nearest), the answer of a model that is exact at voxel resolution and no finer.

    python tools/mask_iou_bounds.py --data datasets/cpu --split val --preset cpu --json
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from scipy import ndimage

from bevkit.config import get_config
from bevkit.data.dataset import BevDataset, pool_layers
from bevkit.eval.iou import IoUStats
from bevkit.models.simplebev import preset_config

KINDS = ("shift_1px", "dilate_1px", "erode_1px", "voxel_grid")
CROSS = ndimage.generate_binary_structure(2, 1)[None]      # per (H, W) plane of a (C, H, W) stack


def shifted(m: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """Move (..., H, W) masks by (dy, dx) pixels; what leaves the grid is dropped, nothing wraps."""
    out = np.zeros_like(m)
    H, W = m.shape[-2:]
    out[..., max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)] = \
        m[..., max(-dy, 0):H + min(-dy, 0), max(-dx, 0):W + min(-dx, 0)]
    return out


def voxel_grid(m: np.ndarray, cells: int, names) -> np.ndarray:
    """Pool (C, H, W) masks to cells x cells with the dataset's rule for each class, then
    nearest upsampling."""
    f = m.shape[-1] // cells
    return pool_layers(m, cells, names=names).repeat(f, axis=-2).repeat(f, axis=-1)


def perturbations(m: np.ndarray, cells: int, names) -> dict:
    """(C, H, W) masks of the classes `names` -> {kind: [perturbed (C, H, W) masks]}."""
    return {"shift_1px": [shifted(m, *d) for d in ((1, 0), (-1, 0), (0, 1), (0, -1))],
            "dilate_1px": [ndimage.binary_dilation(m, CROSS)],
            "erode_1px": [ndimage.binary_erosion(m, CROSS)],
            "voxel_grid": [voxel_grid(m, cells, names)]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--classes", default="road,lane,vehicle,pedestrian")
    ap.add_argument("--frames", type=int, default=600, help="evenly spaced frames, 0 = all")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    cfg = get_config(a.preset)
    classes = tuple(a.classes.split(","))
    ds = BevDataset(a.data, a.split, fields=("masks",), preset=a.preset, mask_classes=classes)
    idx = np.arange(len(ds)) if a.frames <= 0 or a.frames >= len(ds) else \
        np.linspace(0, len(ds) - 1, a.frames).round().astype(int)
    cells = preset_config(a.preset).grid
    stats = {kind: IoUStats(classes, thresholds=(0.5,)) for kind in KINDS}
    share = np.zeros(len(classes))
    for i in idx:
        masks = ds[int(i)]["masks"].numpy() > 0.5
        share += masks.mean(axis=(1, 2)) / len(idx)
        target = torch.from_numpy(masks)[None]
        for kind, preds in perturbations(masks, cells, classes).items():
            for p in preds:            # a mask as logits: +1 inside (>= 0.5 after the sigmoid)
                stats[kind].update(torch.from_numpy(np.where(p, 1.0, -1.0))[None], target)
    iou = {kind: stats[kind].iou()[0] for kind in KINDS}
    out = {"data": a.data, "split": a.split, "preset": a.preset, "frames": int(len(idx)),
           "bev_px": ds.bev_size, "px_per_m": cfg.bev.px_per_m, "voxel_grid": cells,
           "pixel_share": {name: round(float(v), 5) for name, v in zip(classes, share)},
           "iou": {name: {kind: round(float(np.nan_to_num(iou[kind][c])), 4) for kind in KINDS}
                   for c, name in enumerate(classes)}}
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{out['frames']} frames of {a.data} ({a.split}), BEV {out['bev_px']} px at "
              f"{out['px_per_m']} px/m, voxel grid {cells}")
        for name, r in out["iou"].items():
            print(f"{name:12s} share {out['pixel_share'][name]:.4f}  " +
                  "  ".join(f"{k} {v:.3f}" for k, v in r.items()))


if __name__ == "__main__":
    main()
