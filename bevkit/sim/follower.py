"""A simple route follower: pure pursuit on the dense route, proportional speed control, and a
stop for red/yellow lights, vehicles and pedestrians ahead. Used to drive the ego in videos and
tests; the data-collection autopilot builds on it."""

from __future__ import annotations

import math

import numpy as np

from bevkit.geometry import world_to_ego
from bevkit.sim.ego import BRAKE_DEC, MAX_STEER, Control
from bevkit.sim.town import GREEN

LOOKAHEAD_MIN = 3.0
LOOKAHEAD_GAIN = 0.5
WHEELBASE = 2.3     # highway-env's model turns about the centre: heading rate = v sin(beta)/(L/2)


class RouteFollower:
    def __init__(self, target_speed: float = 6.0, stop_for_hazards: bool = True):
        self.target_speed = target_speed
        self.stop_for_hazards = stop_for_hazards

    def hazard_distance(self, world) -> float:
        """Free distance ahead along the route before something the ego must stop for."""
        ego_xy, yaw = world.ego.position, world.ego.heading
        route = world.route.points[world.progress: world.progress + 40]
        best = np.inf
        if len(route) < 2:
            return best
        for xy, half in ((world.traffic.xy, 1.6), (world.peds.xy[world.peds.on_road], 1.8)):
            if len(xy) == 0:
                continue
            local = world_to_ego(xy, ego_xy, yaw)
            cand = np.flatnonzero((local[:, 0] > 0) & (local[:, 0] < 40)
                                  & (np.abs(local[:, 1]) < 8))
            for k in cand:
                d = np.hypot(*(route - xy[k]).T)
                i = int(np.argmin(d))
                if d[i] < half:
                    best = min(best, float(i) - 4.5)
        # lights: the stop line of the lane the route is on, when not green
        town = world.town
        lanes = world.route.lanes[world.progress: world.progress + 40]
        for i, lane in enumerate(lanes):
            li = town.light_of_lane[lane]
            if li >= 0 and world.light_state[li] != GREEN:
                end_xy, _ = town.lanes.position(np.array([lane]),
                                                np.array([town.lanes.length[lane]]))
                d = np.hypot(*(route - end_xy[0]).T)
                j = int(np.argmin(d))
                if d[j] < 3.0 and j > 0:
                    best = min(best, float(j) - 2.5)
                break
        return best

    def __call__(self, world) -> Control:
        ego_xy, yaw, v = world.ego.position, world.ego.heading, world.ego.speed
        route = world.route.points[world.progress: world.progress + 60]
        if len(route) < 2:
            return Control(0.0, 0.0, 1.0)
        look = LOOKAHEAD_MIN + LOOKAHEAD_GAIN * v
        local = world_to_ego(route, ego_xy, yaw)
        dist = np.hypot(local[:, 0], local[:, 1])
        k = int(np.argmax(dist >= look)) if (dist >= look).any() else len(route) - 1
        x, y = local[k]
        curvature = 2.0 * y / max(x * x + y * y, 1e-3)
        delta = math.atan(WHEELBASE * curvature)
        steer = float(np.clip(-delta / MAX_STEER, -1, 1))
        target = self.target_speed
        if self.stop_for_hazards:
            free = self.hazard_distance(world)
            target = min(target, math.sqrt(max(0.0, 2 * 2.5 * max(0.0, free - 1.0))))
        err = target - v
        if err >= 0:
            return Control(steer, float(np.clip(0.35 * err + 0.1, 0, 0.8)), 0.0)
        brake = float(np.clip(-err * 2.0 / BRAKE_DEC * 2, 0, 1))
        if target < 0.05:
            brake = max(brake, 0.6)
        return Control(steer, 0.0, brake)
