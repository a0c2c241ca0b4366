"""`bevkit eval iou`: per-class IoU of a SimpleBEV run on a dataset split (SPEC 14).

Writes, into ``--out`` (default: the run folder): ``iou_<split>.json``, ``iou_<split>.md`` (the
table beside the thesis' Table 4.1 or 4.2) and ``iou_<split>.png`` (front camera, ground truth
and prediction for a few evenly spaced frames).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from bevkit.eval.iou import IoUStats
from bevkit.train.supervised import write_outputs

# thesis Tables 4.1 (4 classes) and 4.2 (2 classes), val IoU
THESIS_IOU = {
    ("road", "lane", "vehicle", "pedestrian"): {"pedestrian": 0.013, "vehicle": 0.403,
                                                "lane": 0.132, "road": 0.788},
    ("road", "lane"): {"lane": 0.756, "road": 0.924},
}
# BGR colours of the classes in the example figure (drawn in this order, later on top)
CLASS_BGR = {"road": (90, 90, 90), "route": (60, 160, 60), "lane": (255, 255, 255),
             "lane_broken": (200, 200, 200), "vehicle": (230, 120, 30), "pedestrian": (40, 40, 230),
             "tl_green": (0, 200, 0), "tl_yellow": (0, 220, 220), "tl_red": (0, 0, 230)}


def thesis_reference(classes) -> dict:
    return THESIS_IOU.get(tuple(sorted(classes, key=["road", "lane", "vehicle",
                                                      "pedestrian"].index))
                          if set(classes) <= {"road", "lane", "vehicle", "pedestrian"} else (),
                          {})


def paint(masks: np.ndarray, classes) -> np.ndarray:
    """bool/float (C, H, W) -> BGR image, classes painted in CLASS_BGR order."""
    H, W = masks.shape[-2:]
    img = np.full((H, W, 3), 20, np.uint8)
    for name in CLASS_BGR:
        if name in classes:
            img[masks[list(classes).index(name)] > 0.5] = CLASS_BGR[name]
    return img


def example_figure(rows, classes, scale: int = 2) -> np.ndarray:
    """rows: [(front camera RGB uint8 (H, W, 3), gt (C, S, S), prob (C, S, S))] -> one BGR image
    with a row per frame: camera | ground truth | prediction."""
    out = []
    for cam, gt, prob in rows:
        S = gt.shape[-1] * scale
        c = cv2.resize(np.ascontiguousarray(cam[:, :, ::-1]),
                       (int(round(cam.shape[1] * S / cam.shape[0])), S))
        g = cv2.resize(paint(gt, classes), (S, S), interpolation=cv2.INTER_NEAREST)
        p = cv2.resize(paint(prob, classes), (S, S), interpolation=cv2.INTER_NEAREST)
        row = np.concatenate([c, np.full((S, 4, 3), 255, np.uint8), g,
                              np.full((S, 4, 3), 255, np.uint8), p], 1)
        out.append(np.concatenate([row, np.full((4, row.shape[1], 3), 255, np.uint8)], 0))
    head = np.full((22, out[0].shape[1], 3), 255, np.uint8)
    for x, text in ((4, "front camera"), (out[0].shape[1] - 2 * (S + 4) + 4, "ground truth"),
                    (out[0].shape[1] - S + 4, "prediction")):
        cv2.putText(head, text, (x, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return np.concatenate([head] + out, 0)


def table(result: dict) -> str:
    ref = thesis_reference(result["classes_order"])
    lines = [f"SimpleBEV, {len(result['classes_order'])} classes, {result['split']} split "
             f"({result['frames']} frames), IoU summed over the split",
             "",
             "| class | IoU @0.5 | best threshold | IoU @best | precision | recall | thesis |",
             "|---|---|---|---|---|---|---|"]
    for c in result["classes_order"]:
        r = result["classes"][c]
        f = (lambda v: "n/a" if v is None else f"{v:.3f}")
        lines.append(f"| {c} | {f(r['iou'])} | {r['best_threshold']:.2f} | {f(r['best_iou'])} | "
                     f"{f(r['precision'])} | {f(r['recall'])} | "
                     f"{ref[c]:.3f} |" if c in ref else
                     f"| {c} | {f(r['iou'])} | {r['best_threshold']:.2f} | {f(r['best_iou'])} | "
                     f"{f(r['precision'])} | {f(r['recall'])} | - |")
    lines.append(f"| **mIoU** | {result['miou']:.3f} | | | | | "
                 f"{np.mean(list(ref.values())):.3f} |" if ref else
                 f"| **mIoU** | {result['miou']:.3f} | | | | | - |")
    return "\n".join(lines) + "\n"


def evaluate(ckpt, data, split: str = "val", frames: int = 0, batch_size: int = 8,
             examples: int = 4, out=None, device=None, progress: bool = True) -> dict:
    from tqdm import tqdm
    from torch.utils.data import DataLoader, Subset
    from bevkit.data.dataset import BevDataset, read_meta
    from bevkit.train import simplebev as T
    from bevkit.train.supervised import read_record, val_subset

    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    folder, _ = read_record(ckpt, "simplebev")
    meta = read_meta(Path(data))
    model, rec = T.load(folder, meta, device=device)
    cfg = model.cfg
    ds = BevDataset(data, split, preset=rec["preset"], fields=("cameras", "masks"),
                    mask_classes=cfg.classes, camera_size=(cfg.image_width, cfg.image_height),
                    bev_size=cfg.out_size, fast_decode=True)
    if len(ds) == 0:
        from bevkit import BevkitError
        raise BevkitError(f"{data}: the {split} split is empty")
    idx = val_subset(len(ds), frames)
    show = set(val_subset(len(idx), examples)) if examples > 0 else set()
    stats, rows, seen = IoUStats(cfg.classes), [], 0
    loader = DataLoader(Subset(ds, idx), batch_size=batch_size)
    with torch.no_grad():
        for batch in tqdm(loader, desc=f"eval iou {folder.name}", unit="batch",
                          disable=not progress):
            x = batch["cameras"].to(device).float() / 255.0
            logits = model(x)
            stats.update(logits, batch["masks"].to(device))
            for b in range(x.shape[0]):
                if seen + b in show:
                    rows.append((batch["cameras"][b, 1].permute(1, 2, 0).numpy(),
                                 batch["masks"][b].numpy(),
                                 torch.sigmoid(logits[b]).cpu().numpy()))
            seen += x.shape[0]
    res = stats.result()
    result = {"ckpt": str(folder), "data": str(data), "split": split, "frames": res["frames"],
              "frames_in_split": len(ds), "classes_order": list(cfg.classes), "miou": res["miou"],
              "classes": res["classes"], "thesis": thesis_reference(cfg.classes),
              "train_step": rec.get("step"), "dataset_fingerprint": rec.get("dataset_fingerprint")}
    result["table"] = table(result)
    out = Path(out) if out else folder
    out.mkdir(parents=True, exist_ok=True)
    write_outputs(out, f"iou_{split}", result)
    if rows:
        cv2.imwrite(str(out / f"iou_{split}.png"), example_figure(rows, cfg.classes))
    return result


def evaluate_command(args) -> dict:
    torch.set_num_threads(max(1, args.threads))
    return evaluate(args.ckpt, args.data, args.split, args.frames, args.batch_size,
                    args.examples, args.out, args.device)


__all__ = ["evaluate", "evaluate_command", "table", "THESIS_IOU", "example_figure", "paint"]
