"""The ego: highway-env's kinematic bicycle model with steering and steering-rate limits.

Controls follow CARLA: steer in [-1, 1] (positive steers RIGHT), throttle and brake in [0, 1].
Vehicle model (monotone in each control):
    steering angle target = -steer * MAX_STEER        (bevkit's yaw is counter-clockwise)
    the angle moves toward its target at most MAX_STEER_RATE rad/s
    acceleration = THROTTLE_ACC * throttle * (1 - v / V_MAX) - BRAKE_DEC * brake - DRAG * v
The speed never goes negative (no reverse gear); gear is 1 while moving forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from bevkit.geometry import clip_scalar

MAX_STEER = 0.7            # rad at the front wheel
MAX_STEER_RATE = 2.5       # rad/s
THROTTLE_ACC = 4.0         # m/s^2 at full throttle from standstill
BRAKE_DEC = 8.0            # m/s^2 at full brake
DRAG = 0.02                # 1/s
V_MAX = 25.0               # m/s
EGO_LENGTH = 4.6
EGO_WIDTH = 2.0


@dataclass
class Control:
    steer: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0

    def clipped(self) -> "Control":
        return Control(clip_scalar(self.steer, -1, 1), clip_scalar(self.throttle, 0, 1),
                       clip_scalar(self.brake, 0, 1))

    def as_array(self) -> np.ndarray:
        return np.array([self.steer, self.throttle, self.brake], np.float32)


def acceleration_of(control: Control, speed: float) -> float:
    c = control.clipped()
    return (THROTTLE_ACC * c.throttle * (1 - speed / V_MAX) - BRAKE_DEC * c.brake - DRAG * speed)


class EgoVehicle(Vehicle):
    """highway-env `Vehicle` integrating its bicycle model; localisation via bevkit's index."""

    LENGTH = EGO_LENGTH
    WIDTH = EGO_WIDTH

    def __init__(self, road, position, heading, speed, localise):
        super().__init__(road, position, heading, speed)
        self._localise = localise
        self.steering_angle = 0.0
        self.control = Control()
        self.lane_id = -1

    def apply(self, control: Control, dt: float, substeps: int = 2):
        self.control = control.clipped()
        target = -self.control.steer * MAX_STEER
        h = dt / substeps
        for i in range(substeps):
            self._localise_now = i == substeps - 1  # once per step is enough
            step = clip_scalar(target - self.steering_angle, -MAX_STEER_RATE * h,
                               MAX_STEER_RATE * h)
            self.steering_angle = float(self.steering_angle + step)
            acc = acceleration_of(self.control, self.speed)
            if self.speed + acc * h < 0:
                acc = -self.speed / h  # brake to a stop, never reverse
            self.action = {"steering": self.steering_angle, "acceleration": acc}
            Vehicle.step(self, h)
        self.speed = max(0.0, float(self.speed))

    def on_state_update(self) -> None:
        # highway-env scans every lane here; bevkit's spatial index answers the same question
        if getattr(self, "_localise_now", True):
            self.lane_id = self._localise(self.position, self.heading)

    @property
    def gear(self) -> int:
        return 1
