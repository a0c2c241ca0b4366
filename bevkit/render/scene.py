"""The CPU camera renderer (SPEC 8): three pinhole cameras, no GPU, no OpenGL.

How a frame is drawn (`CameraRenderer.render`):
1. Sky: a cached gradient-and-cloud panorama for the current weather, sliced by each camera's
   world yaw, plus the sun's glow at its true projection.
2. Ground: each camera's ground rows are a perspective warp (`cv2.warpPerspective`, inverse
   map) of the town's top-down ground texture (`ground.py`); rows far away sample coarser mip
   levels. Light, distance fog, wet gloss (masked to asphalt), the ego's headlight pool and
   street-lamp pools are per-pixel maps cached per (quantised) weather, applied with cv2 ops.
3. Boxes: vehicles (chassis, body, cabin with glass, head/tail/brake lights), pedestrians (legs,
   torso, head in varied clothing), buildings, props (street lamps lit at night, bins), traffic
   light poles with housings whose three lamps show the light state (near-side or far-side by
   the town's style). Objects are culled by distance and azimuth, then put in a depth order that
   is exact for disjoint convex footprints seen from the cameras' common centre (pairwise
   ray tests on the footprints, resolved by relaxation), back faces are culled, faces are shaded
   (sun direction, ambient, the ego's headlights), fogged by distance, clipped against the near
   plane and a guard band, and filled far to near (painter's algorithm).
4. Rain: pre-generated streak layers, chosen by the frame time, added on top.
Everything is a deterministic function of (town, rig, seed, snapshot, weather): same inputs give
the same bytes.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from bevkit.geometry import box_corners
from bevkit.render.camera import CameraRig, default_rig
from bevkit.render.ground import GroundTexture, ground_texture
from bevkit.render.weather import PRESETS, Lighting, Weather
from bevkit.sim.state import Snapshot
from bevkit.sim.town import Town

SHIFT = 4                     # sub-pixel bits for cv2 fills
NEAR = 0.15                   # near plane [m]
GUARD = 3.0                   # guard band |x|, |y| <= GUARD * z after clipping
LOD_M = 40.0                 # vehicles beyond this lose chassis and unlit lamps
MIN_AREA = 0.3               # faces smaller than this [px^2] are skipped
GAIN_SCALE = 2.0              # ground gain maps store gain / GAIN_SCALE * 255

RANGE = {"vehicle": 90.0, "pedestrian": 60.0, "building": 140.0, "prop": 70.0, "light": 110.0}

GLASS = np.array([72.0, 58.0, 48.0])
DARK = np.array([28.0, 28.0, 30.0])
SKIN = np.array([[120, 160, 215], [90, 130, 190], [60, 95, 150], [45, 65, 105]], float)
BUILDING_PALETTE = np.array([[150, 160, 175], [120, 130, 150], [170, 175, 180], [95, 110, 140],
                             [135, 150, 160], [110, 120, 125], [160, 150, 140], [80, 95, 125],
                             [180, 185, 200], [125, 115, 105]], float)
LAMP_ON = {0: (90, 255, 60), 1: (40, 210, 255), 2: (50, 50, 255)}        # BGR green, yellow, red
LAMP_OFF = {0: (30, 55, 25), 1: (25, 50, 65), 2: (30, 30, 70)}
HEAD_DAY = np.array([200.0, 215.0, 220.0])
HEAD_ON = np.array([235.0, 250.0, 255.0])
TAIL_DAY = np.array([40.0, 40.0, 140.0])
TAIL_ON = np.array([60.0, 60.0, 255.0])
STREET_LAMP_ON = np.array([150.0, 225.0, 255.0])

# vehicle templates: parts (x0, x1 as fractions of length; half-width fraction; z0, z1 as
# fractions of height; side role; top role) and decals (part, face, s0, s1, z0, z1, role).
# roles: 0 body, 1 dark, 2 glass, 3 cargo, 4 skin
_VEH_PARTS = {
    0: [(-0.42, 0.42, 0.46, 0.0, 0.16, 1, 1), (-0.5, 0.5, 0.5, 0.14, 0.56, 0, 0),
        (-0.33, 0.17, 0.44, 0.56, 1.0, 2, 0)],                                   # car
    1: [(-0.44, 0.44, 0.46, 0.0, 0.14, 1, 1), (-0.5, 0.5, 0.5, 0.12, 0.52, 0, 0),
        (-0.5, 0.28, 0.48, 0.52, 1.0, 2, 0)],                                    # van
    2: [(-0.5, 0.5, 0.46, 0.0, 0.2, 1, 1), (-0.5, 0.2, 0.5, 0.2, 1.0, 3, 3),
        (0.24, 0.5, 0.5, 0.2, 0.8, 0, 0)],                                       # truck
    3: [(-0.5, 0.5, 0.12, 0.0, 0.5, 1, 1), (-0.22, 0.12, 0.45, 0.45, 0.84, 0, 0),
        (-0.12, 0.04, 0.26, 0.86, 1.0, 4, 4)],                                   # bicycle
}
_VEH_DECALS = {  # role: 0 headlight, 1 tail light, 2 glass
    0: [(1, 0, 0.06, 0.27, 0.34, 0.46, 0), (1, 0, 0.73, 0.94, 0.34, 0.46, 0),
        (1, 2, 0.06, 0.25, 0.36, 0.48, 1), (1, 2, 0.75, 0.94, 0.36, 0.48, 1)],
    1: [(1, 0, 0.06, 0.24, 0.3, 0.42, 0), (1, 0, 0.76, 0.94, 0.3, 0.42, 0),
        (1, 2, 0.05, 0.18, 0.3, 0.45, 1), (1, 2, 0.82, 0.95, 0.3, 0.45, 1)],
    2: [(2, 0, 0.06, 0.22, 0.24, 0.33, 0), (2, 0, 0.78, 0.94, 0.24, 0.33, 0),
        (1, 2, 0.05, 0.18, 0.22, 0.3, 1), (2, 0, 0.08, 0.92, 0.5, 0.76, 2)],
    3: [(0, 0, 0.0, 1.0, 0.3, 0.42, 0), (0, 2, 0.0, 1.0, 0.3, 0.42, 1),
        (0, 0, 0.0, 0.0, 0.0, 0.0, 0), (0, 0, 0.0, 0.0, 0.0, 0.0, 0)],
}
_NP = 3
_ND = 4
_VP = np.array([_VEH_PARTS[k] for k in range(4)], float)          # (4, 3, 7)
_VD = np.array([_VEH_DECALS[k] for k in range(4)], float)         # (4, 4, 7)


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _hash01(i, salt=0):
    """Deterministic pseudo-random in [0, 1) from integers (vectorised)."""
    x = (np.asarray(i, np.uint64) * np.uint64(2654435761) + np.uint64(salt * 40503 + 12345))
    x ^= x >> np.uint64(13)
    x = x * np.uint64(1274126177)
    x ^= x >> np.uint64(16)
    return (x % np.uint64(1 << 20)).astype(np.float64) / float(1 << 20)


def _sub_boxes(xy, yaw, length, width, x0, x1, hw):
    """Footprints (N,4,2) of sub-boxes spanning [x0, x1] * length along and +-hw * width."""
    c, s = np.cos(yaw), np.sin(yaw)
    cx = (x0 + x1) / 2 * length
    centre = xy + np.stack([c * cx, s * cx], -1)
    return box_corners(centre, yaw, (x1 - x0) * length, 2 * hw * width)


def _ray_entry(c, ang, quads):
    """Distance along rays from point c at world angles ang (P,) to their first hit of quads
    (P,4,2); inf where they miss."""
    d = np.stack([np.cos(ang), np.sin(ang)], -1)[:, None, :]
    p = quads
    e = np.roll(quads, -1, axis=1) - p
    w = p - c
    den = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / den
        s = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den
    ok = (np.abs(den) > 1e-12) & (s >= -1e-9) & (s <= 1 + 1e-9) & (t > 0)
    return np.where(ok, t, np.inf).min(-1)


def _clip_poly(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (K,3) against the near plane and
    the guard band; returns (M,3), M may be 0."""
    planes = ((0.0, 0.0, 1.0, -NEAR), (-1.0, 0.0, GUARD, 0.0), (1.0, 0.0, GUARD, 0.0),
              (0.0, -1.0, GUARD, 0.0), (0.0, 1.0, GUARD, 0.0))
    pts = [tuple(p) for p in poly]
    for a, b, cc, dd in planes:
        if not pts:
            break
        out = []
        n = len(pts)
        for i in range(n):
            p, q = pts[i], pts[(i + 1) % n]
            fp = a * p[0] + b * p[1] + cc * p[2] + dd
            fq = a * q[0] + b * q[1] + cc * q[2] + dd
            if fp >= 0:
                out.append(p)
            if (fp >= 0) != (fq >= 0):
                t = fp / (fp - fq)
                out.append(tuple(p[k] + t * (q[k] - p[k]) for k in range(3)))
        pts = out
    return np.asarray(pts, np.float64).reshape(-1, 3)


