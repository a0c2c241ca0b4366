"""The one boundary with highway-env's conventions.

highway-env's maths is frame-agnostic but it draws with y down, so its names read mirrored in
bevkit's y-up world frame:
- `CircularLane(clockwise=True)` turns counter-clockwise in bevkit's world (its phase increases);
- a lane's positive lateral coordinate is to the LEFT of travel in bevkit's world;
- `line_types[0]` is the line at lateral -w/2, i.e. the RIGHT edge of the lane; `line_types[1]`
  the left edge.
Everything else in bevkit speaks y-up, left-positive, counter-clockwise-positive; only the
constructors below translate.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import (AbstractLane, CircularLane, LineType,
                                   PolyLaneFixedWidth, StraightLane)
from highway_env.road.road import RoadNetwork

__all__ = ["AbstractLane", "LineType", "RoadNetwork", "straight_lane", "arc_lane", "poly_lane",
           "lane_position", "lane_heading", "lane_local"]


def _line_types(left, right):
    return (right, left)


def straight_lane(start, end, width, left=LineType.NONE, right=LineType.NONE,
                  speed_limit=20.0) -> StraightLane:
    return StraightLane(np.asarray(start, float), np.asarray(end, float), width=width,
                        line_types=_line_types(left, right), speed_limit=speed_limit)


def arc_lane(center, radius, start_yaw_phase, end_yaw_phase, ccw: bool, width,
             left=LineType.NONE, right=LineType.NONE, speed_limit=20.0) -> CircularLane:
    """An arc of a circle; phases are polar angles in bevkit's frame, `ccw` the turning sense."""
    return CircularLane(np.asarray(center, float), radius, start_yaw_phase, end_yaw_phase,
                        clockwise=ccw, width=width, line_types=_line_types(left, right),
                        speed_limit=speed_limit)


def poly_lane(points, width, speed_limit=20.0) -> PolyLaneFixedWidth:
    return PolyLaneFixedWidth([tuple(map(float, p)) for p in points], width=width,
                              line_types=(LineType.NONE, LineType.NONE), speed_limit=speed_limit)


def lane_position(lane: AbstractLane, s: float, lateral_left: float = 0.0) -> np.ndarray:
    return lane.position(s, lateral_left)


def lane_heading(lane: AbstractLane, s: float) -> float:
    return float(lane.heading_at(s))


def lane_local(lane: AbstractLane, xy) -> tuple[float, float]:
    """(s, lateral to the left) of a world point in a lane's frame."""
    s, r = lane.local_coordinates(np.asarray(xy, float))
    return float(s), float(r)


def arc_through(p0, p1, sagitta: float):
    """Circle (centre, radius, phase0, phase1, ccw) of the arc from p0 to p1 bulging `sagitta`
    metres to the left of p0->p1 (negative: to the right)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    chord = p1 - p0
    c = float(np.linalg.norm(chord))
    h = abs(sagitta)
    radius = (c * c / 4 + h * h) / (2 * h)
    mid = (p0 + p1) / 2
    left = np.array([-chord[1], chord[0]]) / c
    # the bulge is on the left for sagitta > 0, so the centre lies to the right
    sign = 1.0 if sagitta > 0 else -1.0
    centre = mid - sign * left * (radius - h)
    ph0 = math.atan2(*(p0 - centre)[::-1])
    ph1 = math.atan2(*(p1 - centre)[::-1])
    ccw = sagitta < 0  # bulging right means turning left (counter-clockwise) along p0->p1
    if ccw and ph1 < ph0:
        ph1 += 2 * math.pi
    if not ccw and ph1 > ph0:
        ph1 -= 2 * math.pi
    return centre, radius, ph0, ph1, ccw
