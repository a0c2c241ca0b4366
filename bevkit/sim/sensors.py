"""Sensors a real car has (SPEC 3): GNSS with noise, IMU (compass, accelerometer, gyroscope),
speedometer. Compass follows CARLA: radians from north, clockwise (east = pi/2)."""

from __future__ import annotations

import math

import numpy as np

from bevkit.geometry import GeoOrigin, world_to_ego, wrap_angle, wrap_angle_scalar

GRAVITY = 9.81


def compass_from_yaw(yaw: float) -> float:
    return float(math.pi / 2 - yaw) % (2 * math.pi)   # Python's float % is np.mod


def yaw_from_compass(compass: float) -> float:
    return float(wrap_angle(math.pi / 2 - compass))


class Sensors:
    def __init__(self, geo: GeoOrigin, gnss_sigma_m: float, rng: np.random.Generator):
        self.geo = geo
        self.sigma = gnss_sigma_m
        self.rng = rng
        self._prev = None

    def read(self, xy, yaw: float, speed: float, dt: float) -> dict:
        noise = self.rng.normal(0.0, self.sigma, 2) if self.sigma > 0 else np.zeros(2)
        lat, lon, alt = self.geo.to_gnss(np.asarray(xy) + noise)
        if self._prev is None:
            acc_long, yaw_rate = 0.0, 0.0
        else:
            pv, pyaw = self._prev
            acc_long = (speed - pv) / dt
            yaw_rate = wrap_angle_scalar(yaw - pyaw) / dt
        self._prev = (speed, yaw)
        return {
            "gnss": np.array([lat, lon, alt]),
            "compass": compass_from_yaw(yaw),
            "accel": np.array([acc_long, speed * yaw_rate, GRAVITY]),
            "gyro": np.array([0.0, 0.0, yaw_rate]),
            "speed": float(speed),
        }


def targets_in_ego(geo: GeoOrigin, targets_gnss: np.ndarray, ego_gnss: np.ndarray,
                   compass: float) -> np.ndarray:
    """Target waypoints relative to the ego, from GNSS and compass only (as a real car)."""
    if len(targets_gnss) == 0:
        return np.zeros((0, 2))
    ego_xy = geo.to_local(ego_gnss)
    return world_to_ego(geo.to_local(targets_gnss), ego_xy, yaw_from_compass(compass))
