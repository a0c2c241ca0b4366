"""`bevkit eval redlight`: classification metrics of a red-light run on a dataset split (SPEC 14).

Scores every evaluated frame's cameras (those the checkpoint reads, at the model's input size;
a checkpoint reading a camera the dataset lacks is refused), thresholds the probability at 0.5
*and* at the checkpoint's calibrated threshold (best.json ``calibration.threshold``, chosen on
held-out train frames by `bevkit train redlight`; absent for older checkpoints) and reports for
each, from
scikit-learn (`bevkit.models.redlight.metrics`): accuracy,
balanced accuracy, precision, recall, F1, AUROC and the confusion matrix ``[[tn, fp], [fn, tp]]``
(rows true 0/1, columns predicted 0/1) -- overall and per light style of the episode's town:
*near-side* lights (Town01, Town02: the light stands beside the stop line, on the right of the
approach) and *far-side* lights (Town03-06: across the junction). The style is the town
layout's ``light_style`` (`bevkit.sim.layouts`), the town the episode's (`episodes.parquet`).
Balanced accuracy is the mean of the recalls of both classes, so the red-light minority counts
as much as the majority.

The JSON's top-level ``styles``, ``f1``, ``f1_near`` and ``f1_far`` are at 0.5 (as before);
``calibrated`` holds the same at the calibrated threshold (None without one) and whether the
closed loop applies it (``applied``); ``closed_loop_threshold`` is the one it uses (best.json
``threshold``, 0.5 unless the run was trained with ``--apply-calibrated-threshold``). AUROC does
not depend on the threshold.

Hold (``holds``, default the checkpoint's ``hold_s`` when it has one; `redlight.HeldDecision`):
the closed loop's decision at its threshold, held ``hold_s`` seconds after each red frame, over
each episode's frames in order (frames = round(hold_s / the dataset's dt)). It needs whole
episodes, so it is computed on the whole split only (``frames=0``). The JSON's ``held`` lists one
entry per hold: ``hold_s``, ``steps``, ``threshold``, ``styles`` (AUROC there is of the held 0/1
decision), ``f1``, ``f1_near``, ``f1_far``.

Writes into ``--out`` (default: the run folder) ``redlight_<split>.json``, ``redlight_<split>.md``
(one table per threshold) and ``redlight_<split>.png`` (the model's cameras side by side with
label and score: evenly spaced frames, then misclassified ones at the threshold the closed loop
uses, false negatives and false positives).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from bevkit.train.supervised import write_outputs

from bevkit import BevkitError
from bevkit.models import redlight as rl

STYLES = ("near", "far")
STYLE_TOWNS = {"near": "Town01, Town02", "far": "Town03-06"}


def light_style(town: str) -> str:
    """'near' or 'far': the light style of a town's layout (no town geometry is built)."""
    from bevkit.sim.layouts import LAYOUTS
    if town not in LAYOUTS:
        raise BevkitError(f"unknown town '{town}' in the dataset")
    return LAYOUTS[town]().light_style


def per_style_metrics(labels, scores, styles, threshold: float = 0.5) -> dict:
    """{"all": metrics, "near": metrics | None, "far": metrics | None} for per-frame labels,
    scores and light styles ('near' / 'far'); a style without frames is None."""
    y = np.asarray(labels).reshape(-1)
    s = np.asarray(scores, np.float64).reshape(-1)
    st = np.asarray(styles).reshape(-1)
    if not (len(y) == len(s) == len(st)):
        raise BevkitError(f"{len(y)} labels, {len(s)} scores and {len(st)} styles")
    out = {"all": rl.metrics(y, s, threshold)}
    for k in STYLES:
        m = st == k
        out[k] = rl.metrics(y[m], s[m], threshold) if m.any() else None
    return out


def table(result: dict) -> str:
    """The markdown tables: at 0.5, then at the calibrated threshold when there is one."""
    cams = ", ".join(rl.spec_cameras(result.get("model_spec") or {}) or ("?",))
    lines = [f"Red-light classifier ({cams}), {result['split']} split "
             f"({result['frames']} frames)", "", "Threshold 0.50 (uncalibrated):", ""]
    lines += _style_rows(result["styles"])
    cal = result.get("calibrated")
    if cal:
        c = cal["calibration"] or {}
        n_ep = len(c.get("episodes") or ())
        where = (f"frames of {n_ep} held-out train episodes" if c.get("held_out") else
                 "train frames seen in training")
        use = ("used in the closed loop" if cal.get("applied", True) else
               f"not applied: the closed loop uses {result.get('closed_loop_threshold', 0.5):.2f}")
        lines += ["", f"Calibrated threshold {cal['threshold']:.3f} (max F1 on {c.get('frames')} "
                  f"{where}; {use}):", ""]
        lines += _style_rows(cal["styles"])
    else:
        lines += ["", "No calibrated threshold (the checkpoint predates calibration); the closed "
                  "loop uses 0.5."]
    for h in result.get("held") or ():
        ours = h["hold_s"] == result.get("closed_loop_hold_s")
        lines += ["", f"Threshold {h['threshold']:.2f}, red held {h['hold_s']:g} s "
                  f"({h['steps']} frames) after each red frame, each episode's frames in order"
                  f"{' (the closed loop)' if ours else ''}:", ""]
        lines += _style_rows(h["styles"], auroc=False)
    if result.get("closed_loop_hold_s") and not result.get("held"):
        lines += ["", f"The closed loop holds red {result['closed_loop_hold_s']:g} s after each "
                  "red frame; measure it over whole episodes (without --frames)."]
    tb = result.get("train_balance")
    if tb:
        lines += ["", f"Train split: {tb['frames']} frames, {tb['positives']} red-light "
                  f"({100 * tb['positive_share']:.1f} %)."]
    return "\n".join(lines) + "\n"


