"""Which traffic light each red stop of a dataset belongs to, and whether the classifier's
training data holds a red stop at the same light (issue 6 diagnosis).

    python tools/redlight_stops.py --data datasets/cpu-far-test --train-data datasets/cpu-x3 \
        [--errors errors.json] [--json]

A *stop* is one stretch of consecutive ``red_light`` frames of an episode. Its light is the one
whose stop zone holds the ego at the stretch's middle frame (the zone polygons of the episode's
town, `bevkit.sim.town.Town.stop_zones`; the label's own rule, so a stretch always lies in a
zone). ``--train-data`` counts the stops of that dataset's train split per (town, light), so each
stop says how many training stops its light has. ``--errors`` joins the JSON of
`tools/redlight_errors.py` on the same data (its per-episode red frames and errors) and sums the
recall of the episodes whose stops are all at lights seen in training against those all at
unseen ones (episodes with both are left out of the sums). Near-side towns are included; pass
``--far-only`` for Town03-06 alone. ``--lamps`` projects the red lamp of each stop's light
(`bevkit.render.scene.red_lamp_centres`) into the recorded front camera at every red frame and
sums where it lies per light style: pixel percentiles and the share inside ``--crop`` (default
the cpu preset's far-side crop box), which is how that box can be checked against real stops.
Plain pyarrow reads, no model.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads
import pyarrow.parquet as pq


def stretches(red) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in ``red``."""
    red = np.asarray(red, bool)
    starts = np.flatnonzero(red & ~np.r_[False, red[:-1]])
    ends = np.flatnonzero(red & ~np.r_[red[1:], False])
    return [(int(a), int(b)) for a, b in zip(starts, ends)]


def lights_at(town, xy) -> list[int]:
    """The lights whose stop zones hold the point ``xy`` (sorted)."""
    from bevkit.sim.infractions import point_in_quads
    inside = np.flatnonzero(point_in_quads(np.asarray(xy, float), town.stop_zones))
    return sorted({int(town.stop_zone_light[z]) for z in inside})


