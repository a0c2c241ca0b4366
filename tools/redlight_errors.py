"""Where the red-light classifier errs (issue 6 diagnosis): its val-split errors by light style,
split by the frame's place in its episode's red-light label sequence and by the ego's speed.

    python tools/redlight_errors.py --ckpt checkpoints/redlight-cpu --data datasets/cpu [--json]
    python tools/redlight_errors.py --calibration     # the checkpoint's held-out calibration episodes

Each val frame gets a context from its episode's label sequence (read with plain pyarrow):
- positives: ``onset`` (the first 10 frames, 1 s, of a red-light stretch), ``stopped`` (later
  frames with speed < 0.5 m/s: waiting at the line), ``moving`` (the rest);
- negatives: ``before`` (within 10 frames before a stretch starts: approaching the zone),
  ``after`` (within 10 frames after one ends: the light turned green or the ego left the zone),
  ``stopped`` (elsewhere, speed < 0.5 m/s), ``moving`` (the rest).
It also prints each light style's metrics (precision, recall, F1, AUROC, confusion, as
`bevkit eval redlight`), so one scoring pass of a large split gives both. Errors at the
threshold the closed loop uses (the checkpoint's decision threshold, or
``--threshold``) are counted per context, and per episode (town, weather, red-light frames,
errors, F1, the mean score of its red-light frames: one stop the model cannot see, in fog or
at night, shows there as a low mean). ``--episodes`` or ``--calibration`` (the train episodes
the checkpoint's threshold calibration held out) narrow the split to some episodes. Errors
bunched at ``onset``/``before`` are the label's 8 m boundary, which an image shows only as a
small change of scale; ``stopped`` misses are lamps out of view at the line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads

EDGE = 10               # frames (1 s at 10 Hz) on either side of a label change
STOPPED_MPS = 0.5


def label_context(red: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Per frame of one episode, the context name of the module docstring."""
    red = np.asarray(red).astype(bool)
    prev = np.concatenate([[False], red[:-1]])
    starts = np.flatnonzero(red & ~prev)          # first frame of each red stretch
    ends = np.flatnonzero(~red & prev)            # first frame after each stretch
    ctx = np.empty(len(red), object)
    for i in range(len(red)):
        stopped = speed[i] < STOPPED_MPS
        if red[i]:
            onset = i - starts[starts <= i].max() < EDGE
            ctx[i] = "onset" if onset else ("stopped" if stopped else "moving")
        elif np.any((starts > i) & (starts - i <= EDGE)):
            ctx[i] = "before"
        elif np.any((ends <= i) & (i - ends < EDGE)):
            ctx[i] = "after"
        else:
            ctx[i] = "stopped" if stopped else "moving"
    return ctx


