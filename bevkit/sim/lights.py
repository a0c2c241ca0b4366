"""Traffic-light cycles (SPEC 4): per junction, phase groups take turns: green, yellow 3 s,
all-red 2 s; each junction starts at a random offset."""

from __future__ import annotations

import numpy as np
from numba import njit

from bevkit.sim.town import GREEN, RED, YELLOW, Town

YELLOW_S = 3.0
ALL_RED_S = 2.0


class LightCycles:
    def __init__(self, town: Town):
        self.town = town
        n = len(town.lights)
        self.group = np.array([lt.group for lt in town.lights], int).reshape(n)
        j = np.array([lt.junction for lt in town.lights], int).reshape(n)
        self.green = town.layout.green_s
        self.period = self.green + YELLOW_S + ALL_RED_S
        self.cycle = np.array([town.junctions[k].groups * self.period for k in j]).reshape(n)
        self.offset = np.array([town.junctions[k].offset_s for k in j]).reshape(n)

    def state(self, t: float) -> np.ndarray:
        """State of every light at time t: 0 green, 1 yellow, 2 red."""
        return _states(float(t), self.offset, self.cycle, self.group, float(self.period),
                       float(self.green))

    def time_to_change(self, t: float) -> np.ndarray:
        phase = np.mod(t + self.offset - self.group * self.period, self.cycle)
        bounds = np.array([self.green, self.green + YELLOW_S])
        nxt = np.where(phase < bounds[0], bounds[0] - phase,
                       np.where(phase < bounds[1], bounds[1] - phase, self.cycle - phase))
        return nxt


@njit(cache=True)
def _states(t, offset, cycle, group, period, green):
    """`LightCycles.state`: each light's phase in its junction's cycle, less its group's start
    (numba's float % is Python's, which is np.mod's)."""
    out = np.empty(len(offset), np.int8)
    for k in range(len(offset)):
        phase = (t + offset[k]) % cycle[k] - group[k] * period
        if 0 <= phase < green:
            out[k] = GREEN
        elif green <= phase < green + YELLOW_S:
            out[k] = YELLOW
        else:
            out[k] = RED
    return out


__all__ = ["LightCycles", "GREEN", "YELLOW", "RED"]