def _style_rows(styles: dict, auroc: bool = True) -> list[str]:
    f = (lambda v: "n/a" if v is None else f"{v:.3f}")
    g = (f if auroc else (lambda v: "-"))
    lines = ["| lights | frames | red-light frames | accuracy | balanced acc. | precision | "
             "recall | F1 | AUROC | confusion [[tn, fp], [fn, tp]] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for key, name in (("all", "all"), ("near", f"near-side ({STYLE_TOWNS['near']})"),
                      ("far", f"far-side ({STYLE_TOWNS['far']})")):
        m = styles[key]
        if m is None:
            lines.append(f"| {name} | 0 | | | | | | | | |")
            continue
        lines.append(f"| {name} | {m['n']} | {m['n_pos']} | {f(m['accuracy'])} | "
                     f"{f(m['balanced_accuracy'])} | {f(m['precision'])} | {f(m['recall'])} | "
                     f"{f(m['f1'])} | {g(m['auroc'])} | {m['confusion']} |")
    return lines


def example_figure(rows, scale: int = 2, threshold: float = 0.5) -> np.ndarray:
    """rows: [(RGB uint8 (H, W, 3), label, score, caption)] -> BGR grid, two per row; a frame
    misclassified at ``threshold`` has a red caption bar."""
    tiles = []
    for img, label, score, caption in rows:
        t = cv2.resize(np.ascontiguousarray(img[:, :, ::-1]),
                       (img.shape[1] * scale, img.shape[0] * scale),
                       interpolation=cv2.INTER_NEAREST)
        wrong = (score >= threshold) != bool(label)
        bar = np.full((20, t.shape[1], 3), (0, 0, 200) if wrong else (40, 140, 40), np.uint8)
        cv2.putText(bar, f"{caption}  label {int(label)}  score {score:.2f}", (4, 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([bar, t], 0))
    blank = np.full_like(tiles[0], 255)
    if len(tiles) % 2:
        tiles.append(blank)
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    rows_img = [np.concatenate([tiles[i], gap, tiles[i + 1]], 1) for i in range(0, len(tiles), 2)]
    sep = np.full((4, rows_img[0].shape[1], 3), 255, np.uint8)
    return np.concatenate([x for r in rows_img for x in (r, sep)][:-1], 0)


def held_metrics(labels, scores, styles, episodes, threshold: float, hold_s: float,
                 dt: float) -> dict:
    """`per_style_metrics` of the decision ``score >= threshold`` held ``hold_s`` seconds
    (`redlight.held`) within each episode; frames of an episode must come in order."""
    steps = rl.hold_steps(hold_s, dt)
    pred = np.asarray(scores, np.float64) >= threshold
    ep = np.asarray(episodes)
    out = np.zeros_like(pred)
    for e in np.unique(ep):
        m = ep == e
        out[m] = rl.held(pred[m], steps)
    per = per_style_metrics(labels, out.astype(np.float64), styles)
    return {"hold_s": float(hold_s), "steps": steps, "threshold": float(threshold),
            "styles": per, "f1": per["all"]["f1"], "f1_near": (per["near"] or {}).get("f1"),
            "f1_far": (per["far"] or {}).get("f1")}


def evaluate(ckpt, data, split: str = "val", frames: int = 0, batch_size: int = 8,
             examples: int = 4, out=None, device=None, progress: bool = True,
             holds=None) -> dict:
    from bevkit.data.dataset import BevDataset, read_meta
    from bevkit.train import redlight as T
    from bevkit.train.supervised import read_record, val_subset

    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    folder, _ = read_record(ckpt, "redlight")
    meta = read_meta(Path(data))
    model, rec = T.load(folder, meta, device=device)
    cfg = model.cfg
    ds = BevDataset(data, split, preset=rec["preset"], fields=("cameras", "red_light"),
                    cameras=cfg.cameras, camera_size=cfg.camera_size,
                    fast_decode=True)
    if len(ds) == 0:
        raise BevkitError(f"{data}: the {split} split is empty")
    idx = val_subset(len(ds), frames)
    if holds is None:
        holds = [T.hold_of(rec)] if T.hold_of(rec) > 0 else []
    elif frames:
        raise BevkitError("a red hold is measured over whole episodes: drop --frames (or "
                          "--hold-s) to evaluate it")
    style_of = {t: light_style(t) for t in set(ds.ep_town)}
    episodes = [ds.locate(i)[0] for i in idx]
    towns = [ds.ep_town[e] for e in episodes]
    styles = np.array([style_of[t] for t in towns])
    y, s = T.score(model, ds, idx, batch_size, device, desc=f"eval redlight {folder.name}",
                   progress=progress)
    per = per_style_metrics(y, s, styles)
    held = []
    if holds and not frames:
        dt = float(meta.get("dt", 0.1))
        held = [held_metrics(y, s, styles, episodes, T.threshold_of(rec), h, dt) for h in holds]
    calibrated = None
    calib = rec.get("calibration") or {}
    t = calib.get("threshold", rec.get("threshold"))    # older records: only ``threshold``
    if t is not None:
        cal = per_style_metrics(y, s, styles, float(t))
        calibrated = {"threshold": float(t), "calibration": rec.get("calibration"),
                      "applied": bool(calib.get("applied", T.threshold_of(rec) == float(t))),
                      "styles": cal,
                      "f1": cal["all"]["f1"], "f1_near": (cal["near"] or {}).get("f1"),
                      "f1_far": (cal["far"] or {}).get("f1")}
    balance = None
    train_data = rec.get("dataset")          # a folder, or a list of them
    for roots in (train_data, data):         # the train split of the training dataset(s)
        roots = [roots] if isinstance(roots, (str, Path)) else list(roots or [])
        if roots and all((Path(r) / "episodes.parquet").exists() for r in roots):
            try:
                balance = T.train_balance(roots)
                balance["dataset"] = str(roots[0]) if len(roots) == 1 else list(map(str, roots))
            except Exception:  # noqa: BLE001  (a moved dataset only loses this line)
                balance = None
            break
    result = {"ckpt": str(folder), "data": str(data), "split": split, "frames": len(idx),
              "frames_in_split": len(ds), "threshold": 0.5,
              "closed_loop_threshold": T.threshold_of(rec),
              "closed_loop_hold_s": T.hold_of(rec), "held": held, "styles": per,
              "f1": per["all"]["f1"], "f1_near": (per["near"] or {}).get("f1"),
              "f1_far": (per["far"] or {}).get("f1"), "calibrated": calibrated,
              "towns": {t: int(sum(1 for x in towns if x == t)) for t in sorted(set(towns))},
              "style_of_town": style_of, "train_balance": balance,
              "train_step": rec.get("step"), "dataset_fingerprint": rec.get("dataset_fingerprint"),
              "model_spec": rec.get("model_spec")}
    result["table"] = table(result)

    out = Path(out) if out else folder
    out.mkdir(parents=True, exist_ok=True)
    stem = f"redlight_{split}"
    if examples > 0:
        used = T.threshold_of(rec)             # the closed loop's threshold
        pred = s >= used
        show = [int(k) for k in val_subset(len(idx), examples)]
        fn = [int(k) for k in np.flatnonzero((y == 1) & ~pred) if k not in show]
        fp = [int(k) for k in np.flatnonzero((y == 0) & pred) if k not in show]
        pos = [int(k) for k in np.flatnonzero(y == 1) if k not in show]
        k_wrong = max(1, examples // 2)
        fn = [fn[i] for i in val_subset(len(fn), k_wrong)] if fn else []    # spread over
        fp = [fp[i] for i in val_subset(len(fp), k_wrong)] if fp else []    # the split
        picks = show + fn + fp
        if not fn and not fp and pos:          # all right: show a red-light frame instead
            picks.append(pos[len(pos) // 2])
        rows = []
        for k in picks:
            item = ds[idx[k]]
            e, fr = ds.locate(idx[k])
            kind = "FN" if k in fn else ("FP" if k in fp else "")
            cap = f"{kind} {ds.ep_town[e]} ep {int(ds.ep_id[e])} f {fr}".strip()
            side_by_side = torch.cat(list(item["cameras"]), dim=-1)     # the model's cameras
            rows.append((side_by_side.permute(1, 2, 0).numpy(), y[k], float(s[k]), cap))
        scale = max(1, 320 // cfg.image_width)
        cv2.imwrite(str(out / f"{stem}.png"), example_figure(rows, scale, used))
    write_outputs(out, stem, result)
    return result


def evaluate_command(args) -> dict:
    torch.set_num_threads(max(1, args.threads))
    return evaluate(args.ckpt, args.data, args.split, args.frames, args.batch_size,
                    args.examples, args.out, args.device, holds=getattr(args, "hold_s", None))


__all__ = ["evaluate", "evaluate_command", "per_style_metrics", "light_style", "table",
           "example_figure", "held_metrics", "STYLES"]
