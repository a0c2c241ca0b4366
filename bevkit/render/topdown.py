"""Top-down colour views of a town: whole-town maps and the ego-centred view in videos."""

from __future__ import annotations

import numpy as np
import cv2

from bevkit.sim.town import Town

COLOURS = {  # BGR
    "terrain": (70, 96, 78), "sidewalk": (150, 150, 145), "road": (60, 60, 60),
    "white": (235, 235, 235), "yellow": (40, 200, 230), "crosswalk": (215, 215, 215),
    "building": (120, 110, 150), "prop": (30, 30, 30), "stop_line": (255, 255, 255),
    "vehicle": (220, 160, 40), "ego": (40, 40, 230), "pedestrian": (40, 220, 240),
    "route": (200, 90, 200),
}
LIGHT_BGR = {0: (60, 200, 60), 1: (40, 200, 230), 2: (50, 50, 230)}


def draw_town(town: Town, affine: np.ndarray, size: tuple[int, int], light_state=None,
              px_per_m: float = 2.0) -> np.ndarray:
    """Static town layers drawn through a 2x3 world->pixel affine into a (h, w) BGR image."""
    h, w = size
    img = np.full((h, w, 3), COLOURS["terrain"], np.uint8)
    shift = 4
    scale = 1 << shift

    def px(poly):
        p = np.asarray(poly, np.float64) @ affine[:, :2].T + affine[:, 2]
        return np.round(p * scale).astype(np.int32)

    for poly in town.sidewalk_polygons:
        cv2.fillPoly(img, [px(poly)], COLOURS["sidewalk"], cv2.LINE_AA, shift)
    for poly in town.road_polygons:
        cv2.fillPoly(img, [px(poly)], COLOURS["road"], cv2.LINE_AA, shift)
    for cw in town.crosswalks:
        cv2.fillPoly(img, [px(cw)], COLOURS["crosswalk"], cv2.LINE_AA, shift)
    lw = max(1, int(round(0.15 * px_per_m)))
    for m in town.markings:
        col = COLOURS[m.colour]
        pts = px(m.points)
        if m.kind == "broken":
            for i in range(0, len(pts) - 6, 12):
                cv2.polylines(img, [pts[i:i + 6]], False, col, lw, cv2.LINE_AA, shift)
        else:
            cv2.polylines(img, [pts], False, col, lw * (2 if m.kind == "double" else 1),
                          cv2.LINE_AA, shift)
    for sl in town.stop_lines:
        cv2.polylines(img, [px(sl)], False, COLOURS["stop_line"], max(1, lw * 3), cv2.LINE_AA,
                      shift)
    from bevkit.geometry import box_corners
    if len(town.buildings):
        b = town.buildings
        for quad in box_corners(b[:, :2], b[:, 4], b[:, 2], b[:, 3]):
            cv2.fillPoly(img, [px(quad)], COLOURS["building"], cv2.LINE_AA, shift)
    if len(town.props):
        p = town.props
        for quad in box_corners(p[:, :2], p[:, 4], np.maximum(p[:, 2], 0.6),
                                np.maximum(p[:, 3], 0.6)):
            cv2.fillPoly(img, [px(quad)], COLOURS["prop"], cv2.LINE_AA, shift)
    if light_state is not None:
        for li, lt in enumerate(town.lights):
            cv2.polylines(img, [px(lt.stop_line)], False, LIGHT_BGR[int(light_state[li])],
                          max(2, lw * 4), cv2.LINE_AA, shift)
    return img


def town_map(town: Town, px_per_m: float = 2.0, light_state=None) -> np.ndarray:
    """A north-up map of the whole town (BGR)."""
    lo, hi = town.bounds[0] - 10, town.bounds[1] + 10
    w = int((hi[0] - lo[0]) * px_per_m)
    h = int((hi[1] - lo[1]) * px_per_m)
    affine = np.array([[px_per_m, 0, -lo[0] * px_per_m], [0, -px_per_m, hi[1] * px_per_m]])
    return draw_town(town, affine, (h, w), light_state, px_per_m)
