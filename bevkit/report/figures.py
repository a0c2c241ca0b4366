"""Figures for the report that need the simulator: the closed-loop frame strip.

`bevkit eval strip --agent NAME --obs PIPELINE --episode K --out reports/cpu/figures/strip.png`
drives episode K of a suite with a frozen agent (as `bevkit eval drive` does, same seeds) and
writes one column per sampled frame: the three rendered cameras, the privileged BEV (the 15
channels in ROACH's palette, history faded), the BEV the agent saw through its pipeline (when it
has the privileged layout, e.g. ``pred_road_lane``; otherwise the privileged one again, labelled),
and a caption with time, speed and the agent's action. It shows what a swap of channels looks
like from the driver's seat; its numbers are in the drive tables.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bevkit import BevkitError
from bevkit.render.bev import N_ROACH_CHANNELS, stack_to_bgr

CAPTION_PX = 18


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((CAPTION_PX, img.shape[1], 3), 24, np.uint8)
    cv2.putText(bar, text, (4, CAPTION_PX - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def closed_loop_strip(agent_ref: str, obs: str | None, out, suite: str = "endless-cpu",
                      episode: int = 0, frames: int = 6, every_s: float = 5.0,
                      start_s: float = 5.0, models=None, tile_px: int = 192) -> dict:
    """Drive one suite episode and write the strip (see the module doc); returns a summary."""
    from bevkit.agents import load_agent
    from bevkit.eval.drive import start_episode, suite_episodes
    from bevkit.render.scene import CameraRenderer, montage
    if frames < 1 or every_s <= 0 or start_s < 0:
        raise BevkitError("--frames must be >= 1, --every positive and --start >= 0")
    episodes = suite_episodes(suite)
    if not 0 <= episode < len(episodes):
        raise BevkitError(f"--episode {episode} is not in suite {suite}; choose one of "
                          f"0-{len(episodes) - 1}")
    ep = episodes[episode]
    agent = load_agent(agent_ref)
    obs = obs or agent.pipeline
    agent.check_obs(obs)
    from bevkit.config import get_config
    dt = get_config(agent.env_preset).sim.dt
    wanted = {int(round((start_s + k * every_s) / dt)) for k in range(frames)}
    env, o, info = start_episode(agent, ep, obs, models, max_steps=max(wanted) + 1)
    cams = CameraRenderer(env.world.town, seed=ep["seed"])
    same_layout = o["bev"].shape[0] == N_ROACH_CHANNELS
    columns = []
    for step in range(max(wanted) + 1):
        a = agent.act(o)
        o, _, term, trunc, info = env.step(a)
        if step + 1 in wanted:
            w = env.world
            cam = montage(cams.render(env._snap, w.weather))
            cam = cv2.resize(cam, (tile_px, int(round(cam.shape[0] * tile_px / cam.shape[1]))),
                             interpolation=cv2.INTER_AREA)
            priv = stack_to_bgr(env.history.stack())
            seen = stack_to_bgr(o["bev"].astype(np.float32) / 255.0) if same_layout else priv
            tiles = [cam, _caption(cv2.resize(priv, (tile_px, tile_px),
                                              interpolation=cv2.INTER_NEAREST), "privileged BEV"),
                     _caption(cv2.resize(seen, (tile_px, tile_px),
                                         interpolation=cv2.INTER_NEAREST),
                              f"agent sees ({obs})" if same_layout else
                              f"{obs}: not in the 15-channel layout")]
            col = _caption(np.concatenate(tiles, axis=0),
                           f"t {(step + 1) * dt:.0f}s  v {info['speed']:.1f}  acc {a[0]:+.2f} "
                           f"steer {a[1]:+.2f}")
            columns.append(col)
        if term or trunc:
            break
    if not columns:
        raise BevkitError("the episode ended before the first sampled frame; use a smaller --start")
    gap = np.full((columns[0].shape[0], 4, 3), 255, np.uint8)
    img = np.concatenate([c for col in columns for c in (col, gap)][:-1], axis=1)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise BevkitError(f"could not write '{out}'; use a .png or .jpg path in a writable folder")
    return {"out": str(out), "agent": agent.name, "obs": obs, "suite": suite,
            "episode": episode, "town": ep["town"], "frames": len(columns),
            "size": [int(img.shape[1]), int(img.shape[0])]}


__all__ = ["closed_loop_strip"]
