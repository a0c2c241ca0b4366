"""The main job at a small default (README: `make quickstart`): the whole study at the tiny
preset, plus a look at the simulator.

1. The simulator: 60 s of Town03 driven by the route follower as a BEV + top-down MP4, a
   three-camera montage and the six town maps (under ``OUT/sim/``).
2. The study (`bevkit.study`, preset ``tiny``): a tiny dataset from the perturbed autopilot,
   SimpleBEV (4 and 2 classes), the route model and the red-light classifier trained and
   evaluated on it, PPO agents of every thesis variant trained for a few updates, and the closed
   loop on the ``endless-tiny`` suite -- the privileged rows with the committed frozen agent
   (``roach-cpu-s0``) and the committed cpu-preset perception checkpoints.
3. ``bevkit report`` writes ``OUT/README.md`` with real, tiny-scale numbers.

Finished steps are skipped when it runs again (delete OUT to start over).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import cv2

from bevkit.config import Config
from bevkit.render.topdown import town_map
from bevkit.sim.layouts import TOWNS, get_town
from bevkit.sim.video import write_camera_montage, write_sim_video


def simulator_tour(out: Path, cfg: Config, town: str = "Town03", seconds: float = 60.0) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    maps = out / "maps"
    maps.mkdir(exist_ok=True)
    for name in TOWNS:
        tw = get_town(name)
        cv2.imwrite(str(maps / f"{name}.png"), town_map(tw, 1.5, [0] * len(tw.lights)))
    stats = write_sim_video(town, cfg, 0, seconds, out / f"{town}_bev.mp4")
    write_camera_montage(town, cfg, 0, "sunset", out / f"{town}_cameras.png")
    (out / "stats.json").write_text(json.dumps(stats, indent=2))
    return stats


def run_quickstart(out: Path, cfg: Config, town: str = "Town03", seconds: float = 60.0) -> dict:
    from bevkit.study import PRESETS, run
    out = Path(out)
    t0 = time.time()
    sim = simulator_tour(out / "sim", cfg, town, seconds)
    study = dataclasses.replace(PRESETS["tiny"], data=str(out / "dataset"),
                                runs=str(out / "runs"), out=str(out))
    records = run(study)
    wall = time.time() - t0
    text = (out / "README.md").read_text()
    text = text.replace("# bevkit study report (tiny preset)",
                        "# bevkit quickstart: the study at the tiny preset", 1)
    times = "\n".join(f"| {r['step']} | {r['seconds']:.0f} |" for r in records)
    text += f"""
## The simulator

{seconds:.0f} s of {town} driven by the route follower: [sim/{town}_bev.mp4](sim/{town}_bev.mp4)
(BEV beside the top-down view), ![cameras](sim/{town}_cameras.png), town maps in
[sim/maps/](sim/maps/). Route completed {sim['route_completed_m']:.0f} m; ego events:
{sim['events'] or 'none'}; NPC-NPC collisions: {sim['npc_collisions']}.

## Step times (s)

Total wall time {wall:.0f} s (steps done before are marked by their earlier time).

| step | s |
|---|---|
{times}

Tiny scale: a few minutes of data and a few training updates. The numbers are real but say
nothing about the method; `tools/reproduce.sh --preset cpu` runs the study at the cpu scale.
"""
    (out / "README.md").write_text(text)
    return {"wall_s": round(wall, 1), "steps": len(records), "out": str(out)}