def main(argv=None) -> dict:
    import torch
    from bevkit.data.dataset import BevDataset, read_episodes, read_meta
    from bevkit.eval.redlight import light_style
    from bevkit.models import redlight as rl
    from bevkit.train import redlight as T
    from bevkit.train.supervised import read_record

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", default="checkpoints/redlight-cpu")
    ap.add_argument("--data", default="datasets/cpu")
    ap.add_argument("--split", default="val")
    ap.add_argument("--episodes", help="comma-separated episode ids of the split (default: all)")
    ap.add_argument("--calibration", action="store_true",
                    help="the train episodes the checkpoint's threshold calibration held out")
    ap.add_argument("--threshold", type=float, default=None,
                    help="decision threshold (default: the checkpoint's)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    folder, _ = read_record(a.ckpt, "redlight")
    model, rec = T.load(folder, read_meta(Path(a.data)))
    cfg = model.cfg
    episodes = [int(e) for e in a.episodes.split(",")] if a.episodes else None
    if a.calibration:
        held = (rec.get("calibration") or {}).get("episodes")
        if not isinstance(held, list):
            raise SystemExit(f"{folder}: its calibration held out no episodes ({held!r})")
        a.split, episodes = "train", held
    ds = BevDataset(a.data, a.split, preset=rec["preset"], fields=("cameras", "red_light"),
                    cameras=cfg.cameras, camera_size=cfg.camera_size,
                    fast_decode=True, episodes=episodes)
    idx = np.arange(len(ds))
    y, s = T.score(model, ds, idx, 16, "cpu", desc="score", progress=True)
    thr = T.threshold_of(rec) if a.threshold is None else a.threshold
    # the split's episodes only, each frame's context from its episode's label sequence
    table = pads.dataset(Path(a.data) / "data", format="parquet").to_table(
        columns=["episode_id", "frame", "speed", "red_light"],
        filter=pads.field("episode_id").isin([int(e) for e in ds.ep_id]))
    cols = {k: table[k].to_numpy() for k in ("episode_id", "frame", "speed", "red_light")}
    ctx_of = {}
    for ep in np.unique(cols["episode_id"]):
        m = np.flatnonzero(cols["episode_id"] == ep)
        m = m[np.argsort(cols["frame"][m])]
        ctx_of[int(ep)] = label_context(cols["red_light"][m], cols["speed"][m])
    style_of = {t: light_style(t) for t in set(ds.ep_town)}
    rows = {"near": {}, "far": {}}         # style -> "red CONTEXT" -> [frames, errors]
    ep_of = np.empty(len(idx), int)
    styles = np.empty(len(idx), object)
    for i in idx:
        e, f = ds.locate(int(i))
        ep_of[i], styles[i] = int(ds.ep_id[e]), style_of[ds.ep_town[e]]
        label = bool(y[i])
        key = ("red " if label else "not red ") + ctx_of[ep_of[i]][f]
        r = rows[styles[i]].setdefault(key, [0, 0])
        r[0] += 1
        r[1] += int(bool(s[i] >= thr) != label)
    eps = read_episodes(Path(a.data)).select(["episode_id", "town", "weather_start"]).to_pylist()
    per_episode = []
    for ep in eps:
        m = ep_of == ep["episode_id"]
        if not m.any():
            continue
        pos = y[m] > 0
        per_episode.append({
            "episode": ep["episode_id"], "town": ep["town"],
            "weather": json.loads(ep["weather_start"]).get("name"), "frames": int(m.sum()),
            "red_frames": int(pos.sum()), "errors": int(((s[m] >= thr) != pos).sum()),
            "f1": round(rl.metrics(y[m], s[m], thr)["f1"], 3) if pos.any() else None,
            "mean_score_red": round(float(s[m][pos].mean()), 3) if pos.any() else None})
    summary = {style: rl.metrics(y[styles == style], s[styles == style], thr)
               for style in ("near", "far") if (styles == style).any()}
    out = {"ckpt": str(a.ckpt), "threshold": thr, "split": a.split, "frames": int(len(idx)),
           "metrics": summary,
           "styles": {style: {k: {"frames": n, "errors": err, "error_rate": round(err / n, 3)}
                              for k, (n, err) in sorted(r.items())}
                      for style, r in rows.items()},
           "episodes": per_episode}
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"threshold {thr:.3f}, {len(idx)} {a.split} frames")
        for style, m in summary.items():
            print(f"{style}-side: {m['n']} frames, {m['n_pos']} red; precision "
                  f"{m['precision']:.3f} recall {m['recall']:.3f} F1 {m['f1']:.3f} AUROC "
                  f"{'-' if m['auroc'] is None else format(m['auroc'], '.3f')}; confusion "
                  f"{m['confusion']}")
        for style, by_context in out["styles"].items():
            print(f"\n{style}-side lights\n| context | frames | errors | error rate |\n"
                  "|---|---|---|---|")
            for k, v in by_context.items():
                print(f"| {k} | {v['frames']} | {v['errors']} | {v['error_rate']:.3f} |")
        print("\n| episode | town | weather | frames | red-light frames | errors | F1 | mean "
              "score, red frames |\n|---|---|---|---|---|---|---|---|")
        f = (lambda v: "-" if v is None else f"{v:.3f}")
        for r in per_episode:
            print(f"| {r['episode']} | {r['town']} | {r['weather']} | {r['frames']} | "
                  f"{r['red_frames']} | {r['errors']} | {f(r['f1'])} | "
                  f"{f(r['mean_score_red'])} |")
    return out


if __name__ == "__main__":
    main()
