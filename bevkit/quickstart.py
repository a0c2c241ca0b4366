"""The main job at a small default (README: `make quickstart`). It grows with the pipeline; for
now it simulates a town and writes a BEV video, a camera montage and the town maps, collects a
tiny dataset with the perturbed autopilot and validates it, and writes a README with what was
measured."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2

from bevkit.config import Config
from bevkit.render.topdown import town_map
from bevkit.sim.layouts import TOWNS, get_town
from bevkit.sim.video import write_camera_montage, write_sim_video


def run_quickstart(out: Path, cfg: Config, town: str = "Town03", seconds: float = 60.0) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    maps = out / "maps"
    maps.mkdir(exist_ok=True)
    for name in TOWNS:
        tw = get_town(name)
        cv2.imwrite(str(maps / f"{name}.png"), town_map(tw, 1.5, [0] * len(tw.lights)))
    stats = write_sim_video(town, cfg, 0, seconds, out / f"{town}_bev.mp4")
    write_camera_montage(town, cfg, 0, "sunset", out / f"{town}_cameras.png")
    # a tiny dataset: the collector, the Parquet format and its validation, end to end
    from bevkit.data.collect import CollectConfig, collect
    from bevkit.data.tools import format_info, info, validate
    data_dir = out / "dataset"
    t1 = time.time()
    collect(data_dir, CollectConfig(towns=["Town01", "Town03"], episodes=4, episode_s=20.0,
                                    seed=0, preset="tiny"), workers=1, progress=False)
    data_info, data_valid = info(data_dir), validate(data_dir)
    stats["dataset"] = {"path": str(data_dir), "collect_s": round(time.time() - t1, 1),
                        "valid": bool(data_valid["ok"]), "problems": data_valid["problems"]}
    stats["wall_s"] = round(time.time() - t0, 1)
    (out / "stats.json").write_text(json.dumps(stats, indent=2))
    rows = "\n".join(f"| {s['name']} | {s['road_length_m']:.0f} | {s['lanes']} | "
                     f"{s['junctions']} | {s['signalised_approaches']} | {s['light_style']} |"
                     for s in (get_town(n).summary() for n in TOWNS))
    (out / "README.md").write_text(f"""# bevkit quickstart ({cfg.preset} preset)

Simulated {seconds:.0f} s of {town} with the route follower driving the ego.

- BEV and top-down video: [{town}_bev.mp4]({town}_bev.mp4)
- Three cameras above the BEV (sunset): ![cameras]({town}_cameras.png)
- Town maps: [maps/](maps/)

Route completed: {stats['route_completed_m']:.0f} m. Ego events: {stats['events'] or 'none'}.
NPC-NPC collisions: {stats['npc_collisions']}. Wall time: {stats['wall_s']} s.

| town | road m | lanes | junctions | signalised approaches | lights |
|---|---|---|---|---|---|
{rows}

## A tiny dataset

Collected with the perturbed autopilot (4 episodes of 20 s, Town01 and Town03, tiny preset) in
{stats['dataset']['collect_s']} s; `bevkit dataset validate`: {"valid" if data_valid["ok"] else
"INVALID: " + "; ".join(data_valid["problems"])}.

```
{format_info(data_info)}
```
""")
    return stats