class CameraRenderer:
    """Renders the rig's cameras for one town.

    `render(snap, weather)` -> {camera name: HxWx3 uint8 BGR}. `stage_ms` holds the last
    frame's cost by stage (sky, ground, boxes, weather) when `profile=True`.
    """

    def __init__(self, town: Town, rig: CameraRig | None = None, weather: Weather | None = None,
                 *, px_per_m: float = 8.0, seed: int = 0, profile: bool = False):
        self.town = town
        self.rig = rig or default_rig()
        self.weather = weather or PRESETS["noon"]
        self.seed = int(seed)
        self.profile = profile
        self.stage_ms: dict = {}
        for cam in self.rig:
            if abs(cam.roll_deg) > 1e-9:
                raise ValueError("the renderer supports cameras without roll")
        self.ground: GroundTexture = ground_texture(town, px_per_m, seed=0)
        self._cache: dict = {}
        self._setup_cameras()
        self._setup_static()

    # ------------------------------------------------------------------------------ setup
    def _setup_cameras(self):
        g = self.ground
        self._cams = []
        yaws = []
        for cam in self.rig:
            K = cam.K
            f = cam.focal
            cx, cy = cam.principal_point
            R = cam.R_cam_from_ego
            H, W = cam.height, cam.width
            # first ground row: rows whose centre ray points below the horizon (pitch >= -fov)
            v = np.arange(H, dtype=np.float64)
            ray_ego_z = (R.T @ np.stack([np.zeros(H), (v - cy) / f, np.ones(H)]))[2]
            below = ray_ego_z < -1e-4
            vg0 = int(np.argmax(below)) if below.any() else H
            # per-pixel ground point of every ground row (ego frame) and its distance
            uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(vg0, H, dtype=np.float64))
            rays = np.stack([(uu - cx) / f, (vv - cy) / f, np.ones_like(uu)], -1) @ R
            t = np.where(rays[..., 2] < -1e-6, -cam.z / np.minimum(rays[..., 2], -1e-6), 1e4)
            t = np.minimum(t, 1e4)
            gp = cam.position + rays * t[..., None]
            dist = t * np.linalg.norm(rays, axis=-1)
            # mip level per row from the pixel footprint at the centre column
            col = int(round(cx))
            levels = []
            for r in range(H - vg0):
                if r + 1 < H - vg0:
                    dv = np.linalg.norm(gp[r + 1, col, :2] - gp[r, col, :2])
                else:
                    dv = np.linalg.norm(gp[r, col, :2] - gp[r - 1, col, :2]) if r else 0.01
                du = np.linalg.norm(gp[r, min(col + 1, W - 1), :2] - gp[r, col, :2])
                tpp = math.sqrt(max(dv, 1e-6) * max(du, 1e-6)) * g.px_per_m
                levels.append(int(np.clip(math.floor(math.log2(max(tpp, 1e-6)) + 0.2), 0,
                                          len(g.levels) - 1)))
            bands = []
            r0 = 0
            for r in range(1, len(levels) + 1):
                if r == len(levels) or levels[r] != levels[r0]:
                    bands.append((vg0 + r0, vg0 + r, levels[r0]))
                    r0 = r
            self._cams.append({
                "cam": cam, "K": K, "f": f, "cx": cx, "cy": cy, "W": W, "H": H, "vg0": vg0,
                "dist": dist.astype(np.float32), "gp": gp[..., :2].astype(np.float32),
                "bands": bands, "tan_u": (W / 2 + 2) / f, "tan_v": (H / 2 + 2) / f,
            })
            yaws.append(math.radians(cam.yaw_deg))
            half = math.radians(cam.fov_deg) / 2
            half_v = math.atan((H / 2) / f)
            self._cams[-1]["half"] = math.atan(math.hypot(math.tan(half), math.tan(half_v)))
        self._az_lo = min(y - c["half"] for y, c in zip(yaws, self._cams))
        self._az_hi = max(y + c["half"] for y, c in zip(yaws, self._cams))
        pos = np.array([c.position for c in self.rig])
        self._shared_centre = bool(np.abs(pos - pos.mean(0)).max() < 1e-6)
        self._centre_ego = pos.mean(0)
        # rain streak and glow sprites
        self._sprite = self._glow_sprite(41)

    def _setup_static(self):
        town = self.town
        b = town.buildings
        nb = len(b)
        hb = _hash01(np.arange(nb), 1)
        bfoot = box_corners(b[:, :2], b[:, 4], b[:, 2], b[:, 3]) if nb else np.zeros((0, 4, 2))
        bcol = BUILDING_PALETTE[(hb * len(BUILDING_PALETTE)).astype(int) % len(BUILDING_PALETTE)]
        bcol = bcol * (0.9 + 0.2 * _hash01(np.arange(nb), 2))[:, None]
        p = town.props
        light_poles = np.array([lt.pole_xy for lt in town.lights]).reshape(-1, 2)
        is_signal = np.zeros(len(p), bool)
        if len(p) and len(light_poles):
            dd = np.linalg.norm(p[:, None, :2] - light_poles[None], axis=-1).min(1)
            is_signal = dd < 0.05
        is_post = (p[:, 5] >= 4.5) & (p[:, 2] < 0.5) & ~is_signal if len(p) else is_signal
        pfoot = box_corners(p[:, :2], p[:, 4], p[:, 2], p[:, 3]) if len(p) else np.zeros((0, 4, 2))
        pcol = np.where(is_post[:, None] | is_signal[:, None], np.array([[70.0, 72, 75]]),
                        np.array([[60.0, 85, 70]]))
        # lamp heads on street-light posts
        posts = p[is_post]
        lamp_foot = box_corners(posts[:, :2], posts[:, 4], np.full(len(posts), 0.7),
                                np.full(len(posts), 0.35)) if len(posts) else np.zeros((0, 4, 2))
        # traffic-light housings
        style = town.light_style
        hz0, hz1 = (2.9, 4.3) if style == "near" else (4.0, 5.4)
        nl = len(town.lights)
        if nl:
            hy = np.array([lt.housing_yaw for lt in town.lights])
            pole = np.array([lt.pole_xy for lt in town.lights])
            hc = pole + 0.38 * np.stack([np.cos(hy), np.sin(hy)], -1)
            hfoot = box_corners(hc, hy, np.full(nl, 0.42), np.full(nl, 0.55))
        else:
            hy = np.zeros(0)
            hfoot = np.zeros((0, 4, 2))
        self._static = {
            "building": dict(foot=bfoot, z0=np.zeros(nb), z1=b[:, 5], col=bcol,
                             top=bcol * 0.55),
            "prop": dict(foot=pfoot, z0=np.zeros(len(p)), z1=p[:, 5], col=pcol, top=pcol),
            "lamp": dict(foot=lamp_foot, z0=posts[:, 5] - 0.22, z1=posts[:, 5],
                         col=np.tile([[80.0, 82, 85]], (len(posts), 1)),
                         top=np.tile([[80.0, 82, 85]], (len(posts), 1))),
            "housing": dict(foot=hfoot, z0=np.full(nl, hz0), z1=np.full(nl, hz1),
                            col=np.tile([[40.0, 40, 38]], (nl, 1)),
                            top=np.tile([[40.0, 40, 38]], (nl, 1))),
        }
        for k, d in self._static.items():
            d["centre"] = d["foot"].mean(1) if len(d["foot"]) else np.zeros((0, 2))
            d["radius"] = (np.linalg.norm(d["foot"] - d["centre"][:, None], axis=-1).max(1)
                           if len(d["foot"]) else np.zeros(0))
        self._housing_z = (hz0, hz1)

    @staticmethod
    def _glow_sprite(n):
        r = np.hypot(*np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n)))
        return (np.clip(1 - r, 0, 1) ** 2.2).astype(np.float32)

    # ----------------------------------------------------------------------- per weather
    def _weather_maps(self, w: Weather):
        key = w.key(0.5)
        if key in self._cache:
            return self._cache[key]
        if len(self._cache) > 16:
            self._cache.clear()
        L = w.lighting()
        out = {"L": L, "cams": []}
        sun_g = L.sun_bgr * max(0.0, L.sun_dir[2])
        base = (L.ambient_bgr + sun_g) * (1.0 - 0.35 * L.wet)
        rng = np.random.default_rng([self.seed, 7])
        for c in self._cams:
            d = c["dist"].astype(np.float64)
            T = np.exp(-L.fog_beta * np.maximum(0.0, d - L.fog_start))[..., None]
            gp = c["gp"].astype(np.float64)
            # ego headlight pool, ego front at +2.2 m
            hx, hy = gp[..., 0] - 2.2, gp[..., 1]
            r = np.hypot(hx, hy)
            phi = np.abs(np.arctan2(hy, np.maximum(hx, 1e-3)))
            pool = (np.clip(1 - phi / 0.6, 0, 1) ** 1.5 * _smooth((r - 0.5) / 4.0)
                    / (1 + (r / 16.0) ** 2) * (hx > 0))
            light = base + L.night * 1.5 * pool[..., None] * np.array([0.95, 1.0, 1.0])
            G = T * light
            F = (1 - T) * L.fog_bgr
            fres = 0.25 + 0.75 * (1 - np.exp(-d / 30.0))
            wet_k = L.wet * (0.75 + 0.25 * L.puddles)
            refl = (0.55 * L.sky_horizon + 0.45 * L.sky_zenith) * (0.3 + 0.7 * (1 - L.night)) \
                + L.night * 60.0 * pool[..., None]
            R = T * wet_k * 0.42 * fres[..., None] * refl
            cm = {
                "G": np.clip(G / GAIN_SCALE * 255 + 0.5, 0, 255).astype(np.uint8),
                "F": np.clip(F + 0.5, 0, 255).astype(np.uint8),
                "R": np.clip(R + 0.5, 0, 255).astype(np.uint8) if wet_k > 0.03 else None,
                "T": np.clip(np.repeat(T, 3, -1) * 255 + 0.5, 0, 255).astype(np.uint8)
                if L.night > 0.05 else None,
            }
            cm["sky"] = self._sky_panorama(c, L, rng)
            out["cams"].append(cm)
        # rain streak layers
        if L.rain > 0.02:
            out["rain"] = [[self._streaks(c, L, rng) for _ in range(4)] for c in self._cams]
        self._cache[key] = out
        return out

    def _sky_panorama(self, c, L: Lighting, rng):
        """Sky rows for all world yaws: (vg0, P + W, 3) with P = columns per turn."""
        f, W, vg0, cy = c["f"], c["W"], c["vg0"], c["cy"]
        if vg0 == 0:
            return None
        P = int(round(2 * math.pi * f))
        v = np.arange(vg0, dtype=np.float64)
        elev = np.arctan2(cy - v, f) + math.radians(c["cam"].pitch_deg) * -1
        t = _smooth(np.clip(elev / math.radians(35), 0, 1)) ** 0.7
        grad = L.sky_horizon[None] * (1 - t[:, None]) + L.sky_zenith[None] * t[:, None]
        sky = np.repeat(grad[:, None, :], P + W, axis=1)
        cloud = self.weather_cloud(vg0, P, f, rng)
        cl = np.concatenate([cloud, cloud[:, :W]], 1)
        amount = min(1.0, L.cloud * 1.15)
        if amount > 0.01:
            a = np.clip((cl - (1 - amount)) / max(amount, 0.3), 0, 1)[..., None] * min(1, amount * 2)
            ccol = (L.sky_horizon * 0.35 + np.array([215.0, 215, 215]) * 0.65) \
                * (0.25 + 0.75 * (1 - L.night)) * (1 - 0.45 * L.rain)
            ccol = ccol * (1 - L.fog_beta * 3)
            sky = sky * (1 - a * 0.85) + ccol * a * 0.85
        if L.night > 0.5:  # a few stars
            n = int(P * vg0 / 400 * (1 - L.cloud))
            ys = rng.integers(0, max(1, vg0 - 5), n)
            xs = rng.integers(0, P, n)
            bright = rng.uniform(60, 160, n) * (L.night - 0.5) * 2
            sky[ys, xs] += bright[:, None]
            sky[ys, xs + P * (xs < W)] = sky[ys, xs]
        return np.clip(sky + 0.5, 0, 255).astype(np.uint8)

    def weather_cloud(self, rows, P, f, rng):
        key = ("cloud", rows, P)
        if key not in self._cache:
            r2 = np.random.default_rng([self.seed, 11])
            small = r2.standard_normal((rows // 6 + 3, P // 12 + 1)).astype(np.float32)
            small = np.concatenate([small, small[:, :4]], 1)
            big = cv2.resize(small, ((P // 12 + 5) * 12, (rows // 6 + 3) * 6),
                             interpolation=cv2.INTER_CUBIC)[:rows, :P]
            fine = cv2.resize(r2.standard_normal((rows // 2 + 2, P // 4 + 2)).astype(np.float32),
                              (P + 8, rows + 4), interpolation=cv2.INTER_LINEAR)[:rows, :P]
            n = big + 0.35 * fine
            n = (n - n.min()) / max(1e-6, n.max() - n.min())
            self._cache[key] = n
        return self._cache[key]

    def _streaks(self, c, L: Lighting, rng):
        H, W = c["H"], c["W"]
        img = np.zeros((H, W), np.uint8)
        n = int(420 * L.rain)
        x = rng.uniform(-20, W + 20, n)
        y = rng.uniform(-20, H, n)
        ln = rng.uniform(6, 16, n)
        slant = 0.15 + 0.5 * L.wind
        val = (rng.uniform(35, 80, n) * (0.35 + 0.65 * (1 - L.night))).astype(int)
        for i in range(n):
            p0 = (int(x[i] * 16), int(y[i] * 16))
            p1 = (int((x[i] - slant * ln[i]) * 16), int((y[i] + ln[i]) * 16))
            cv2.line(img, p0, p1, int(val[i]), 1, cv2.LINE_AA, 4)
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)

    # ------------------------------------------------------------------------- objects
    def _cull(self, centre, yaw, foot_centre, radius, rng_max):
        d = foot_centre - centre
        dist = np.hypot(d[:, 0], d[:, 1])
        az = np.arctan2(d[:, 1], d[:, 0]) - yaw
        az = (az + np.pi) % (2 * np.pi) - np.pi
        with np.errstate(invalid="ignore", divide="ignore"):
            ang = np.arcsin(np.clip(radius / np.maximum(dist, 1e-6), 0, 1))
        ok = (dist - radius < rng_max) & (az + ang >= self._az_lo) & (az - ang <= self._az_hi)
        return np.nonzero(ok | (dist <= radius))[0]

    def _collect(self, snap: Snapshot, centre, yaw, night: float):
        """Boxes and decals of everything near the rig, as flat arrays."""
        boxes = {k: [] for k in ("foot", "z0", "z1", "col", "top", "obj", "level", "emit_bot",
                                 "no_top", "hide")}
        decals = {k: [] for k in ("box", "face", "s0", "s1", "z0", "z1", "col", "emit",
                                  "show_")}
        obj_foot = []
        n_obj = 0
        n_box = 0

        def add_boxes(foot, z0, z1, col, top, obj, level, emit_bot=None, no_top=None,
                      hide=None):
            nonlocal n_box
            boxes["foot"].append(foot)
            boxes["z0"].append(z0)
            boxes["z1"].append(z1)
            boxes["col"].append(col)
            boxes["top"].append(top)
            boxes["obj"].append(obj)
            boxes["level"].append(level)
            boxes["emit_bot"].append(np.zeros(len(z0), bool) if emit_bot is None else emit_bot)
            boxes["no_top"].append(np.zeros(len(z0), bool) if no_top is None else no_top)
            boxes["hide"].append(np.zeros(len(z0), bool) if hide is None else hide)
            first = n_box
            n_box += len(z0)
            return first

        def add_decals(box, face, s0, s1, z0, z1, col, emit, show=None):
            decals["show_"].append(np.ones(len(box), bool) if show is None else show)
            decals["box"].append(box)
            decals["face"].append(face)
            decals["s0"].append(s0)
            decals["s1"].append(s1)
            decals["z0"].append(z0)
            decals["z1"].append(z1)
            decals["col"].append(col)
            decals["emit"].append(emit)

        # vehicles
        V = len(snap.veh_xy)
        if V:
            vxy = np.asarray(snap.veh_xy, float)
            rad = 0.5 * np.hypot(snap.veh_size[:, 0], snap.veh_size[:, 1])
            sel = self._cull(centre, yaw, vxy, rad, RANGE["vehicle"])
            if len(sel):
                k = np.clip(np.asarray(snap.veh_kind)[sel].astype(int), 0, 3)
                L_, W_ = snap.veh_size[sel, 0].astype(float), snap.veh_size[sel, 1].astype(float)
                hgt = np.asarray(snap.veh_height, float)[sel]
                xy, yw = vxy[sel], np.asarray(snap.veh_yaw, float)[sel]
                body = np.asarray(snap.veh_colour, float)[sel]
                n = len(sel)
                obj = n_obj + np.arange(n)
                obj_foot.append(box_corners(xy, yw, L_, W_))
                n_obj += n
                parts = _VP[k]                                    # (n, 3, 7)
                roles = np.stack([body, np.tile(DARK, (n, 1)), np.tile(GLASS, (n, 1)),
                                  body * 0.35 + 150.0,
                                  SKIN[(_hash01(np.arange(n) + V, 3) * 4).astype(int)]], 1)
                rep = lambda a: np.repeat(a, _NP, axis=0)  # noqa: E731
                pf = parts.reshape(-1, 7)
                foot = _sub_boxes(rep(xy), rep(yw), rep(L_), rep(W_), pf[:, 0], pf[:, 1], pf[:, 2])
                ri = np.arange(n * _NP) // _NP
                col = roles[ri, pf[:, 5].astype(int)]
                top = roles[ri, pf[:, 6].astype(int)]
                level = np.tile(np.arange(_NP), n).astype(float)
                # truck cargo and cab sit side by side: nearer one later
                is_truck = np.repeat(k == 2, _NP) & (level > 0)
                if is_truck.any():
                    dc = np.linalg.norm(foot.mean(1) - centre, axis=1)
                    level = np.where(is_truck, 1.0 + 0.5 * (dc.max() + 1 - dc) / (dc.max() + 1),
                                     level)
                far = np.linalg.norm(xy - centre, axis=1) > LOD_M
                part = np.tile(np.arange(_NP), n)
                first = add_boxes(foot, rep(hgt) * pf[:, 3], rep(hgt) * pf[:, 4], col, top,
                                  rep(obj), level, no_top=part == 0,
                                  hide=(part == 0) & rep(far) & (rep(k) != 3))
                dec = _VD[k].reshape(-1, 7)                       # (n*4, 7)
                di = np.arange(n * _ND) // _ND
                role = dec[:, 6].astype(int)
                brake = np.repeat(np.asarray(snap.veh_braking, bool)[sel], _ND)
                lit = night > 0.3
                head = HEAD_ON if lit else HEAD_DAY
                tail = np.where(brake[:, None], TAIL_ON, TAIL_ON * 0.75 if lit else TAIL_DAY)
                dcol = np.where(role[:, None] == 0, head, np.where(role[:, None] == 1, tail, GLASS))
                demit = np.where(role == 0, lit, np.where(role == 1, lit | brake, False))
                hd = np.repeat(hgt, _ND)
                add_decals(first + di * _NP + dec[:, 0].astype(int), dec[:, 1].astype(int),
                           dec[:, 2], dec[:, 3], dec[:, 4] * hd, dec[:, 5] * hd, dcol, demit,
                           show=demit | ~np.repeat(far, _ND))
        # pedestrians
        P = len(snap.ped_xy)
        if P:
            pxy = np.asarray(snap.ped_xy, float)
            sel = self._cull(centre, yaw, pxy, np.full(P, 0.5), RANGE["pedestrian"])
            if len(sel):
                n = len(sel)
                xy, yw = pxy[sel], np.asarray(snap.ped_yaw, float)[sel]
                ln = np.maximum(np.asarray(snap.ped_size, float)[sel, 0], 0.2)
                wd = np.maximum(np.asarray(snap.ped_size, float)[sel, 1], 0.3)
                hg = np.asarray(snap.ped_height, float)[sel]
                pc = np.asarray(snap.ped_colour, float)[sel]
                obj = n_obj + np.arange(n)
                obj_foot.append(box_corners(xy, yw, ln, wd))
                n_obj += n
                skin = SKIN[(_hash01(sel, 5) * 4).astype(int)]
                legs = box_corners(xy, yw, ln * 0.7, wd * 0.8)
                torso = box_corners(xy, yw, ln, wd)
                head = box_corners(xy, yw, np.full(n, 0.21), np.full(n, 0.19))
                foot = np.stack([legs, torso, head], 1).reshape(-1, 4, 2)
                z0 = np.stack([np.zeros(n), hg * 0.47, hg * 0.865], 1).ravel()
                z1 = np.stack([hg * 0.47, hg * 0.84, hg], 1).ravel()
                col = np.stack([pc[:, 1], pc[:, 0], skin], 1).reshape(-1, 3)
                hair = skin * 0.3
                top = np.stack([pc[:, 1], pc[:, 0], hair], 1).reshape(-1, 3)
                add_boxes(foot, z0, z1, col, top, np.repeat(obj, 3), np.tile([0.0, 1, 2], n),
                          no_top=np.tile([True, True, False], n))
        # static: buildings, props (+ lamp heads), traffic-light housings
        for kind, rng_max in (("building", RANGE["building"]), ("prop", RANGE["prop"])):
            st = self._static[kind]
            if not len(st["z0"]):
                continue
            sel = self._cull(centre, yaw, st["centre"], st["radius"], rng_max)
            if not len(sel):
                continue
            n = len(sel)
            obj = n_obj + np.arange(n)
            obj_foot.append(st["foot"][sel])
            n_obj += n
            add_boxes(st["foot"][sel], st["z0"][sel], st["z1"][sel], st["col"][sel],
                      st["top"][sel], obj, np.zeros(n))
        st = self._static["lamp"]
        if len(st["z0"]):
            sel = self._cull(centre, yaw, st["centre"], st["radius"], RANGE["prop"])
            if len(sel):
                n = len(sel)
                obj_foot.append(st["foot"][sel])
                add_boxes(st["foot"][sel], st["z0"][sel], st["z1"][sel], st["col"][sel],
                          st["top"][sel], n_obj + np.arange(n), np.zeros(n),
                          np.full(n, night > 0.3))
                n_obj += n
        st = self._static["housing"]
        if len(st["z0"]):
            sel = self._cull(centre, yaw, st["centre"], st["radius"], RANGE["light"])
            if len(sel):
                n = len(sel)
                obj_foot.append(st["foot"][sel])
                first = add_boxes(st["foot"][sel], st["z0"][sel], st["z1"][sel], st["col"][sel],
                                  st["top"][sel], n_obj + np.arange(n), np.zeros(n))
                n_obj += n
                state = np.asarray(snap.light_state, int)[sel] if len(snap.light_state) \
                    else np.zeros(n, int)
                hz0, hz1 = self._housing_z
                zc = (hz0 + hz1) / 2
                lamps = ((2, hz1 - 0.44, hz1 - 0.08), (1, zc - 0.18, zc + 0.18),
                         (0, hz0 + 0.08, hz0 + 0.44))
                bidx, cols, emits, zz0, zz1 = [], [], [], [], []
                for li, a, b in lamps:
                    on = state == li
                    bidx.append(first + np.arange(n))
                    cols.append(np.where(on[:, None], np.array(LAMP_ON[li], float),
                                         np.array(LAMP_OFF[li], float)))
                    emits.append(on)
                    zz0.append(np.full(n, a))
                    zz1.append(np.full(n, b))
                m = 3 * n
                add_decals(np.concatenate(bidx), np.zeros(m, int), np.full(m, 0.17),
                           np.full(m, 0.83), np.concatenate(zz0), np.concatenate(zz1),
                           np.concatenate(cols), np.concatenate(emits))
        if not n_box:
            return None
        B = {k: np.concatenate(v) for k, v in boxes.items()}
        D = {k: np.concatenate(v) for k, v in decals.items()} if decals["box"] else None
        if D is not None:
            D["show"] = D.pop("show_")
        return B, D, np.concatenate(obj_foot)

    def _order(self, centre, yaw, foot):
        """Rank of every object (0 drawn first) from pairwise ray tests on the footprints."""
        n = len(foot)
        d = foot - centre
        dist = np.hypot(d[..., 0], d[..., 1])
        key = dist.min(1)
        if n < 2:
            return np.zeros(n, int)
        a = np.arctan2(d[..., 1], d[..., 0]) - yaw
        a = (a + np.pi) % (2 * np.pi) - np.pi
        lo, hi = a.min(1), a.max(1)
        I, J = np.triu_indices(n, 1)
        ov = (lo[I] < hi[J]) & (lo[J] < hi[I])
        I, J = I[ov], J[ov]
        if len(I):
            mid = 0.5 * (np.maximum(lo[I], lo[J]) + np.minimum(hi[I], hi[J])) + yaw
            ti = _ray_entry(centre, mid, foot[I])
            tj = _ray_entry(centre, mid, foot[J])
            ok = np.isfinite(ti) & np.isfinite(tj)
            near = np.where(ti < tj, I, J)[ok]
            far = np.where(ti < tj, J, I)[ok]
            for _ in range(32):
                new = key.copy()
                np.maximum.at(new, far, key[near] + 1e-3)
                if np.array_equal(new, key):
                    break
                key = new
        order = np.argsort(-key, kind="stable")
        rank = np.empty(n, int)
        rank[order] = np.arange(n)
        return rank

    def _faces(self, B, D, rank, cam_xyz, L: Lighting, snap: Snapshot):
        """Visible faces from cam_xyz: vertices (F,4,3) world, colours (F,3), sort keys."""
        foot, z0, z1 = B["foot"], B["z0"], B["z1"]
        nb = len(z0)
        q = np.roll(foot, -1, axis=1)
        e = q - foot                                              # (nb,4,2)
        nrm = np.stack([-e[..., 1], e[..., 0]], -1)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-9)
        vis = (((cam_xyz[:2] - foot) * nrm).sum(-1) > 1e-6) & ~B["hide"][:, None]
        bi, fi = np.nonzero(vis)
        zz0, zz1 = z0[bi][:, None], z1[bi][:, None]
        p, qq = foot[bi, fi], q[bi, fi]
        side_v = np.stack([np.concatenate([p, zz0], 1), np.concatenate([qq, zz0], 1),
                           np.concatenate([qq, zz1], 1), np.concatenate([p, zz1], 1)], 1)
        side_n = np.concatenate([nrm[bi, fi], np.zeros((len(bi), 1))], 1)
        side_col = B["col"][bi]
        ti = np.nonzero((cam_xyz[2] > z1 + 1e-6) & ~B["no_top"] & ~B["hide"])[0]
        top_v = np.concatenate([foot[ti], np.repeat(z1[ti, None, None], 4, 1)], -1)
        bo = np.nonzero((cam_xyz[2] < z0 - 1e-6) & (z0 > 0.01))[0]
        bot_v = np.concatenate([foot[bo][:, ::-1], np.repeat(z0[bo, None, None], 4, 1)], -1)
        V = np.concatenate([side_v, top_v, bot_v])
        N = np.concatenate([side_n, np.tile([0.0, 0, 1], (len(ti), 1)),
                            np.tile([0.0, 0, -1], (len(bo), 1))])
        C = np.concatenate([side_col, B["top"][ti], B["col"][bo]])
        box_of = np.concatenate([bi, ti, bo])
        emit = np.zeros(len(V), bool)
        emit[len(bi) + len(ti):] = B["emit_bot"][bo]
        sub = np.zeros(len(V))
        if D is not None and len(D["box"]):
            dv = vis[D["box"], D["face"]] & (D["s1"] > D["s0"]) & (D["z1"] > D["z0"]) \
                & D["show"]
            k = np.nonzero(dv)[0]
            if len(k):
                db, df = D["box"][k], D["face"][k]
                p, e_, n_ = foot[db, df], e[db, df], nrm[db, df]
                a = p + e_ * D["s0"][k, None] + n_ * 0.012
                b = p + e_ * D["s1"][k, None] + n_ * 0.012
                dz0, dz1 = D["z0"][k, None], D["z1"][k, None]
                dV = np.stack([np.concatenate([a, dz0], 1), np.concatenate([b, dz0], 1),
                               np.concatenate([b, dz1], 1), np.concatenate([a, dz1], 1)], 1)
                V = np.concatenate([V, dV])
                N = np.concatenate([N, np.concatenate([n_, np.zeros((len(k), 1))], 1)])
                C = np.concatenate([C, D["col"][k]])
                box_of = np.concatenate([box_of, db])
                emit = np.concatenate([emit, D["emit"][k]])
                sub = np.concatenate([sub, np.ones(len(k))])
        # shading
        cen = V.mean(1)
        light = L.ambient_bgr[None] * (0.8 + 0.2 * N[:, 2:3]) \
            + L.sun_bgr[None] * np.maximum(0.0, N @ L.sun_dir)[:, None]
        if L.night > 0.05:
            c, s = math.cos(snap.ego_yaw), math.sin(snap.ego_yaw)
            hl = np.array([snap.ego_xy[0] + 2.2 * c, snap.ego_xy[1] + 2.2 * s, 0.7])
            v = cen - hl
            r = np.linalg.norm(v, axis=1)
            cosang = (v[:, 0] * c + v[:, 1] * s) / np.maximum(r, 1e-6)
            phi = np.arccos(np.clip(cosang, -1, 1))
            facing = np.maximum(0.0, -(N * v).sum(1) / np.maximum(r, 1e-6))
            hl_i = np.clip(1 - phi / 0.6, 0, 1) ** 1.5 / (1 + (r / 16.0) ** 2) * (0.3 + facing)
            light = light + L.night * 1.4 * hl_i[:, None]
        col = C * light
        col = np.where(emit[:, None], C, col)
        dist = np.linalg.norm(cen - cam_xyz, axis=1)
        T = np.exp(-L.fog_beta * np.maximum(0.0, dist - L.fog_start))[:, None]
        T = np.where(emit[:, None], np.sqrt(T), T)
        col = col * T + L.fog_bgr[None] * (1 - T)
        key = rank[B["obj"][box_of]] * 16.0 + B["level"][box_of] * 4.0 + sub
        order = np.argsort(key, kind="stable")
        return V[order], np.clip(col[order], 0, 255), None

    # -------------------------------------------------------------------------- render
    def render(self, snap: Snapshot, weather: Weather | None = None) -> dict:
        import time
        prof = self.profile
        t0 = time.perf_counter()
        w = weather or self.weather
        maps = self._weather_maps(w)
        L: Lighting = maps["L"]
        ego_xy = np.asarray(snap.ego_xy, float)
        yaw = float(snap.ego_yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        imgs = {}
        t1 = time.perf_counter()
        # sky and ground
        g = self.ground
        for ci, cd in enumerate(self._cams):
            cam = cd["cam"]
            img = np.empty((cd["H"], cd["W"], 3), np.uint8)
            cm = maps["cams"][ci]
            vg0 = cd["vg0"]
            if vg0 > 0:
                P = cm["sky"].shape[1] - cd["W"]
                wyaw = yaw + math.radians(cam.yaw_deg)
                off = int(round((-wyaw / (2 * math.pi)) * P)) % P
                img[:vg0] = cm["sky"][:, off:off + cd["W"]]
                self._sun(img, cd, cam, ego_xy, yaw, L)
            if vg0 < cd["H"]:
                M = cam.world_to_cam_matrix(ego_xy, yaw)
                Hw = cd["K"] @ M[:, [0, 1, 3]]                     # world ground -> image
                img_from_tex0 = Hw @ np.linalg.inv(g.tex_from_world(g.px_per_m))
                tex0_from_img = np.linalg.inv(img_from_tex0)
                gv = img[vg0:]
                for r0, r1, lev in cd["bands"]:
                    S = np.diag([0.5 ** lev, 0.5 ** lev, 1.0])
                    Tb = np.array([[1.0, 0, 0], [0, 1.0, r0], [0, 0, 1.0]])
                    Mb = S @ tex0_from_img @ Tb
                    cv2.warpPerspective(g.levels[lev], Mb, (cd["W"], r1 - r0),
                                        dst=img[r0:r1],
                                        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                        borderMode=cv2.BORDER_CONSTANT,
                                        borderValue=g.border_bgr)
                lamp = None
                if cm["T"] is not None and L.night > 0.05:
                    Sl = np.diag([g.lamp_ppm / g.px_per_m] * 2 + [1.0])
                    Tg = np.array([[1.0, 0, 0], [0, 1.0, vg0], [0, 0, 1.0]])
                    lw = cv2.warpPerspective(g.lamp_map, Sl @ tex0_from_img @ Tg,
                                             (cd["W"], cd["H"] - vg0),
                                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                             borderMode=cv2.BORDER_CONSTANT)
                    lamp = cv2.multiply(gv, lw, scale=1.6 * L.night / 255.0)
                    lamp = cv2.multiply(lamp, cm["T"], scale=1 / 255.0)
                cv2.multiply(gv, cm["G"], dst=gv, scale=GAIN_SCALE / 255.0)
                cv2.add(gv, cm["F"], dst=gv)
                if lamp is not None:
                    cv2.add(gv, lamp, dst=gv)
                if cm["R"] is not None:
                    Sm = np.diag([g.mask_ppm / g.px_per_m] * 2 + [1.0])
                    Tg = np.array([[1.0, 0, 0], [0, 1.0, vg0], [0, 0, 1.0]])
                    mk = cv2.warpPerspective(g.road_mask, Sm @ tex0_from_img @ Tg,
                                             (cd["W"], cd["H"] - vg0),
                                             flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                             borderMode=cv2.BORDER_CONSTANT)
                    cv2.add(gv, cm["R"], dst=gv, mask=mk)
            imgs[cam.name] = img
        t2 = time.perf_counter()
        # boxes
        n_faces = self._draw_boxes(imgs, snap, ego_xy, yaw, L)
        t3 = time.perf_counter()
        # rain
        if "rain" in maps:
            k = int(math.floor(snap.t * 10.0 + 1e-6))
            for ci, cd in enumerate(self._cams):
                layers = maps["rain"][ci]
                im = imgs[cd["cam"].name]
                cv2.add(im, layers[(k + ci) % len(layers)], dst=im)
        t4 = time.perf_counter()
        if prof:
            self.stage_ms = {"weather_maps": (t1 - t0) * 1e3, "sky_ground": (t2 - t1) * 1e3,
                             "boxes": (t3 - t2) * 1e3, "rain": (t4 - t3) * 1e3,
                             "faces": n_faces}
        return imgs

    def _sun(self, img, cd, cam, ego_xy, yaw, L: Lighting):
        if L.sun_visible < 0.02:
            return
        d_world = L.sun_dir
        c, s = math.cos(yaw), math.sin(yaw)
        d_ego = np.array([c * d_world[0] + s * d_world[1], -s * d_world[0] + c * d_world[1],
                          d_world[2]])
        dc = cam.R_cam_from_ego @ d_ego
        if dc[2] <= 0.05:
            return
        u = cd["f"] * dc[0] / dc[2] + cd["cx"]
        v = cd["f"] * dc[1] / dc[2] + cd["cy"]
        n = self._sprite.shape[0]
        scale = 2.5
        sz = int(n * scale) | 1
        key = ("sun", sz, round(L.sun_visible, 2), tuple(np.round(L.sun_bgr, 2)))
        if key not in self._cache:
            sp = cv2.resize(self._sprite, (sz, sz), interpolation=cv2.INTER_LINEAR)
            col = np.array([200.0, 235, 255]) * 0.6 + np.clip(L.sun_bgr, 0, 1) * 255 * 0.4
            core = (sp > 0.8).astype(np.float32)
            spr = (sp[..., None] * 0.55 + core[..., None]) * col * L.sun_visible
            self._cache[key] = np.clip(spr, 0, 255).astype(np.uint8)
        spr = self._cache[key]
        x0, y0 = int(round(u)) - sz // 2, int(round(v)) - sz // 2
        vg0 = cd["vg0"]
        xa, ya = max(0, x0), max(0, y0)
        xb, yb = min(cd["W"], x0 + sz), min(vg0, y0 + sz)
        if xa >= xb or ya >= yb:
            return
        roi = img[ya:yb, xa:xb]
        cv2.add(roi, spr[ya - y0:yb - y0, xa - x0:xb - x0], dst=roi)

    def _draw_boxes(self, imgs, snap, ego_xy, yaw, L: Lighting) -> int:
        c, s = math.cos(yaw), math.sin(yaw)
        ce = self._centre_ego
        centre = ego_xy + np.array([c * ce[0] - s * ce[1], s * ce[0] + c * ce[1]])
        got = self._collect(snap, centre, yaw, L.night)
        if got is None:
            return 0
        B, D, obj_foot = got
        rank = self._order(centre, yaw, obj_foot)
        groups = [(list(range(len(self._cams))), ce)] if self._shared_centre else \
            [([i], cd["cam"].position) for i, cd in enumerate(self._cams)]
        total = 0
        for cam_ids, pos_ego in groups:
            cw = np.array([ego_xy[0] + c * pos_ego[0] - s * pos_ego[1],
                           ego_xy[1] + s * pos_ego[0] + c * pos_ego[1], pos_ego[2]])
            if not self._shared_centre:
                rank = self._order(cw[:2], yaw, obj_foot)
            V, col, _ = self._faces(B, D, rank, cw, L, snap)
            cols = col.tolist()
            flat = V.reshape(-1, 3)
            for ci in cam_ids:
                cd = self._cams[ci]
                cam = cd["cam"]
                M = cam.world_to_cam_matrix(ego_xy, yaw)
                pc = (flat @ M[:, :3].T + M[:, 3]).reshape(-1, 4, 3)
                x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
                tu, tv = cd["tan_u"], cd["tan_v"]
                out = ((z < NEAR).all(1) | (x > tu * z).all(1) | (-x > tu * z).all(1)
                       | (y > tv * z).all(1) | (-y > tv * z).all(1))
                easy = ((z >= NEAR) & (np.abs(x) <= GUARD * z) & (np.abs(y) <= GUARD * z)).all(1)
                f, cx, cy = cd["f"], cd["cx"], cd["cy"]
                with np.errstate(divide="ignore", invalid="ignore"):
                    zi = 1.0 / z
                    uv = np.stack([f * x * zi + cx, f * y * zi + cy], -1)
                uv = np.nan_to_num(uv)
                un, vn = np.roll(uv[..., 0], -1, 1), np.roll(uv[..., 1], -1, 1)
                area = 0.5 * np.abs((uv[..., 0] * vn - un * uv[..., 1]).sum(1))
                pts = np.round(uv * (1 << SHIFT)).astype(np.int32)
                img = imgs[cam.name]
                keep = ~out & (~easy | (area >= MIN_AREA))
                idx = np.nonzero(keep)[0]
                fill = cv2.fillConvexPoly
                hard = set(np.nonzero(keep & ~easy)[0].tolist())
                if not hard:
                    for p_, c_ in zip(pts[idx], [cols[i] for i in idx.tolist()]):
                        fill(img, p_, c_, cv2.LINE_8, SHIFT)
                else:
                    for i in idx.tolist():
                        if i not in hard:
                            fill(img, pts[i], cols[i], cv2.LINE_8, SHIFT)
                            continue
                        poly = _clip_poly(pc[i])
                        if len(poly) >= 3:
                            q = np.stack([f * poly[:, 0] / poly[:, 2] + cx,
                                          f * poly[:, 1] / poly[:, 2] + cy], -1)
                            fill(img, np.round(q * (1 << SHIFT)).astype(np.int32), cols[i],
                                 cv2.LINE_8, SHIFT)
                total += len(idx)
        return total


def montage(images: dict, bev_bgr: np.ndarray | None = None, order=None) -> np.ndarray:
    """The cameras side by side (left, front, right) above the BEV (centred, scaled to the
    cameras' height x 2)."""
    names = order or [n for n in ("cam_left", "cam_front", "cam_right") if n in images] \
        or list(images)
    row = np.concatenate([images[n] for n in names], axis=1)
    if bev_bgr is None:
        return row
    W = row.shape[1]
    side = min(W, 2 * row.shape[0])
    bev = cv2.resize(bev_bgr, (side, side), interpolation=cv2.INTER_NEAREST
                     if bev_bgr.shape[0] < side else cv2.INTER_AREA)
    strip = np.full((side, W, 3), 24, np.uint8)
    x0 = (W - side) // 2
    strip[:, x0:x0 + side] = bev
    return np.concatenate([row, strip], axis=0)
