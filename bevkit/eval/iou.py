"""Binary segmentation statistics summed over a split (SPEC 14, Tables 4.1 and 4.2).

IoU of a class = sum of intersections / sum of unions over *all* pixels of *all* frames of the
split (not a mean of per-frame IoUs), at threshold 0.5 on the sigmoid; the same sums at the
thresholds 0.35, 0.40, ..., 0.65 give the best threshold per class. Precision and recall are
summed the same way. `IoUStats.update` works on torch tensors on any device; only the sums leave
it.
"""

from __future__ import annotations

import numpy as np
import torch

from bevkit import BevkitError

THRESHOLDS = tuple(round(0.35 + 0.05 * i, 2) for i in range(7))      # 0.35 ... 0.65


class IoUStats:
    """Running true-positive, false-positive and false-negative pixel counts per class and
    threshold."""

    def __init__(self, classes, thresholds=THRESHOLDS):
        self.classes = tuple(classes)
        self.thresholds = tuple(float(t) for t in thresholds)
        if 0.5 not in self.thresholds:
            raise BevkitError("the thresholds must include 0.5 (the reported one)")
        shape = (len(self.thresholds), len(self.classes))
        self.tp = np.zeros(shape, np.int64)
        self.fp = np.zeros(shape, np.int64)
        self.fn = np.zeros(shape, np.int64)
        self.frames = 0

    @torch.no_grad()
    def update(self, logits: torch.Tensor, target: torch.Tensor) -> "IoUStats":
        """logits, target: (B, C, H, W); target in {0, 1}."""
        if logits.shape != target.shape or logits.shape[1] != len(self.classes):
            raise BevkitError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} "
                              f"do not match {len(self.classes)} classes")
        prob = torch.sigmoid(logits.float())
        gt = target > 0.5
        gt_sum = gt.sum(dim=(0, 2, 3))
        for i, t in enumerate(self.thresholds):
            pred = prob >= t
            tp = (pred & gt).sum(dim=(0, 2, 3))
            self.tp[i] += tp.cpu().numpy()
            self.fp[i] += (pred.sum(dim=(0, 2, 3)) - tp).cpu().numpy()
            self.fn[i] += (gt_sum - tp).cpu().numpy()
        self.frames += int(logits.shape[0])
        return self

    def _ratio(self, num, den):
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(den > 0, num / np.maximum(den, 1), np.nan)

    def iou(self) -> np.ndarray:
        """(thresholds, classes) IoU; NaN where a class is absent and never predicted."""
        return self._ratio(self.tp, self.tp + self.fp + self.fn)

    def result(self) -> dict:
        """Per class: IoU, precision and recall at 0.5, the best threshold and its IoU; and mIoU
        (mean over classes of IoU at 0.5, absent classes skipped)."""
        k = self.thresholds.index(0.5)
        iou = self.iou()
        prec = self._ratio(self.tp, self.tp + self.fp)
        rec = self._ratio(self.tp, self.tp + self.fn)
        per = {}
        for c, name in enumerate(self.classes):
            col = np.nan_to_num(iou[:, c], nan=-1.0)
            b = int(np.argmax(col))
            per[name] = {"iou": _f(iou[k, c]), "precision": _f(prec[k, c]),
                         "recall": _f(rec[k, c]), "best_threshold": self.thresholds[b],
                         "best_iou": _f(iou[b, c]),
                         "gt_pixels": int(self.tp[k, c] + self.fn[k, c])}
        vals = [per[c]["iou"] for c in self.classes if per[c]["iou"] is not None]
        return {"miou": float(np.mean(vals)) if vals else 0.0, "frames": self.frames,
                "classes": per}


def _f(x) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x


__all__ = ["IoUStats", "THRESHOLDS"]
