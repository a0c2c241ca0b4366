"""Triangular action perturbations (SPEC 9), after the CIL data collector's `Noiser`
(carla-simulator/data-collector), in simulated time.

One `Noiser` per kind and episode:

- ``spike`` (lateral): intensity I = 4 + U{-2..2}; duration T = 0.5 s + U{0.50, 0.51, .. 2.00} s;
  onset checked once per simulated second, with probability 25/61 (CIL: ``randint(0, 60) < 25``);
  the noise ramps linearly up for T at 0.03 I per second, capped at 0.55, then back down for T
  (the mirror image); a random sign per event. It is added to steer after scaling by
  25 / (2.3 v_kmh + 5) and the sum clipped to [-1, 1].
- ``throttle`` (longitudinal): I = 10 + U{-2..2}, T = 2.0 s + U{0.50..2.00} s, onset 15/61 per
  second; positive noise is added to throttle, negative noise (its magnitude) to brake, each
  clipped to [0, 1].

After an event ends (2T after its onset) a new T is drawn; onsets are checked again at the next
whole second of the noiser's clock.

Two deliberate differences from CIL's code, both in the shape only: CIL starts the ramp from
+-0.001 and computes the down ramp's start as 0.02 I T (not the 0.03 I T it reached), so its
down ramp jumps and then overshoots to the opposite sign; here the down ramp mirrors the up ramp
exactly: a triangle (a trapezoid when capped) that returns to 0 at 2T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevkit.sim.ego import Control


@dataclass
class NoiseKind:
    """Parameters of one perturbation kind (defaults: CIL's lateral 'Spike')."""

    intensity: int = 4
    intensity_jitter: int = 2          # I = intensity + U{-jitter..jitter}
    min_time_s: float = 0.5            # T = min_time_s + U{extra_lo..extra_hi} (0.01 s steps)
    extra_time_s: tuple[float, float] = (0.5, 2.0)
    frequency: int = 25                # onset when randint(0, 60) < frequency, once a second
    rate: float = 0.03                 # ramp slope per second per unit intensity
    cap: float = 0.55


LATERAL = NoiseKind()
LONGITUDINAL = NoiseKind(intensity=10, min_time_s=2.0, frequency=15)


@dataclass
class NoiseConfig:
    """Which episodes are perturbed and how (serialised into meta.json)."""

    lateral_share: float = 0.2          # share of episodes with lateral perturbations
    longitudinal_share: float = 0.2     # share with longitudinal ones (independent draw)
    lateral: NoiseKind = None           # type: ignore[assignment]
    longitudinal: NoiseKind = None      # type: ignore[assignment]

    def __post_init__(self):
        if self.lateral is None:
            self.lateral = NoiseKind(**LATERAL.__dict__)
        if self.longitudinal is None:
            self.longitudinal = NoiseKind(**LONGITUDINAL.__dict__)
        if isinstance(self.lateral, dict):
            self.lateral = NoiseKind(**self.lateral)
        if isinstance(self.longitudinal, dict):
            self.longitudinal = NoiseKind(**self.longitudinal)
        for k in (self.lateral, self.longitudinal):
            k.extra_time_s = tuple(float(x) for x in k.extra_time_s)


def speed_scale(speed_mps: float) -> float:
    """CIL's steer-noise scale, 25 / (2.3 v_kmh + 5): 5 at standstill, ~1 at 6 m/s."""
    return 25.0 / (2.3 * speed_mps * 3.6 + 5.0)


class Noiser:
    """A triangular perturbation in simulated time; `value(t)` advances its state machine.

    The state machine follows CIL's `is_time_for_noise`: idle -> (second tick, onset draw) ->
    ramping up for T -> ramping down for T -> idle (new T). `t` must not decrease.
    """

    def __init__(self, kind: NoiseKind, rng: np.random.Generator):
        self.kind = kind
        self.rng = rng
        j = int(kind.intensity_jitter)
        self.intensity = int(kind.intensity + rng.integers(-j, j + 1))
        self.duration = self._draw_duration()
        self.second_counter = 0.0
        self.start = None            # onset time of the current event
        self.sign = 1.0

    def _draw_duration(self) -> float:
        lo, hi = self.kind.extra_time_s
        return self.kind.min_time_s + int(self.rng.integers(round(lo * 100), round(hi * 100) + 1)) / 100

    def shape(self, tau: float) -> float:
        """Unsigned noise tau seconds after an onset: up for T, capped, then down for T."""
        T = self.duration
        if tau < 0 or tau >= 2 * T:
            return 0.0
        slope = self.kind.rate * self.intensity
        return min(self.kind.cap, slope * min(tau, 2 * T - tau))

    def value(self, t: float) -> tuple[float, bool]:
        """(signed noise, active) at simulated time t."""
        eps = 1e-9
        second = t - self.second_counter >= 1.0 - eps
        if second:
            self.second_counter = t
        if self.start is not None:
            tau = t - self.start
            if tau < 2 * self.duration - eps:
                return self.sign * self.shape(tau), True
            self.start = None                       # the event is over: new duration
            self.duration = self._draw_duration()
            return 0.0, False
        if second and int(self.rng.integers(0, 61)) < self.kind.frequency:
            self.start = t
            self.sign = 1.0 if self.rng.integers(0, 2) else -1.0
            return 0.0, True                        # tau = 0: the ramp starts from 0
        return 0.0, False


@dataclass
class Perturbation:
    """What the episode noiser did to one action."""

    steer: float = 0.0        # added to steer (after speed scaling, before clipping)
    long: float = 0.0         # > 0 added to throttle, < 0 its magnitude added to brake
    lateral_on: bool = False
    longitudinal_on: bool = False

    @property
    def any(self) -> bool:
        return self.lateral_on or self.longitudinal_on


class EpisodeNoiser:
    """Both kinds for one episode; each switched on or off for the whole episode."""

    def __init__(self, cfg: NoiseConfig, rng: np.random.Generator, lateral: bool,
                 longitudinal: bool):
        self.lateral = Noiser(cfg.lateral, rng) if lateral else None
        self.longitudinal = Noiser(cfg.longitudinal, rng) if longitudinal else None

    def __call__(self, clean: Control, speed_mps: float, t: float) -> tuple[Control, Perturbation]:
        """The executed action for the clean expert action at time t (the clean one is kept
        unchanged: it is the label)."""
        steer, throttle, brake = clean.steer, clean.throttle, clean.brake
        p = Perturbation()
        if self.lateral is not None:
            n, on = self.lateral.value(t)
            p.lateral_on = on
            if on:
                p.steer = n * speed_scale(speed_mps)
                steer = float(np.clip(steer + p.steer, -1.0, 1.0))
        if self.longitudinal is not None:
            n, on = self.longitudinal.value(t)
            p.longitudinal_on = on
            if on:
                p.long = n
                if n > 0:
                    throttle = float(np.clip(throttle + n, 0.0, 1.0))
                else:
                    brake = float(np.clip(brake - n, 0.0, 1.0))
        return Control(steer, throttle, brake), p


def episode_flags(seed: int, index: int, cfg: NoiseConfig) -> tuple[bool, bool]:
    """Which kinds are on for episode `index` of a dataset with `seed` (independent draws)."""
    u = np.random.default_rng([int(seed), int(index), 101]).random(2)
    return bool(u[0] < cfg.lateral_share), bool(u[1] < cfg.longitudinal_share)


def triangle_peak(kind: NoiseKind, intensity: int, duration: float) -> float:
    return min(kind.cap, kind.rate * intensity * duration)


__all__ = ["NoiseKind", "NoiseConfig", "Noiser", "EpisodeNoiser", "Perturbation", "LATERAL",
           "LONGITUDINAL", "speed_scale", "episode_flags", "triangle_peak"]
