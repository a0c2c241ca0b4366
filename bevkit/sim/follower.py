"""A simple route follower: pure pursuit on the dense route, proportional speed control, and a
stop for red/yellow lights, vehicles and pedestrians ahead. Used to drive the ego in videos and
tests; the data-collection autopilot builds on it."""

from __future__ import annotations

import math

import numpy as np

from bevkit.geometry import world_to_ego
from bevkit.sim.ego import MAX_STEER, Control
from bevkit.sim.town import GREEN

LOOKAHEAD_MIN = 2.5
LOOKAHEAD_GAIN = 0.35


LAT_ACC = 2.0       # comfortable lateral acceleration in turns [m/s^2]
STOP_MARGIN = 2.0   # bumper gap kept to whatever the ego stops for [m]


def steering_for_curvature(kappa: float, length: float) -> float:
    """Front-wheel angle giving path curvature kappa in highway-env's bicycle model, which turns
    about the box centre: kappa = sin(beta) / (L/2), beta = atan(tan(delta) / 2)."""
    beta = math.asin(float(np.clip(kappa * length / 2, -0.99, 0.99)))
    return math.atan(2 * math.tan(beta))


def route_curvature(points: np.ndarray) -> np.ndarray:
    """Unsigned curvature at each interior point of a 1 m polyline (3-point, 2 m chords)."""
    if len(points) < 5:
        return np.zeros(max(len(points), 0))
    d = np.diff(points, axis=0)
    seg = np.maximum(np.linalg.norm(d, axis=1), 1e-6)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # heading change between segments k and k+2 over the arc between their midpoints
    k = np.abs(h[2:] - h[:-2]) / (0.5 * seg[:-2] + seg[1:-1] + 0.5 * seg[2:])
    return np.concatenate([[k[0]], k, [k[-1], k[-1]]])


class RouteFollower:
    def __init__(self, target_speed: float = 6.0, stop_for_hazards: bool = True):
        self.target_speed = target_speed
        self.stop_for_hazards = stop_for_hazards

    def hazard_distance(self, world) -> float:
        """Free distance ahead along the route (ego front to where it must stop)."""
        ego_xy, yaw = world.ego.position, world.ego.heading
        half_ego = world.ego.LENGTH / 2
        route = world.route.points[world.progress: world.progress + 40]
        best = np.inf
        if len(route) < 2:
            return best
        tr, pd = world.traffic, world.peds
        # the route index of the ego's own position (progress may lag it by a metre or two)
        i0 = int(np.argmin(np.hypot(*(route[:8] - ego_xy).T)))
        for xy, half, size in ((tr.xy, 1.7, tr.length / 2), (pd.xy[pd.on_road], 2.0, None)):
            if len(xy) == 0:
                continue
            local = world_to_ego(xy, ego_xy, yaw)
            cand = np.flatnonzero((local[:, 0] > 0) & (local[:, 0] < 40)
                                  & (np.abs(local[:, 1]) < 8))
            for k in cand:
                d = np.hypot(*(route - xy[k]).T)
                i = int(np.argmin(d))
                if d[i] < half:
                    back = size[k] if size is not None else 0.5
                    along = max(float(i - i0), float(local[k, 0]))
                    best = min(best, along - back - half_ego - STOP_MARGIN)
        town = world.town
        lanes = world.route.lanes[world.progress: world.progress + 40]
        # lights: the stop line of the lane the route is on, when not green
        for i, lane in enumerate(lanes):
            li = town.light_of_lane[lane]
            if li >= 0 and world.light_state[li] != GREEN and i + 1 < len(lanes) and (
                    lanes[i + 1:] != lane).any():
                j = i + int(np.argmax(lanes[i:] != lane))
                best = min(best, float(j - i0) - half_ego - 0.5)
                break
        # junctions: wait at the mouth while an NPC holds a connector crossing ours
        k = world.held_crossing_ahead(len(lanes))
        if k >= 0:
            best = min(best, float(k - i0) - half_ego - 0.5)
        return best

    @staticmethod
    def _lane_change_blocked(world):
        """(lane, s) of the ego's lane when its route changes lanes within 20 m and a vehicle
        occupies the target lane beside it (10 m behind to 8 m ahead); otherwise None."""
        town, tr = world.town, world.traffic
        cur = world.ego.lane_id
        if cur < 0 or town.road_of_lane[cur] < 0:
            return None
        ahead = world.route.lanes[world.progress: world.progress + 20]
        sides = {int(town.left_of[cur]), int(town.right_of[cur])} - {-1}
        target = next((int(l) for l in ahead if int(l) in sides), None)
        if target is None:
            return None
        _, s, _, _ = town.lanes.localise(world.ego.position, world.ego.heading)
        s_t = s * town.lanes.length[target] / town.lanes.length[cur]
        rel = tr.s[tr.lane == target] - s_t
        if ((rel > -10.0) & (rel < 8.0)).any():
            return cur, s
        return None

    def __call__(self, world) -> Control:
        ego_xy, yaw, v = world.ego.position, world.ego.heading, world.ego.speed
        route = world.route.points[world.progress: world.progress + 60]
        if len(route) < 2:
            return Control(0.0, 0.0, 1.0)
        look = LOOKAHEAD_MIN + LOOKAHEAD_GAIN * v
        hold_lane = self._lane_change_blocked(world)
        if hold_lane is not None:  # keep to the current lane until the gap opens
            lane, s = hold_lane
            T = world.town.lanes
            ss = np.minimum(s + np.arange(0.0, 30.0), T.length[lane])
            route = T.position(np.full(ss.size, lane), ss)[0]
        local = world_to_ego(route, ego_xy, yaw)
        dist = np.hypot(local[:, 0], local[:, 1])
        k = int(np.argmax(dist >= look)) if (dist >= look).any() else len(route) - 1
        x, y = local[k]
        curvature = 2.0 * y / max(x * x + y * y, 1e-3)
        delta = steering_for_curvature(curvature, world.ego.LENGTH)
        steer = float(np.clip(-delta / MAX_STEER, -1, 1))
        # slow for the sharpest curve within braking reach
        kappa = route_curvature(route[:30])
        reach = np.arange(len(kappa), dtype=float)
        v_curve = np.sqrt(LAT_ACC / np.maximum(kappa, 1e-3))
        target = min(self.target_speed, float(np.min(np.sqrt(v_curve ** 2 + 2 * 2.0 * reach))))
        if hold_lane is not None:
            target = min(target, 3.0)
        if self.stop_for_hazards:
            free = self.hazard_distance(world)
            target = min(target, math.sqrt(max(0.0, 2 * 3.0 * max(0.0, free))))
        err = target - v
        if target < 0.05:  # hold the car: no creeping towards what it stopped for
            return Control(steer, 0.0, max(0.6, float(np.clip(v * 0.6, 0, 1))))
        if err >= 0:
            return Control(steer, float(np.clip(0.35 * err + 0.1, 0, 0.8)), 0.0)
        return Control(steer, 0.0, float(np.clip(-err * 0.6, 0, 1)))
