"""Traffic-light cycles (SPEC 4): per junction, phase groups take turns: green, yellow 3 s,
all-red 2 s; each junction starts at a random offset."""

from __future__ import annotations

import numpy as np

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
        phase = np.mod(t + self.offset, self.cycle) - self.group * self.period
        out = np.full(len(phase), RED, np.int8)
        out[(phase >= 0) & (phase < self.green)] = GREEN
        out[(phase >= self.green) & (phase < self.green + YELLOW_S)] = YELLOW
        return out

    def time_to_change(self, t: float) -> np.ndarray:
        phase = np.mod(t + self.offset - self.group * self.period, self.cycle)
        bounds = np.array([self.green, self.green + YELLOW_S])
        nxt = np.where(phase < bounds[0], bounds[0] - phase,
                       np.where(phase < bounds[1], bounds[1] - phase, self.cycle - phase))
        return nxt


__all__ = ["LightCycles", "GREEN", "YELLOW", "RED"]
