"""Weather and lighting: parameters (recorded per frame), presets, per-episode sampling and drift.

The parameters mirror CARLA's `WeatherParameters` (same names, same 0-100 ranges) so the numbers
read the same way:

| field | range | meaning |
|---|---|---|
| sun_altitude_angle | -90..90 deg | sun elevation; below ~-6 deg it is night |
| sun_azimuth_angle | 0..360 deg | world frame, counter-clockwise from +x (east), like yaw |
| cloudiness | 0..100 | cloud cover: greyer sky, weaker direct sun |
| precipitation | 0..100 | rain: streaks, haze, darker sky |
| precipitation_deposits | 0..100 | puddles: extra gloss on the road |
| wetness | 0..100 | wet surfaces: darker, glossier road |
| fog_density | 0..100 | distance fog; 100 is about 35 m visibility |
| fog_distance | >= 0 m | fog starts this far from the camera |
| wind_intensity | 0..100 | slants the rain streaks |

`sample_weather(rng)` draws an episode's start weather (a preset plus jitter), and
`Weather.drift(rng, dt)` moves it during the episode: the sun's azimuth turns 0.25 deg/s and
its altitude, the clouds, fog and wind follow bounded random walks (a few units a minute); rain
drifts slowly down, clouds stay above the rain, wetness follows the rain (drying slowly) and
puddles follow wetness (like CARLA's `dynamic_weather.py`, but random and seeded). `Weather.lighting()` derives what the renderer
uses (sun direction and colour, ambient, sky and fog colours, night factor).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from bevkit import BevkitError

_RANGES = {
    "sun_altitude_angle": (-90.0, 90.0), "sun_azimuth_angle": (0.0, 360.0),
    "cloudiness": (0.0, 100.0), "precipitation": (0.0, 100.0),
    "precipitation_deposits": (0.0, 100.0), "wetness": (0.0, 100.0),
    "fog_density": (0.0, 100.0), "fog_distance": (0.0, 1000.0), "wind_intensity": (0.0, 100.0),
}


@dataclass(frozen=True)
class Weather:
    sun_altitude_angle: float = 60.0
    sun_azimuth_angle: float = 135.0
    cloudiness: float = 10.0
    precipitation: float = 0.0
    precipitation_deposits: float = 0.0
    wetness: float = 0.0
    fog_density: float = 0.0
    fog_distance: float = 0.0
    wind_intensity: float = 10.0
    name: str = "custom"

    def __post_init__(self):
        for k, (lo, hi) in _RANGES.items():
            v = getattr(self, k)
            if not math.isfinite(v):
                raise BevkitError(f"weather {k} must be finite, got {v}")
            if k == "sun_azimuth_angle":
                object.__setattr__(self, k, float(v) % 360.0)
            elif not lo <= v <= hi:
                raise BevkitError(f"weather {k} must be in [{lo}, {hi}], got {v}")

    # records ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (round(float(v), 4) if k != "name" else v) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "Weather":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def key(self, angle_step: float = 1.0, step: float = 2.5) -> tuple:
        """Quantised parameters (angles to `angle_step` degrees, the rest to `step` units):
        the renderer's light maps and sky are cached on this, so slow drift costs a rebuild
        only every few seconds of simulated time."""
        out = ["maps"]
        for k in _RANGES:
            q = angle_step if k.startswith("sun_") else step
            out.append(int(round(getattr(self, k) / q)))
        return tuple(out)

    # dynamics --------------------------------------------------------------------------
    @classmethod
    def sample(cls, rng: np.random.Generator, presets=None) -> "Weather":
        return sample_weather(rng, presets)

    def drift(self, rng: np.random.Generator, dt: float, speed: float = 1.0) -> "Weather":
        """The weather dt seconds later. `speed` scales every rate (1: changes over minutes)."""
        k = dt * speed
        if k <= 0:
            return self

        def ou(x, mean, rate, sigma, lo=0.0, hi=100.0):
            x = x + rate * (mean - x) * k + sigma * math.sqrt(k) * float(rng.standard_normal())
            return min(hi, max(lo, x))

        alt = ou(self.sun_altitude_angle, self.sun_altitude_angle, 0.0, 0.35, -90.0, 90.0)
        az = (self.sun_azimuth_angle + 0.25 * k) % 360.0
        cloud = ou(self.cloudiness, self.cloudiness, 0.0, 0.8)
        rain = ou(self.precipitation, self.precipitation * 0.98, 0.01, 0.8)
        if cloud < rain:               # rain needs clouds
            cloud = min(100.0, rain + 5.0)
        wet_target = max(rain, self.wetness * 0.999)
        wet = min(100.0, max(0.0, self.wetness + (wet_target - self.wetness) * min(1.0, 0.05 * k)))
        dep = self.precipitation_deposits
        deposits = min(100.0, max(0.0, dep + (0.6 * rain - dep) * min(1.0, 0.01 * k)))
        fog = ou(self.fog_density, self.fog_density, 0.0, 0.5)
        wind = ou(self.wind_intensity, self.wind_intensity, 0.0, 1.0)
        return replace(self, sun_altitude_angle=alt, sun_azimuth_angle=az, cloudiness=cloud,
                       precipitation=rain, wetness=wet, precipitation_deposits=deposits,
                       fog_density=fog, wind_intensity=wind)

    # derived lighting ------------------------------------------------------------------
    def lighting(self) -> "Lighting":
        return _lighting(self)


PRESETS: dict[str, Weather] = {
    "noon": Weather(70.0, 135.0, 10.0, name="noon"),
    "clear": Weather(45.0, 60.0, 5.0, name="clear"),
    "cloudy": Weather(55.0, 200.0, 80.0, wind_intensity=30.0, name="cloudy"),
    "sunset": Weather(4.0, 180.0, 25.0, name="sunset"),
    "night": Weather(-40.0, 90.0, 15.0, name="night"),
    "fog": Weather(35.0, 45.0, 60.0, fog_density=55.0, fog_distance=2.0, name="fog"),
    "rain": Weather(40.0, 300.0, 90.0, precipitation=70.0, precipitation_deposits=50.0,
                    wetness=80.0, fog_density=8.0, wind_intensity=40.0, name="rain"),
    "wet": Weather(50.0, 120.0, 40.0, wetness=70.0, precipitation_deposits=30.0, name="wet"),
    "wet_sunset": Weather(6.0, 0.0, 60.0, wetness=60.0, precipitation_deposits=40.0,
                          name="wet_sunset"),
    "rain_night": Weather(-30.0, 0.0, 90.0, precipitation=60.0, precipitation_deposits=50.0,
                          wetness=80.0, fog_density=10.0, wind_intensity=30.0,
                          name="rain_night"),
}


def preset(name: str) -> Weather:
    if name not in PRESETS:
        raise BevkitError(f"unknown weather '{name}'; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def sample_weather(rng: np.random.Generator, presets=None) -> Weather:
    """An episode's start weather: a preset drawn uniformly (from `presets`, default all), then
    jittered (sun position, clouds, fog, rain) so no two episodes look the same."""
    names = list(presets) if presets else list(PRESETS)
    for n in names:
        preset(n)
    base = PRESETS[names[int(rng.integers(len(names)))]]

    def j(v, s, lo=0.0, hi=100.0):
        return float(min(hi, max(lo, v + s * rng.standard_normal())))

    alt_sigma = 3.0 if abs(base.sun_altitude_angle) < 15 else 10.0
    return replace(base,
                   sun_altitude_angle=j(base.sun_altitude_angle, alt_sigma, -90.0, 90.0),
                   sun_azimuth_angle=float(rng.uniform(0.0, 360.0)),
                   cloudiness=j(base.cloudiness, 8.0),
                   precipitation=j(base.precipitation, 8.0) if base.precipitation else 0.0,
                   wetness=j(base.wetness, 8.0) if base.wetness else 0.0,
                   fog_density=j(base.fog_density, 8.0) if base.fog_density else 0.0,
                   wind_intensity=j(base.wind_intensity, 10.0))


# ------------------------------------------------------------------------------------------
# lighting


@dataclass(frozen=True)
class Lighting:
    sun_dir: np.ndarray        # (3,) unit vector towards the sun, world frame
    sun_bgr: np.ndarray        # (3,) direct light (0 at night), multiplies albedo
    ambient_bgr: np.ndarray    # (3,) sky light
    sky_zenith: np.ndarray     # (3,) BGR 0-255
    sky_horizon: np.ndarray    # (3,) BGR 0-255
    fog_bgr: np.ndarray        # (3,) BGR 0-255
    fog_beta: float            # extinction per metre
    fog_start: float
    night: float               # 0 day .. 1 full night: lamps and headlights lit
    wet: float                 # 0..1
    puddles: float             # 0..1
    rain: float                # 0..1
    wind: float                # 0..1
    sun_visible: float         # 0..1 strength of the sun disc / glow
    cloud: float = 0.0         # 0..1


def _mix(a, b, t):
    return np.asarray(a, float) * (1 - t) + np.asarray(b, float) * t


def _lighting(w: Weather) -> Lighting:
    alt = math.radians(w.sun_altitude_angle)
    az = math.radians(w.sun_azimuth_angle)
    sun_dir = np.array([math.cos(alt) * math.cos(az), math.cos(alt) * math.sin(az),
                        math.sin(alt)])
    cloud = w.cloudiness / 100.0
    rain = w.precipitation / 100.0
    # day factor: 1 above ~8 deg, 0 below -6 deg (civil twilight)
    day = min(1.0, max(0.0, (w.sun_altitude_angle + 6.0) / 14.0))
    day = day * day * (3 - 2 * day)
    night = 1.0 - day
    # low sun is warm (BGR), high sun white
    warm = min(1.0, max(0.0, 1.0 - w.sun_altitude_angle / 25.0))
    sun_col = _mix((1.0, 0.98, 0.95), (0.45, 0.7, 1.05), warm)
    direct = max(0.0, math.sin(alt)) ** 0.5 * (1.0 - 0.8 * cloud) * (1.0 - 0.3 * rain)
    sun_bgr = sun_col * 0.75 * direct * day
    amb_day = _mix((0.52, 0.48, 0.45), (0.62, 0.62, 0.62), cloud) * (1.0 - 0.25 * rain)
    amb_day = _mix(amb_day, amb_day * np.array([0.8, 0.85, 1.0]), warm * (1 - cloud))
    amb_night = np.array([0.12, 0.09, 0.08])
    ambient = _mix(amb_night, amb_day, day)
    # sky
    zen_clear = _mix((235, 160, 90), (150, 110, 110), warm)
    hor_clear = _mix((245, 215, 185), (120, 170, 250), warm)
    grey = _mix((200, 196, 192), (120, 118, 116), rain)
    zen = _mix(zen_clear, grey * 0.92, cloud)
    hor = _mix(hor_clear, grey, cloud)
    zen_night = np.array([40, 18, 10.0])
    hor_night = np.array([60, 40, 30.0])
    zen = _mix(zen_night, zen, day)
    hor = _mix(hor_night, hor, day)
    fog_density = w.fog_density / 100.0
    fog_day = _mix(hor, (205, 205, 200), min(1.0, fog_density * 1.5))
    fog_bgr = _mix(np.array([45, 38, 35.0]), fog_day, day)
    beta = 0.0025 + 0.08 * fog_density ** 1.3 + 0.012 * rain
    if fog_density > 0.05:
        hor = _mix(hor, fog_bgr, min(1.0, fog_density * 1.6))
        zen = _mix(zen, fog_bgr, min(1.0, fog_density * 1.2))
    return Lighting(sun_dir=sun_dir, sun_bgr=sun_bgr, ambient_bgr=ambient, sky_zenith=zen,
                    sky_horizon=hor, fog_bgr=fog_bgr, fog_beta=beta,
                    fog_start=float(w.fog_distance), night=night,
                    wet=max(w.wetness, w.precipitation) / 100.0,
                    puddles=w.precipitation_deposits / 100.0, rain=rain,
                    wind=w.wind_intensity / 100.0,
                    sun_visible=day * (1 - cloud) * (1 - fog_density) if alt > -0.05 else 0.0,
                    cloud=cloud)
