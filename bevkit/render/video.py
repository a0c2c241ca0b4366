"""Video frames for people: the colour BEV beside an ego-centred top-down view of the town, with a
text overlay, and an MP4 writer (imageio + imageio-ffmpeg, falling back to OpenCV's 'mp4v').

    comp = VideoComposer(town, BevGrid(192, 5.0))
    with VideoWriter("episode.mp4", fps=10) as vw:
        for snap in snapshots:
            vw.write(comp.frame(snap))

Frames are BGR uint8 (OpenCV order) with even width and height (H.264 with yuv420p needs them).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from bevkit.geometry import BevGrid, box_corners
from bevkit.render.bev import BevRenderer, colourise
from bevkit.render.topdown import COLOURS, LIGHT_BGR, draw_town
from bevkit.sim.state import Snapshot

_SHIFT = 4
_ONE = 1 << _SHIFT


def even(img: np.ndarray) -> np.ndarray:
    """Pad an image by one row/column where needed so that its height and width are even."""
    h, w = img.shape[:2]
    ph, pw = h % 2, w % 2
    if ph or pw:
        img = cv2.copyMakeBorder(img, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    return img


def overlay_text(img: np.ndarray, lines, org=(8, 20), scale: float = 0.5,
                 line_px: int = 20) -> np.ndarray:
    """Draw text lines (white on a dark outline) onto img, in place; returns img."""
    x, y = org
    for i, line in enumerate(lines):
        p = (x, y + i * line_px)
        cv2.putText(img, str(line), p, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, str(line), p, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


def side_by_side(*images: np.ndarray, height: int | None = None,
                 interpolation=cv2.INTER_NEAREST) -> np.ndarray:
    """Images resized to one height (default: the first one's) and put left to right."""
    h = height or images[0].shape[0]
    out = []
    for im in images:
        if im.ndim == 2:
            im = cv2.cvtColor(im, cv2.COLOR_GRAY2BGR)
        if im.shape[0] != h:
            w = max(1, int(round(im.shape[1] * h / im.shape[0])))
            im = cv2.resize(im, (w, h), interpolation=interpolation)
        out.append(im)
    return even(np.hstack(out))


class TopdownView:
    """Ego-centred, heading-up colour view of a town: the static map is drawn once (through
    `topdown.draw_town`) and warped per frame; actors, lights' stop lines and the route are
    drawn on top."""

    def __init__(self, town, view_m: float = 50.0, size_px: int = 384,
                 map_px_per_m: float | None = None, ego_up_frac: float = 0.5):
        self.town = town
        self.view_m = float(view_m)
        self.size = int(size_px) + int(size_px) % 2
        self.k = self.size / self.view_m
        self.map_k = float(map_px_per_m or min(max(self.k, 2.0), 6.0))
        lo = np.asarray(town.bounds[0], float) - 30.0
        hi = np.asarray(town.bounds[1], float) + 30.0
        w = int(math.ceil((hi[0] - lo[0]) * self.map_k))
        h = int(math.ceil((hi[1] - lo[1]) * self.map_k))
        k = self.map_k
        self.map_affine = np.array([[k, 0.0, -lo[0] * k - 0.5], [0.0, -k, hi[1] * k - 0.5]])
        self.map = draw_town(town, self.map_affine, (h, w), None, k)
        self.border = COLOURS["terrain"]
        # ego position in the view (pixel coordinates)
        self.origin = (self.size / 2 - 0.5, self.size * (1 - ego_up_frac) - 0.5)

    def affine(self, ego_xy, ego_yaw: float) -> np.ndarray:
        """World metres -> view pixels (heading up, ego at `origin`)."""
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        k = self.k
        a = np.array([[k * s, -k * c], [-k * c, -k * s]])
        t = np.asarray(self.origin) - a @ np.asarray(ego_xy, float)
        return np.hstack([a, t[:, None]])

    def render(self, snap: Snapshot, draw_route: bool = True) -> np.ndarray:
        A = self.affine(snap.ego_xy, float(snap.ego_yaw))
        inv = cv2.invertAffineTransform(A)
        m = self.map_affine[:, :2] @ inv
        m[:, 2] += self.map_affine[:, 2]
        img = cv2.warpAffine(self.map, m, (self.size, self.size),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=self.border)

        def px(p):
            q = np.asarray(p, float) @ A[:, :2].T + A[:, 2]
            return np.rint(q * _ONE).astype(np.int32)

        lw = max(1, int(round(0.3 * self.k)))
        if draw_route and len(snap.route_xy) >= 2:
            cv2.polylines(img, [px(snap.route_xy)], False, COLOURS["route"], max(2, lw * 2),
                          cv2.LINE_AA, _SHIFT)
        for li, lt in enumerate(self.town.lights):
            st = int(snap.light_state[li]) if li < len(snap.light_state) else -1
            if st in LIGHT_BGR:
                cv2.polylines(img, [px(lt.stop_line)], False, LIGHT_BGR[st], max(2, lw * 2),
                              cv2.LINE_AA, _SHIFT)
        reach = self.view_m
        ego = np.asarray(snap.ego_xy, float)
        vxy = np.asarray(snap.veh_xy, float).reshape(-1, 2)
        if len(vxy):
            near = np.flatnonzero(np.linalg.norm(vxy - ego, axis=1) < reach)
            if len(near):
                vs = np.asarray(snap.veh_size, float)[near]
                quads = box_corners(vxy[near], np.asarray(snap.veh_yaw)[near], vs[:, 0], vs[:, 1])
                cols = np.asarray(snap.veh_colour).reshape(-1, 3)
                brake = np.asarray(snap.veh_braking, bool).reshape(-1)
                for j, q in zip(near, quads):
                    col = tuple(int(c) for c in cols[j]) if len(cols) > j else COLOURS["vehicle"]
                    cv2.fillConvexPoly(img, px(q), col, cv2.LINE_AA, _SHIFT)
                    cv2.polylines(img, [px(q)], True, (20, 20, 20), 1, cv2.LINE_AA, _SHIFT)
                    if len(brake) > j and brake[j]:   # rear edge red
                        cv2.line(img, tuple(px(q[2])), tuple(px(q[3])), (0, 0, 255), 2,
                                 cv2.LINE_AA, _SHIFT)
        pxy = np.asarray(snap.ped_xy, float).reshape(-1, 2)
        if len(pxy):
            near = np.flatnonzero(np.linalg.norm(pxy - ego, axis=1) < reach)
            pc = np.asarray(snap.ped_colour).reshape(-1, 2, 3)
            r = max(2, int(round(0.35 * self.k)))
            for j in near:
                col = tuple(int(c) for c in pc[j, 0]) if len(pc) > j else COLOURS["pedestrian"]
                c = tuple(px(pxy[j]))
                cv2.circle(img, c, r * _ONE, col, -1, cv2.LINE_AA, _SHIFT)
                cv2.circle(img, c, r * _ONE, (20, 20, 20), 1, cv2.LINE_AA, _SHIFT)
        es = np.asarray(snap.ego_size, float)
        q = box_corners(ego, float(snap.ego_yaw), es[0], es[1])[0]
        cv2.fillConvexPoly(img, px(q), COLOURS["ego"], cv2.LINE_AA, _SHIFT)
        nose = ego + 0.5 * es[0] * np.array([math.cos(snap.ego_yaw), math.sin(snap.ego_yaw)])
        cv2.line(img, tuple(px(ego)), tuple(px(nose)), (255, 255, 255), max(1, lw),
                 cv2.LINE_AA, _SHIFT)
        return img


class VideoComposer:
    """Frames of [colour BEV | top-down view] with time, speed and town written on them."""

    def __init__(self, town, grid: BevGrid | None = None, panel_px: int = 384,
                 view_m: float = 50.0, renderer: BevRenderer | None = None):
        self.town = town
        self.renderer = renderer or BevRenderer(town, grid or BevGrid(192, 5.0))
        self.grid = self.renderer.grid
        self.panel = int(panel_px) + int(panel_px) % 2
        self.topdown = TopdownView(town, view_m, self.panel)

    def bev_image(self, snap: Snapshot, layers: np.ndarray | None = None) -> np.ndarray:
        layers = self.renderer.layers(snap) if layers is None else layers
        img = colourise(layers, self.grid, np.asarray(snap.ego_size, float))
        return cv2.resize(img, (self.panel, self.panel), interpolation=cv2.INTER_NEAREST)

    def frame(self, snap: Snapshot, layers: np.ndarray | None = None, text=(),
              town_name: str | None = None) -> np.ndarray:
        """One BGR frame (panel x 2 panel). `text`: extra overlay lines (e.g. reward, action)."""
        bev_img = self.bev_image(snap, layers)
        cv2.putText(bev_img, "privileged BEV", (8, self.panel - 10), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (200, 200, 200), 1, cv2.LINE_AA)
        top = self.topdown.render(snap)
        lines = [f"{town_name or self.town.name}  t={snap.t:7.1f} s",
                 f"speed {snap.ego_speed * 3.6:5.1f} km/h"]
        if getattr(snap, "affected_by_red", False):
            lines.append("red light")
        overlay_text(top, lines + list(text))
        return side_by_side(bev_img, top, height=self.panel)


class VideoWriter:
    """MP4 writer for BGR frames; imageio (libx264, yuv420p) if available, else OpenCV mp4v.
    Frames are padded to even sizes; all frames must share the first frame's size."""

    def __init__(self, path, fps: float = 10.0, quality: int = 7):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = float(fps)
        self.quality = quality
        self._writer = None
        self._kind = None
        self._size = None
        self.frames = 0

    def _open(self, w: int, h: int):
        try:
            import imageio.v2 as imageio  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
            self._writer = imageio.get_writer(str(self.path), fps=self.fps, codec="libx264",
                                              quality=self.quality, pixelformat="yuv420p",
                                              macro_block_size=1, ffmpeg_log_level="error")
            self._kind = "imageio"
        except Exception:
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"),
                                           self.fps, (w, h))
            if not self._writer.isOpened():
                raise RuntimeError(f"cannot open a video writer for {self.path}")
            self._kind = "cv2"
        self._size = (w, h)

    def write(self, frame_bgr: np.ndarray) -> None:
        f = even(np.ascontiguousarray(frame_bgr, np.uint8))
        if f.ndim == 2:
            f = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR)
        h, w = f.shape[:2]
        if self._writer is None:
            self._open(w, h)
        elif (w, h) != self._size:
            f = cv2.resize(f, self._size, interpolation=cv2.INTER_AREA)
        if self._kind == "imageio":
            self._writer.append_data(f[:, :, ::-1])
        else:
            self._writer.write(f)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            if self._kind == "imageio":
                self._writer.close()
            else:
                self._writer.release()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