def stops(root, split: str | None = None, far_only: bool = False) -> list[dict]:
    """Every red stop of the dataset's ``split`` ('train', 'val'; None: all)."""
    from bevkit.eval.redlight import light_style
    from bevkit.sim.layouts import get_town
    root = Path(root)
    eps = pq.read_table(root / "episodes.parquet",
                        columns=["episode_id", "town", "split", "weather_start"]).to_pylist()
    frames = pads.dataset(root / "data", format="parquet").to_table(
        columns=["episode_id", "frame", "ego_x", "ego_y", "ego_yaw", "red_light"])
    cols = {k: frames[k].to_numpy() for k in frames.column_names}
    order = np.lexsort((cols["frame"], cols["episode_id"]))      # by episode, then frame
    ids, first = np.unique(cols["episode_id"][order], return_index=True)
    rows_of = dict(zip(ids.tolist(), np.split(order, first[1:])))
    out = []
    for e in eps:
        if (split and e["split"] != split) or (far_only and light_style(e["town"]) != "far"):
            continue
        m = rows_of.get(e["episode_id"], np.zeros(0, int))
        town = get_town(e["town"])
        for a, b in stretches(cols["red_light"][m]):
            mid = m[(a + b) // 2]
            out.append({"episode": int(e["episode_id"]), "town": e["town"],
                        "weather": json.loads(e["weather_start"]).get("name"),
                        "first_frame": int(cols["frame"][m[a]]), "frames": b - a + 1,
                        "lights": lights_at(town, (cols["ego_x"][mid], cols["ego_y"][mid])),
                        "pose": np.stack([cols["ego_x"][m[a:b + 1]], cols["ego_y"][m[a:b + 1]],
                                          cols["ego_yaw"][m[a:b + 1]]], 1)})
    return out


def lamp_pixels(cam, rows: list[dict]) -> None:
    """Add each stop's red-lamp pixels in the `Camera` ``cam`` (a recorded calibration):
    ``lamp_uv`` (frames, 2), NaN where the lamp is behind the camera; a stop at several lights
    uses the first."""
    from bevkit.render.scene import red_lamp_centres
    from bevkit.sim.layouts import get_town
    for s in rows:
        lamp = red_lamp_centres(get_town(s["town"]))[s["lights"][0]]
        uv = np.full((len(s["pose"]), 2), np.nan)
        for k, (x, y, yaw) in enumerate(s["pose"]):
            p, depth = cam.project_world(lamp[None], (x, y), float(yaw))
            uv[k] = p[0] if depth[0] > 0 else np.nan
        s["lamp_uv"] = uv


def lamp_summary(rows: list[dict], crop, width: int, height: int) -> dict:
    """Per light style: red frames, pixel percentiles (1, 5, 50, 95, 99) of the lamp's u and v,
    the share in the image and in the crop box ``crop`` = (x0, y0, w, h) as fractions, taken as
    the pixels the model cuts (`bevkit.models.redlight.crop_pixels`)."""
    from bevkit.eval.redlight import light_style
    from bevkit.models.redlight import crop_pixels
    c0, r0, c1, r1 = crop_pixels((None, *crop), width, height)
    box = (c0 - 0.5, r0 - 0.5, c1 - 0.5, r1 - 0.5)          # pixel centres at integers
    out = {}
    for style in ("near", "far"):
        uv = [s["lamp_uv"] for s in rows if light_style(s["town"]) == style]
        if not uv:
            continue
        uv = np.concatenate(uv)
        ok = np.isfinite(uv).all(1)
        u, v = uv[ok, 0], uv[ok, 1]
        img = (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
        inb = (u >= box[0]) & (u <= box[2]) & (v >= box[1]) & (v <= box[3])
        q = [1, 5, 50, 95, 99]
        out[style] = {"red_frames": int(len(uv)),
                      "u_percentiles": dict(zip(map(str, q), np.round(np.percentile(u[img], q), 1)
                                                .tolist())) if img.any() else None,
                      "v_percentiles": dict(zip(map(str, q), np.round(np.percentile(v[img], q), 1)
                                                .tolist())) if img.any() else None,
                      "in_image": round(float(img.sum()) / len(uv), 4),
                      "in_crop": round(float(inb.sum()) / len(uv), 4),
                      "crop_px": [round(b, 1) for b in box]}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="the dataset whose stops to list")
    ap.add_argument("--split", default=None, help="train or val (default: all episodes)")
    ap.add_argument("--train-data", help="count the stops of this dataset's train split per light")
    ap.add_argument("--errors", help="JSON of tools/redlight_errors.py on --data")
    ap.add_argument("--far-only", action="store_true", help="Town03-06 only")
    ap.add_argument("--lamps", action="store_true",
                    help="where the red lamp lies in the front camera at the red frames")
    ap.add_argument("--crop", default=None,
                    help="x0,y0,w,h of the front image (fractions) to test --lamps against "
                         "(default: the cpu preset's far-side crop)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    rows = stops(a.data, a.split, a.far_only)
    seen = Counter()
    if a.train_data:
        seen = Counter((s["town"], tuple(s["lights"])) for s in stops(a.train_data, "train",
                                                                       a.far_only))
    for s in rows:
        s["train_stops_at_light"] = seen[(s["town"], tuple(s["lights"]))] if a.train_data else None
    out = {"data": a.data, "train_data": a.train_data, "stops": rows,
           "distinct_lights": len({(s["town"], tuple(s["lights"])) for s in rows})}
    if a.lamps:
        from bevkit.data.dataset import read_meta
        from bevkit.models.redlight import FAR_LIGHT_CROP
        crop = [float(v) for v in a.crop.split(",")] if a.crop else FAR_LIGHT_CROP[1:]
        if len(crop) != 4:
            raise SystemExit(f"--crop takes x0,y0,w,h (fractions of the image), got '{a.crop}'")
        from bevkit.render.camera import CameraRig
        cams = read_meta(Path(a.data))["cameras"]
        lamp_pixels(CameraRig.from_dict(cams["calibration"])["cam_front"], rows)
        out["lamps"] = lamp_summary(rows, crop, int(cams["width"]), int(cams["height"]))
        out["lamps"]["crop"] = crop
        for s in rows:
            uv = s["lamp_uv"][np.isfinite(s["lamp_uv"]).all(1)]
            s["lamp_u_range"] = [round(float(uv[:, 0].min()), 1),
                                 round(float(uv[:, 0].max()), 1)] if len(uv) else None
    for s in rows:                       # per-frame arrays stay out of the printed record
        s.pop("pose", None)
        s.pop("lamp_uv", None)
    if a.train_data:
        out["train_stops"] = sum(seen.values())
        out["train_distinct_lights"] = len(seen)
    if a.errors and a.train_data:
        per_ep = {e["episode"]: e for e in json.loads(Path(a.errors).read_text())["episodes"]}
        groups: dict[int, set] = {}
        for s in rows:
            groups.setdefault(s["episode"], set()).add(s["train_stops_at_light"] > 0)
        out["recall_by_light_seen"] = {}
        for flag, name in ((True, "seen"), (False, "unseen")):
            eps = [k for k, g in groups.items() if g == {flag} and k in per_ep]
            red = sum(per_ep[k]["red_frames"] for k in eps)
            err = sum(per_ep[k]["errors"] for k in eps)
            out["recall_by_light_seen"][name] = {
                "episodes": len(eps), "red_frames": red, "errors": err,
                # errors include those episodes' few false reds: a lower bound
                "recall_lower_bound": round(1 - err / red, 3) if red else None}
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        print("| episode | town | weather | first frame | frames | light | train stops there |\n"
              "|---|---|---|---|---|---|---|")
        for s in rows:
            print(f"| {s['episode']} | {s['town']} | {s['weather']} | {s['first_frame']} | "
                  f"{s['frames']} | {','.join(map(str, s['lights']))} | "
                  f"{'-' if s['train_stops_at_light'] is None else s['train_stops_at_light']} |")
        for style, r in out.get("lamps", {}).items():
            if style != "crop":
                print(f"{style}-side red lamp: {r['red_frames']} red frames, in image "
                      f"{r['in_image']:.1%}, in crop {r['in_crop']:.1%}, u {r['u_percentiles']}, "
                      f"v {r['v_percentiles']}")
        for name, r in out.get("recall_by_light_seen", {}).items():
            print(f"lights {name} in training: {r['episodes']} episodes, {r['red_frames']} red "
                  f"frames, {r['errors']} errors")
    return out


if __name__ == "__main__":
    main()
