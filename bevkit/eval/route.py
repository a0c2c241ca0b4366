"""`bevkit eval route`: route IoU of a route-transformer run on a dataset split (SPEC 14).

IoU of the route mask at threshold 0.5, summed over every pixel of every evaluated frame (not a
mean of per-frame IoUs; `bevkit.eval.iou.IoUStats`), reported for all frames and separately for
junction and non-junction frames.

Junction frames (reproducible offline from the recorded data and the deterministic towns): a
frame is a *junction frame* when the area of any junction of its episode's town -- the disc of
`Junction.radius` around `Junction.centre` (`bevkit.sim.town`; every non-bend node: signalised,
yield and roundabout junctions) -- overlaps the part of the BEV ahead of the ego, i.e. the
rectangle x in [0, 30.4] m, |y| <= 19.2 m of the ego frame (the SPEC 7 area less the 8 m behind).
The ego pose is the recorded one (columns ``ego_x, ego_y, ego_yaw``; the town is the episode's,
`episodes.parquet`). Those frames are where the route can branch inside the model's view; the
others are straight roads and bends, where it only follows the road.

Inputs: by default the ground-truth road and lane layers. With ``--masks-from SIMPLEBEV_RUN``
they are that SimpleBEV run's predictions from the dataset's three cameras (the run must predict
both road and lane; its probabilities are thresholded at 0.5 to binary masks, the channels picked
by name, and resampled to the route model's BEV size if it differs); the targets stay the
ground-truth route.

Writes into ``--out`` (default: the run folder) ``route_<split>.json``, ``route_<split>.md`` (the
table) and ``route_<split>.png`` (rows of: road+lane input with the waypoints drawn, ground-truth
route, predicted route; evenly spaced frames, then the worst-IoU ones). With ``--masks-from``
the names carry a ``_predmasks`` suffix so the ground-truth evaluation is not overwritten.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from bevkit.train.supervised import write_outputs
import torch.nn.functional as F

from bevkit import BevkitError
from bevkit.eval.iou import IoUStats
from bevkit.geometry import BEV_AREA_M, BEV_BEHIND_M, BevGrid

AHEAD_M = BEV_AREA_M - BEV_BEHIND_M          # 30.4 m
HALF_WIDTH_M = BEV_AREA_M / 2                # 19.2 m
SUBSETS = ("all", "junction", "non_junction")


# -------------------------------------------------------------------------------------------------
# junction frames
# -------------------------------------------------------------------------------------------------
def junction_discs(town_name: str) -> np.ndarray:
    """(J, 3) centre x, centre y, radius of the junctions of a town."""
    from bevkit.sim.layouts import get_town
    town = get_town(town_name)
    return np.array([[j.centre[0], j.centre[1], j.radius] for j in town.junctions],
                    np.float64).reshape(-1, 3)


def near_junction(xy: np.ndarray, yaw: np.ndarray, discs: np.ndarray) -> np.ndarray:
    """Per pose (N, 2) / (N,): does any junction disc overlap the BEV area ahead of the ego?"""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    if len(discs) == 0 or len(xy) == 0:
        return np.zeros(len(xy), bool)
    d = discs[None, :, :2] - xy[:, None, :]                                  # (N, J, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    ex, ey = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]    # ego frame
    gx = np.maximum(0.0, np.maximum(0.0 - ex, ex - AHEAD_M))                 # gap to the box
    gy = np.maximum(0.0, np.abs(ey) - HALF_WIDTH_M)
    return (np.hypot(gx, gy) <= discs[None, :, 2]).any(1)


def junction_frames(ds) -> np.ndarray:
    """bool (len(ds),): the junction-frame flag of every frame of a `BevDataset`, in its order."""
    import pyarrow.parquet as pq
    out = np.zeros(len(ds), bool)
    tables, discs = {}, {}
    for e in range(len(ds.ep_id)):
        s = int(ds.ep_shard[e])
        if s not in tables:
            tables[s] = pq.read_table(ds.root / ds.shards[s],
                                      columns=["episode_id", "frame", "ego_x", "ego_y", "ego_yaw"])
        t = tables[s]
        a, n = int(ds.ep_row[e]), int(ds.ep_frames[e])
        eid = t.column("episode_id").to_numpy()[a:a + n]
        if n and (eid != ds.ep_id[e]).any():
            raise BevkitError(f"{ds.root / ds.shards[s]}: rows {a}-{a + n} are not episode "
                              f"{ds.ep_id[e]}; run bevkit dataset validate")
        xy = np.stack([t.column("ego_x").to_numpy()[a:a + n],
                       t.column("ego_y").to_numpy()[a:a + n]], -1)
        yaw = t.column("ego_yaw").to_numpy()[a:a + n]
        town = ds.ep_town[e]
        if town not in discs:
            discs[town] = junction_discs(town)
        out[ds.ep_start[e]:ds.ep_start[e] + n] = near_junction(xy, yaw, discs[town])
    return out


# -------------------------------------------------------------------------------------------------
# figure and table
# -------------------------------------------------------------------------------------------------
def _panel(masks_rl: np.ndarray, route: np.ndarray | None, scale: int) -> np.ndarray:
    """BGR panel: road grey, lane white, and (optionally) a route mask in green on top."""
    S = masks_rl.shape[-1]
    img = np.full((S, S, 3), 20, np.uint8)
    img[masks_rl[0] > 0.5] = (90, 90, 90)
    if route is not None:
        img[route > 0.5] = (60, 190, 60)
    img[masks_rl[1] > 0.5] = (255, 255, 255)
    return cv2.resize(img, (S * scale, S * scale), interpolation=cv2.INTER_NEAREST)


def example_figure(rows, px_per_m: float) -> np.ndarray:
    """rows: [(masks (2, S, S), waypoints (5, 2), gt (S, S), prob (S, S), caption)] -> BGR:
    input with waypoints | ground truth | prediction, a row per frame."""
    S = rows[0][0].shape[-1]
    scale = max(1, 192 // S)
    grid = BevGrid(S, px_per_m)
    gap = np.full((S * scale, 4, 3), 255, np.uint8)
    out = []
    for masks, wp, gt, prob, caption in rows:
        a = _panel(masks, None, scale)
        u0, v0 = grid.origin_uv                      # the ego: a small arrow, heading up
        tip = (int(round((u0 + 0.5) * scale)), int(round((v0 + 0.5) * scale)))
        cv2.fillConvexPoly(a, np.array([[tip[0], tip[1] - 8], [tip[0] - 5, tip[1] + 5],
                                        [tip[0] + 5, tip[1] + 5]], np.int32), (255, 170, 0))
        uv = grid.ego_to_px(np.asarray(wp, np.float64))
        for k, (u, v) in enumerate(uv):
            p = (int(round((u + 0.5) * scale)), int(round((v + 0.5) * scale)))
            if 0 <= p[0] < S * scale and 0 <= p[1] < S * scale:
                cv2.circle(a, p, 4, (0, 140, 255), -1, cv2.LINE_AA)
                cv2.putText(a, str(k + 1), (p[0] + 5, p[1] - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                            (0, 140, 255), 1, cv2.LINE_AA)
        b = _panel(masks, gt, scale)
        c = _panel(masks, prob, scale)
        cv2.putText(c, caption, (4, S * scale - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 255, 255), 1, cv2.LINE_AA)
        out.append(np.concatenate([a, gap, b, gap, c], 1))
        out.append(np.full((4, out[-1].shape[1], 3), 255, np.uint8))
    out = out[:-1]
    head = np.full((22, out[0].shape[1], 3), 255, np.uint8)
    for k, text in enumerate(("road + lane + waypoints", "ground-truth route", "prediction")):
        cv2.putText(head, text, (k * (S * scale + 4) + 4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head] + out, 0)


def table(result: dict) -> str:
    f = (lambda v: "n/a" if v is None else f"{v:.3f}")
    s = result["subsets"]
    lines = [f"Route transformer `{result['ckpt']}`, `{result['data']}` {result['split']} split, "
             "route IoU at 0.5 summed over the frames (junction frame: a junction area overlaps "
             "the BEV ahead of the ego)",
             "",
             "| input masks | IoU all | IoU junction | IoU non-junction | frames | junction "
             "frames | non-junction frames |",
             "|---|---|---|---|---|---|---|",
             f"| {result['inputs']} | {f(s['all']['iou'])} | {f(s['junction']['iou'])} | "
             f"{f(s['non_junction']['iou'])} | {s['all']['frames']} | "
             f"{s['junction']['frames']} | {s['non_junction']['frames']} |"]
    a = s["all"]
    lines += ["", f"All frames: precision {f(a['precision'])}, recall {f(a['recall'])}, best "
              f"threshold {a['best_threshold']:.2f} (IoU {f(a['best_iou'])}); mean per-frame IoU "
              f"{f(result['mean_frame_iou'])}."]
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------------------------
# evaluation
# -------------------------------------------------------------------------------------------------
def load_mask_model(run, meta, device):
    """The SimpleBEV run of ``--masks-from`` and the indices of its road and lane channels."""
    from bevkit.train import simplebev as T
    from bevkit.train.supervised import read_record
    folder, rec = read_record(run, "simplebev")
    classes = list(rec.get("model_spec", {}).get("classes", []))
    missing = [c for c in ("road", "lane") if c not in classes]
    if missing:
        raise BevkitError(f"--masks-from {folder}: the SimpleBEV run predicts {classes}, not "
                          f"{' and '.join(missing)}; the route model needs road and lane masks "
                          "(train one with --classes road,lane)")
    model, rec = T.load(folder, meta, device=device)
    return model, rec, [classes.index("road"), classes.index("lane")]


def evaluate(ckpt, data, split: str = "val", frames: int = 0, batch_size: int = 8,
             examples: int = 4, out=None, device=None, masks_from=None,
             progress: bool = True, ego_shift_m: float = 0.0) -> dict:
    """Route IoU of run ``ckpt`` on a split of ``data``. ``ego_shift_m`` > 0 evaluates every frame
    as seen from an ego moved that far sideways (whole BEV pixels; left on even frames, right on
    odd ones; `bevkit.train.route.ego_shift`), the states a lane off the route that the
    autopilot's data lacks; with ground-truth masks only."""
    from tqdm import tqdm
    from torch.utils.data import DataLoader, Subset
    from bevkit.data.dataset import BevDataset, read_meta
    from bevkit.train import route as R
    from bevkit.train.supervised import read_record, val_subset

    if ego_shift_m < 0 or (ego_shift_m > 0 and masks_from):
        raise BevkitError("--ego-shift takes a distance in metres >= 0, with ground-truth masks "
                          "(not with --masks-from)")
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    folder, _ = read_record(ckpt, "route")
    meta = read_meta(Path(data))
    model, rec = R.load(folder, meta, device=device)
    S = model.cfg.bev_px
    fields = ("masks", "targets")
    kw = {}
    seg = None
    if masks_from:
        seg, seg_rec, seg_ch = load_mask_model(masks_from, meta, device)
        fields += ("cameras",)
        kw = {"camera_size": (seg.cfg.image_width, seg.cfg.image_height), "fast_decode": True}
    ds = BevDataset(data, split, preset=rec["preset"], fields=fields, mask_classes=R.MASK_CLASSES,
                    bev_size=S, **kw)
    if len(ds) == 0:
        raise BevkitError(f"{data}: the {split} split is empty")
    idx = val_subset(len(ds), frames)
    junction = junction_frames(ds)
    shift_px = int(round(ego_shift_m * model.cfg.px_per_m))
    shift_m = shift_px / model.cfg.px_per_m        # the distance actually applied

    @torch.no_grad()
    def predict(batch, positions):
        if shift_px:                # left on even positions, right on odd ones
            sign = 1 - 2 * (torch.as_tensor(positions) % 2)
            masks, wp = R.ego_shift(batch["masks"], batch["targets"], sign * shift_px,
                                    model.cfg.px_per_m)
            batch = {**batch, "masks": masks, "targets": wp}
        target = batch["masks"][:, 2:3].to(device)
        if seg is None:
            inputs = batch["masks"][:, :2].to(device)
        else:
            prob = torch.sigmoid(seg(batch["cameras"].to(device).float() / 255.0))[:, seg_ch]
            if prob.shape[-1] != S:
                prob = F.interpolate(prob, size=(S, S), mode="bilinear", align_corners=False)
            inputs = (prob >= 0.5).float()
        wp = batch["targets"].to(device)
        return inputs, wp, target, model(inputs, wp)

    stats = {k: IoUStats(["route"]) for k in SUBSETS}
    frame_iou = np.full(len(idx), np.nan)
    pos = 0
    loader = DataLoader(Subset(ds, idx), batch_size=batch_size)
    for batch in tqdm(loader, desc=f"eval route {folder.name}", unit="batch",
                      disable=not progress):
        n = batch["masks"].shape[0]
        _, _, target, logits = predict(batch, list(range(pos, pos + n)))
        j = torch.from_numpy(junction[idx[pos:pos + n]]).to(device)
        stats["all"].update(logits, target)
        if j.any():
            stats["junction"].update(logits[j], target[j])
        if (~j).any():
            stats["non_junction"].update(logits[~j], target[~j])
        pred, gt = torch.sigmoid(logits) >= 0.5, target > 0.5
        inter = (pred & gt).sum(dim=(1, 2, 3)).cpu().numpy()
        union = (pred | gt).sum(dim=(1, 2, 3)).cpu().numpy()
        frame_iou[pos:pos + n] = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
        pos += n

    subsets = {}
    for k in SUBSETS:
        r = stats[k].result()
        c = r["classes"]["route"]
        subsets[k] = {"iou": c["iou"], "precision": c["precision"], "recall": c["recall"],
                      "best_threshold": c["best_threshold"], "best_iou": c["best_iou"],
                      "frames": r["frames"], "gt_pixels": c["gt_pixels"]}
    inputs = "ground truth" if seg is None else f"SimpleBEV {Path(masks_from).name}"
    if shift_px:
        inputs += f", ego shifted +-{shift_m:g} m"
    result = {"ckpt": str(folder), "data": str(data), "split": split, "inputs": inputs,
              "masks_from": None if seg is None else str(masks_from),
              "ego_shift_m": shift_m,
              "frames": len(idx), "frames_in_split": len(ds),
              "iou": subsets["all"]["iou"], "iou_junction": subsets["junction"]["iou"],
              "iou_non_junction": subsets["non_junction"]["iou"], "subsets": subsets,
              "mean_frame_iou": (float(np.nanmean(frame_iou))
                                 if np.isfinite(frame_iou).any() else None),
              "junction_rule": "a junction disc (centre, radius) of the episode's town overlaps "
                               f"x in [0, {AHEAD_M:g}] m, |y| <= {HALF_WIDTH_M:g} m of the ego "
                               "frame (recorded ego pose)",
              "train_step": rec.get("step"), "dataset_fingerprint": rec.get("dataset_fingerprint"),
              "model_spec": rec.get("model_spec")}
    result["table"] = table(result)

    out = Path(out) if out else folder
    out.mkdir(parents=True, exist_ok=True)
    stem = (f"route_{split}" + ("" if seg is None else "_predmasks")
            + (f"_shift{shift_m:g}m" if shift_px else ""))
    if examples > 0:
        show = [int(k) for k in val_subset(len(idx), examples)]
        finite = np.flatnonzero(np.isfinite(frame_iou))
        worst = finite[np.argsort(frame_iou[finite], kind="stable")]
        chosen = []                 # the worst frames, at least 50 frames apart
        for k in worst:
            if len(chosen) >= max(1, examples // 2):
                break
            if k not in show and all(abs(int(k) - c) >= 50 for c in chosen):
                chosen.append(int(k))
        worst = chosen
        rows = []
        picks = show + worst
        batch = torch.utils.data.default_collate([ds[idx[k]] for k in picks])
        inputs, wp, target, logits = predict(batch, picks)
        prob = torch.sigmoid(logits)
        for b, k in enumerate(picks):
            tag = "worst" if k in worst else "frame"
            e, fr = ds.locate(idx[k])
            cap = (f"{tag} ep {int(ds.ep_id[e])} f {fr} IoU "
                   f"{'n/a' if np.isnan(frame_iou[k]) else f'{frame_iou[k]:.2f}'}"
                   f"{' J' if junction[idx[k]] else ''}")
            rows.append((inputs[b].cpu().numpy(), wp[b].cpu().numpy(),
                         target[b, 0].cpu().numpy(), prob[b, 0].cpu().numpy(), cap))
        cv2.imwrite(str(out / f"{stem}.png"), example_figure(rows, model.cfg.px_per_m))
    write_outputs(out, stem, result)
    return result


def evaluate_command(args) -> dict:
    torch.set_num_threads(max(1, args.threads))
    return evaluate(args.ckpt, args.data, args.split, args.frames, args.batch_size,
                    args.examples, args.out, args.device, getattr(args, "masks_from", None),
                    ego_shift_m=getattr(args, "ego_shift", None) or 0.0)


__all__ = ["evaluate", "evaluate_command", "table", "junction_frames", "near_junction",
           "junction_discs", "example_figure", "load_mask_model"]
