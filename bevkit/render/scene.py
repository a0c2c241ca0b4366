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
import time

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
LOD_M = 40.0                 # vehicles beyond this lose chassis and unlit lamps
_SLOW_FIELDS = ("cloudiness", "precipitation", "precipitation_deposits", "wetness",
                "fog_density", "fog_distance", "wind_intensity")
MIN_AREA = 0.3               # faces smaller than this [px^2] are skipped
GAIN_SCALE = 2.0              # ground gain maps store gain / GAIN_SCALE * 255

# (z0, z1, width, depth, lamp size) [m]. A near-side (European) head hangs low on its pole, as
# real ones do (bottom about 2.4 m): a car standing at the line then has it in its right camera
HOUSING = {"near": (2.4, 3.85, 0.55, 0.42, 0.4), "far": (3.9, 6.0, 0.85, 0.5, 0.6)}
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
    (4,P,2) (vertex-major); inf where they miss."""
    dx, dy = np.cos(ang), np.sin(ang)
    best = np.full(len(ang), np.inf)
    for k in range(4):
        p, q = quads[k], quads[(k + 1) % 4]
        ex, ey = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
        wx, wy = p[:, 0] - c[0], p[:, 1] - c[1]
        den = dx * ey - dy * ex
        ok = np.abs(den) > 1e-12
        den = np.where(ok, den, 1.0)
        t = (wx * ey - wy * ex) / den
        sp = (wx * dy - wy * dx) / den
        ok &= (sp >= -1e-9) & (sp <= 1 + 1e-9) & (t > 0)
        best = np.where(ok & (t < best), t, best)
    return best


def _clip_near(pts: list) -> list:
    """Clip a camera-frame polygon (list of (x, y, z)) to z >= NEAR (Sutherland-Hodgman).
    Large but finite pixel coordinates after the clip are fine for cv2's fills."""
    out = []
    n = len(pts)
    for i in range(n):
        p, q = pts[i], pts[(i + 1) % n]
        fp, fq = p[2] - NEAR, q[2] - NEAR
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]), NEAR))
    return out


def housing_centres(town) -> tuple[np.ndarray, np.ndarray]:
    """Centre (n, 2) [m] and yaw (n,) of every light's signal housing: ahead of its pole along
    the yaw its lamps face."""
    if not town.lights:
        return np.zeros((0, 2)), np.zeros(0)
    hdep = HOUSING["near" if town.light_style == "near" else "far"][3]
    hy = np.array([lt.housing_yaw for lt in town.lights])
    pole = np.array([lt.pole_xy for lt in town.lights])
    return pole + (0.2 + hdep / 2) * np.stack([np.cos(hy), np.sin(hy)], -1), hy


def lamp_heights(style: str) -> np.ndarray:
    """(z0, z1) [m] of the red, yellow and green lamps (rows, top to bottom) of a housing of
    light style ``style``, evenly spaced on its face."""
    hz0, hz1, _, _, lamp = HOUSING["near" if style == "near" else "far"]
    gap, zc = (hz1 - hz0 - 3 * lamp) / 4, (hz0 + hz1) / 2
    return np.array([[hz1 - gap - lamp, hz1 - gap], [zc - lamp / 2, zc + lamp / 2],
                     [hz0 + gap, hz0 + gap + lamp]])


def red_lamp_centres(town) -> np.ndarray:
    """Town-frame centre (n, 3) [m] of every light's red lamp (the top one), on the housing's
    lit face: where a camera sees a red light."""
    hdep = HOUSING["near" if town.light_style == "near" else "far"][3]
    hc, hy = housing_centres(town)
    face = hc + hdep / 2 * np.stack([np.cos(hy), np.sin(hy)], -1)
    z = lamp_heights(town.light_style)[0].mean()
    return np.concatenate([face, np.full((len(hc), 1), z)], 1)


class CameraRenderer:
    """Renders the rig's cameras for one town.

    `render(snap, weather)` -> {camera name: HxWx3 uint8 BGR}. `stage_ms` holds the last
    frame's cost by stage (sky, ground, boxes and their parts, rain) when `profile=True`.

    Weather: light maps, sky and rain layers are cached per quantised weather
    (`Weather.key`). With `weather_tolerance` (default) a drifting weather reuses the maps of
    the last rebuild until some parameter moved by more than 1.5 deg (sun altitude), 3 deg
    (azimuth) or 3 units (the 0-100 parameters); pixels then depend on the weather sequence
    rendered before, deterministically. `weather_tolerance=False` keys on the weather alone.
    """

    def __init__(self, town: Town, rig: CameraRig | None = None, weather: Weather | None = None,
                 *, px_per_m: float = 8.0, seed: int = 0, profile: bool = False,
                 weather_tolerance: bool = True):
        self.town = town
        self.rig = rig or default_rig()
        self.weather = weather or PRESETS["noon"]
        self.seed = int(seed)
        self.profile = profile
        self.weather_tolerance = bool(weather_tolerance)
        self.stage_ms: dict = {}
        for cam in self.rig:
            if abs(cam.roll_deg) > 1e-9:
                raise ValueError("the renderer supports cameras without roll")
        self.ground: GroundTexture = ground_texture(town, px_per_m, seed=0)
        self._cache: dict = {}
        self._triu = None
        self._cur = None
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
            uu, vv = np.meshgrid(np.arange(W, dtype=np.float64),
                                 np.arange(vg0, H, dtype=np.float64))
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
            gx, gy = gp[..., 0] - 2.2, gp[..., 1]          # from the ego front (headlights)
            rr = np.hypot(gx, gy)
            phi = np.abs(np.arctan2(gy, np.maximum(gx, 1e-3)))
            pool = (np.clip(1 - phi / 0.5, 0, 1) ** 1.5 * _smooth((rr - 0.5) / 4.0)
                    / (1 + (rr / 16.0) ** 2) * (gx > 0))
            fres = 0.25 + 0.75 * (1 - np.exp(-dist / 30.0))
            self._cams.append({
                "pool": pool.astype(np.float32), "fres": fres.astype(np.float32),
                "geo_key": (W, H, round(f, 6), cx, cy, vg0, cam.z, cam.pitch_deg),
                "cam": cam, "K": K, "f": f, "cx": cx, "cy": cy, "W": W, "H": H, "vg0": vg0,
                "dist": dist.astype(np.float32), "gp": gp[..., :2].astype(np.float32),
                "bands": bands, "tan_u": (W / 2 + 2) / f, "tan_v": (H / 2 + 2) / f,
                "T": cam.T_cam_from_ego,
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
        """One table of every static box (buildings, props, lamp heads, signal housings)."""
        town = self.town
        b = town.buildings
        nb = len(b)
        hb = _hash01(np.arange(nb), 1)
        bfoot = box_corners(b[:, :2], b[:, 4], b[:, 2], b[:, 3]) if nb else np.zeros((0, 4, 2))
        bcol = BUILDING_PALETTE[(hb * len(BUILDING_PALETTE)).astype(int) % len(BUILDING_PALETTE)]
        bcol = bcol * (0.9 + 0.2 * _hash01(np.arange(nb), 2))[:, None]
        p = town.props.reshape(-1, 6)
        light_poles = np.array([lt.pole_xy for lt in town.lights]).reshape(-1, 2)
        is_signal = np.zeros(len(p), bool)
        if len(p) and len(light_poles):
            dd = np.linalg.norm(p[:, None, :2] - light_poles[None], axis=-1).min(1)
            is_signal = dd < 0.05
        is_post = (p[:, 5] >= 4.5) & (p[:, 2] < 0.5) & ~is_signal
        pfoot = box_corners(p[:, :2], p[:, 4], p[:, 2], p[:, 3]) if len(p) else np.zeros((0, 4, 2))
        pcol = np.where((is_post | is_signal)[:, None], np.array([[70.0, 72, 75]]),
                        np.array([[60.0, 85, 70]]))
        posts = p[is_post]
        np_ = len(posts)
        lfoot = box_corners(posts[:, :2], posts[:, 4], np.full(np_, 0.7), np.full(np_, 0.35)) \
            if np_ else np.zeros((0, 4, 2))
        style = town.light_style
        # (z0, z1, width, depth, lamp size): far-side (US) heads are bigger, seen from further
        hz0, hz1, hwid, hdep, lamp = HOUSING["near" if style == "near" else "far"]
        nl = len(town.lights)
        if nl:
            hc, hy = housing_centres(town)
            hfoot = box_corners(hc, hy, np.full(nl, hdep), np.full(nl, hwid))
        else:
            hfoot = np.zeros((0, 4, 2))
        grey = np.array([80.0, 82, 85])
        hcol = np.array([40.0, 40, 38])
        foot = np.concatenate([bfoot, pfoot, lfoot, hfoot])
        n = len(foot)
        kind = np.concatenate([np.zeros(nb, int), np.ones(len(p), int), np.full(np_, 2, int),
                               np.full(nl, 3, int)])
        self._st = {
            "foot": foot,
            "z0": np.concatenate([np.zeros(nb + len(p)), posts[:, 5] - 0.22, np.full(nl, hz0)]),
            "z1": np.concatenate([b[:, 5], p[:, 5], posts[:, 5], np.full(nl, hz1)]),
            "col": np.concatenate([bcol, pcol, np.tile(grey, (np_, 1)), np.tile(hcol, (nl, 1))]),
            "top": np.concatenate([bcol * 0.55, pcol, np.tile(grey, (np_, 1)),
                                   np.tile(hcol, (nl, 1))]),
            "kind": kind,
            "range": np.array([RANGE["building"], RANGE["prop"], RANGE["prop"],
                               RANGE["light"]])[kind] if n else np.zeros(0),
            "light": np.concatenate([np.full(nb + len(p) + np_, -1), np.arange(nl)]),
        }
        st = self._st
        st["centre"] = foot.mean(1) if n else np.zeros((0, 2))
        st["radius"] = np.linalg.norm(foot - st["centre"][:, None], axis=-1).max(1) if n \
            else np.zeros(0)
        self._housing_z = (hz0, hz1)
        # three lamps per housing (red on top), on the face the housing's yaw points to
        self._lamp_z = lamp_heights(style)
        self._lamp_s = (0.5 - lamp / hwid / 2, 0.5 + lamp / hwid / 2)
        self._lamp_state = np.array([2, 1, 0])
        self._lamp_on = np.array([LAMP_ON[i] for i in (2, 1, 0)], float)
        self._lamp_off = np.array([LAMP_OFF[i] for i in (2, 1, 0)], float)
        # vehicle templates as local corner offsets (units of length / width / height)
        hw = _VP[:, :, 2]
        x0, x1 = _VP[:, :, 0], _VP[:, :, 1]
        self._vlx = np.stack([x1, x1, x0, x0], -1)                      # (4 kinds, 3, 4)
        self._vly = np.stack([hw, -hw, -hw, hw], -1)

    @staticmethod
    def _glow_sprite(n):
        r = np.hypot(*np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n)))
        return (np.clip(1 - r, 0, 1) ** 2.2).astype(np.float32)

    # ----------------------------------------------------------------------- per weather
    def _weather_maps(self, w: Weather):
        """Per-weather light maps (cached on the quantised weather, see Weather.key)."""
        cur = self._cur if self.weather_tolerance else None
        if cur is not None and cur[0] is not w:
            same = w == cur[0] or (abs(w.sun_altitude_angle - cur[0].sun_altitude_angle) < 1.5
                                   and abs((w.sun_azimuth_angle - cur[0].sun_azimuth_angle + 180)
                                           % 360 - 180) < 3.0
                                   and all(abs(getattr(w, k) - getattr(cur[0], k)) < 3.0
                                           for k in _SLOW_FIELDS))
            if same:
                return cur[1]
        elif cur is not None:
            return cur[1]
        key = w.key()
        if key in self._cache:
            self._cur = (w, self._cache[key])
            return self._cache[key]
        if len(self._cache) > 24:
            for k in [k for k in self._cache if k and k[0] == "maps"][:12]:
                self._cache.pop(k)
        L = w.lighting()
        out = {"L": L, "cams": []}
        f32 = np.float32
        sun_g = L.sun_bgr * max(0.0, L.sun_dir[2])
        base = ((L.ambient_bgr + sun_g) * (1.0 - 0.35 * L.wet)).astype(f32)
        wet_k = L.wet * (0.75 + 0.25 * L.puddles)
        refl = ((0.55 * L.sky_horizon + 0.45 * L.sky_zenith) * (0.3 + 0.7 * (1 - L.night))
                * wet_k * 0.42).astype(f32)
        hl = (L.night * 1.1 * np.array([0.95, 1.0, 1.0])).astype(f32)
        fog = L.fog_bgr.astype(f32)
        shared = {}
        for c in self._cams:
            gk = c["geo_key"]
            if gk not in shared:
                d = c["dist"]
                T = np.exp(f32(-L.fog_beta) * np.maximum(d - f32(L.fog_start), f32(0)))
                T3 = T[..., None]
                shared[gk] = {
                    "T3": T3, "F": np.clip((1 - T3) * fog + 0.5, 0, 255).astype(np.uint8),
                    "Tu8": np.clip(np.repeat(T3, 3, -1) * 255 + 0.5, 0, 255).astype(np.uint8)
                    if L.night > 0.05 else None,
                    "sky": self._sky_panorama(c, L)}
            sh = shared[gk]
            T3 = sh["T3"]
            pool = c["pool"][..., None]
            G = T3 * (base + hl * pool) if L.night > 0.01 else T3 * base
            R = None
            if wet_k > 0.03:
                R = T3 * c["fres"][..., None] * (refl + f32(L.night * 60.0 * wet_k * 0.42) * pool)
                R = np.clip(R + 0.5, 0, 255).astype(np.uint8)
            out["cams"].append({
                "G": np.clip(G * f32(255 / GAIN_SCALE) + 0.5, 0, 255).astype(np.uint8),
                "F": sh["F"], "R": R, "T": sh["Tu8"], "sky": sh["sky"]})
        if L.rain > 0.02:
            out["rain"] = [self._streak_layers(c, L) for c in self._cams]
        self._cache[key] = out
        self._cur = (w, out)
        return out

    def _streak_layers(self, c, L: Lighting, n: int = 4):
        key = ("rain", c["W"], c["H"], round(L.rain * 10), round(L.wind * 4), round(L.night * 4))
        if key not in self._cache:
            rng = np.random.default_rng([self.seed, 13, *key[1:]])
            self._cache[key] = [self._streaks(c, L, rng) for _ in range(n)]
        return self._cache[key]

    def _sky_panorama(self, c, L: Lighting):
        """Sky rows for all world yaws: (vg0, P + W, 3) with P = columns per turn."""
        f, W, vg0, cy = c["f"], c["W"], c["vg0"], c["cy"]
        if vg0 == 0:
            return None
        rng = np.random.default_rng([self.seed, 7])
        P = int(round(2 * math.pi * f))
        v = np.arange(vg0, dtype=np.float64)
        elev = np.arctan2(cy - v, f) + math.radians(c["cam"].pitch_deg) * -1
        t = _smooth(np.clip(elev / math.radians(35), 0, 1)) ** 0.7
        grad = L.sky_horizon[None] * (1 - t[:, None]) + L.sky_zenith[None] * t[:, None]
        sky = np.repeat(grad[:, None, :].astype(np.float32), P + W, axis=1)
        cloud = self.weather_cloud(vg0, P, f, rng)
        cl = np.concatenate([cloud, cloud[:, :W]], 1)
        amount = min(1.0, L.cloud * 1.15)
        if amount > 0.01:
            a = np.clip((cl - np.float32(1 - amount)) * np.float32(1 / max(amount, 0.3)), 0, 1)
            a = a[..., None] * np.float32(min(1, amount * 2))
            ccol = (L.sky_horizon * 0.35 + np.array([215.0, 215, 215]) * 0.65) \
                * (0.25 + 0.75 * (1 - L.night)) * (1 - 0.45 * L.rain)
            ccol = (ccol * (1 - L.fog_beta * 3)).astype(np.float32)
            a = a * np.float32(0.85)
            sky += a * (ccol - sky)
        if L.night > 0.5:  # a few stars
            n = int(P * vg0 / 400 * (1 - L.cloud))
            ys = rng.integers(0, max(1, vg0 - 5), n)
            xs = rng.integers(0, P, n)
            bright = rng.uniform(60, 160, n) * (L.night - 0.5) * 2
            sky[ys, xs] += bright[:, None]
            sky[ys, xs + P * (xs < W)] = sky[ys, xs]
        return np.clip(sky + 0.5, 0, 255).astype(np.uint8)

    def weather_cloud(self, rows, P, f, rng=None):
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
        n = int(260 * L.rain)
        x = rng.uniform(-20, W + 20, n)
        y = rng.uniform(-20, H, n)
        ln = rng.uniform(6, 16, n)
        slant = 0.15 + 0.5 * L.wind
        val = (rng.uniform(25, 60, n) * (0.35 + 0.65 * (1 - L.night))).astype(int)
        for i in range(n):
            p0 = (int(x[i] * 16), int(y[i] * 16))
            p1 = (int((x[i] - slant * ln[i]) * 16), int((y[i] + ln[i]) * 16))
            cv2.line(img, p0, p1, int(val[i]), 1, cv2.LINE_AA, 4)
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)

    # ------------------------------------------------------------------------- objects
    def _cull(self, centre, yaw, foot_centre, radius, rng_max):
        dx, dy = foot_centre[:, 0] - centre[0], foot_centre[:, 1] - centre[1]
        dist = np.hypot(dx, dy)
        az = np.arctan2(dy, dx) - yaw
        az = (az + np.pi) % (2 * np.pi) - np.pi
        ang = np.arcsin(np.minimum(radius / np.maximum(dist, 1e-6), 1.0))
        ok = (dist - radius < rng_max) & (az + ang >= self._az_lo) & (az - ang <= self._az_hi)
        return np.nonzero(ok | (dist <= radius))[0]

    def _collect(self, snap: Snapshot, centre, yaw, night: float):
        """Boxes and decals of everything near the rig, as flat arrays, plus one footprint per
        object for the depth order."""
        parts, dparts, feet = [], [], []
        n_obj = 0
        n_box = 0
        lit = night > 0.3
        # vehicles ---------------------------------------------------------------------
        V = len(snap.veh_xy)
        if V:
            vxy = np.asarray(snap.veh_xy, float)
            vs = np.asarray(snap.veh_size, float)
            sel = self._cull(centre, yaw, vxy, 0.5 * np.hypot(vs[:, 0], vs[:, 1]),
                             RANGE["vehicle"])
            n = len(sel)
            if n:
                k = np.clip(np.asarray(snap.veh_kind)[sel].astype(int), 0, 3)
                ln, wd = vs[sel, 0], vs[sel, 1]
                hgt = np.asarray(snap.veh_height, float)[sel]
                xy, yw = vxy[sel], np.asarray(snap.veh_yaw, float)[sel]
                c, s = np.cos(yw)[:, None, None], np.sin(yw)[:, None, None]
                LX = self._vlx[k] * ln[:, None, None]
                LY = self._vly[k] * wd[:, None, None]
                foot = np.empty((n, _NP, 4, 2))
                foot[..., 0] = xy[:, 0, None, None] + c * LX - s * LY
                foot[..., 1] = xy[:, 1, None, None] + s * LX + c * LY
                feet.append(box_corners(xy, yw, ln, wd))
                tp = _VP[k]                                          # (n, 3, 7)
                body = np.asarray(snap.veh_colour, float)[sel]
                R = np.empty((n, 5, 3))
                R[:, 0] = body
                R[:, 1] = DARK
                R[:, 2] = GLASS
                R[:, 3] = body * 0.35 + 150.0
                R[:, 4] = SKIN[(_hash01(sel, 3) * 4).astype(int)]
                rows = np.arange(n)[:, None]
                far = np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1]) > LOD_M
                level = np.broadcast_to(np.arange(_NP, dtype=float), (n, _NP)).copy()
                truck = k == 2
                if truck.any():  # cargo and cab side by side: the nearer one later
                    fc = foot[truck].mean(2)
                    dc = np.hypot(fc[..., 0] - centre[0], fc[..., 1] - centre[1])
                    level[truck, 1:] = 1.0 + 0.5 / (1.0 + dc[:, 1:])
                hide = np.zeros((n, _NP), bool)
                hide[:, 0] = far & (k != 3)
                notop = np.zeros((n, _NP), bool)
                notop[:, 0] = True
                parts.append(dict(
                    foot=foot.reshape(-1, 4, 2), z0=(hgt[:, None] * tp[..., 3]).ravel(),
                    z1=(hgt[:, None] * tp[..., 4]).ravel(),
                    col=R[rows, tp[..., 5].astype(int)].reshape(-1, 3),
                    top=R[rows, tp[..., 6].astype(int)].reshape(-1, 3),
                    obj=np.repeat(n_obj + np.arange(n), _NP), level=level.ravel(),
                    emit_bot=np.zeros(n * _NP, bool), no_top=notop.ravel(), hide=hide.ravel()))
                dec = _VD[k]                                           # (n, 4, 7)
                role = dec[..., 6].astype(int)
                brake = np.asarray(snap.veh_braking, bool)[sel][:, None]
                tail = np.where(brake[..., None], TAIL_ON, TAIL_ON * 0.75 if lit else TAIL_DAY)
                dcol = np.where((role == 0)[..., None], HEAD_ON if lit else HEAD_DAY,
                                np.where((role == 1)[..., None], tail, GLASS))
                demit = np.where(role == 0, lit, np.where(role == 1, lit | brake, False))
                dparts.append(dict(
                    box=(n_box + rows * _NP + dec[..., 0].astype(int)).ravel(),
                    face=dec[..., 1].astype(int).ravel(), s0=dec[..., 2].ravel(),
                    s1=dec[..., 3].ravel(), z0=(dec[..., 4] * hgt[:, None]).ravel(),
                    z1=(dec[..., 5] * hgt[:, None]).ravel(), col=dcol.reshape(-1, 3),
                    emit=demit.ravel(), show=(demit | ~far[:, None]).ravel()))
                n_obj += n
                n_box += n * _NP
        # pedestrians ------------------------------------------------------------------
        P = len(snap.ped_xy)
        if P:
            pxy = np.asarray(snap.ped_xy, float)
            sel = self._cull(centre, yaw, pxy, np.full(P, 0.5), RANGE["pedestrian"])
            n = len(sel)
            if n:
                xy, yw = pxy[sel], np.asarray(snap.ped_yaw, float)[sel]
                sz = np.asarray(snap.ped_size, float)[sel]
                ln, wd = np.maximum(sz[:, 0], 0.2), np.maximum(sz[:, 1], 0.3)
                hg = np.asarray(snap.ped_height, float)[sel]
                pc = np.asarray(snap.ped_colour, float)[sel]
                hl = np.stack([0.35 * ln, 0.5 * ln, np.full(n, 0.105)], 1)[..., None]
                hw = np.stack([0.4 * wd, 0.5 * wd, np.full(n, 0.095)], 1)[..., None]
                LX = hl * np.array([1.0, 1, -1, -1])
                LY = hw * np.array([1.0, -1, -1, 1])
                c, s = np.cos(yw)[:, None, None], np.sin(yw)[:, None, None]
                foot = np.empty((n, 3, 4, 2))
                foot[..., 0] = xy[:, 0, None, None] + c * LX - s * LY
                foot[..., 1] = xy[:, 1, None, None] + s * LX + c * LY
                feet.append(foot[:, 1])
                skin = SKIN[(_hash01(sel, 5) * 4).astype(int)]
                col = np.stack([pc[:, 1], pc[:, 0], skin], 1).reshape(-1, 3)
                top = np.stack([pc[:, 1], pc[:, 0], skin * 0.3], 1).reshape(-1, 3)
                z0 = (hg[:, None] * np.array([0.0, 0.47, 0.865])).ravel()
                z1 = (hg[:, None] * np.array([0.47, 0.84, 1.0])).ravel()
                parts.append(dict(
                    foot=foot.reshape(-1, 4, 2), z0=z0, z1=z1, col=col, top=top,
                    obj=np.repeat(n_obj + np.arange(n), 3), level=np.tile([0.0, 1, 2], n),
                    emit_bot=np.zeros(3 * n, bool), no_top=np.tile([True, True, False], n),
                    hide=np.zeros(3 * n, bool)))
                n_obj += n
                n_box += 3 * n
        # static -----------------------------------------------------------------------
        st = self._st
        if len(st["z0"]):
            sel = self._cull(centre, yaw, st["centre"], st["radius"], st["range"][0])
            if len(sel):
                sel = sel[np.hypot(st["centre"][sel, 0] - centre[0], st["centre"][sel, 1]
                                   - centre[1]) - st["radius"][sel] < st["range"][sel]]
            n = len(sel)
            if n:
                kind = st["kind"][sel]
                feet.append(st["foot"][sel])
                parts.append(dict(
                    foot=st["foot"][sel], z0=st["z0"][sel], z1=st["z1"][sel],
                    col=st["col"][sel], top=st["top"][sel], obj=n_obj + np.arange(n),
                    level=np.zeros(n), emit_bot=(kind == 2) & lit, no_top=np.zeros(n, bool),
                    hide=np.zeros(n, bool)))
                hs = np.nonzero(kind == 3)[0]
                if len(hs):
                    li = st["light"][sel[hs]]
                    ls = np.asarray(snap.light_state, int).ravel()
                    state = np.where(li < len(ls), ls[np.minimum(li, max(len(ls) - 1, 0))]
                                     if len(ls) else 0, 0)
                    on = state[:, None] == self._lamp_state[None]                # (h, 3)
                    m = 3 * len(hs)
                    dparts.append(dict(
                        box=np.repeat(n_box + hs, 3), face=np.zeros(m, int),
                        s0=np.full(m, self._lamp_s[0]), s1=np.full(m, self._lamp_s[1]),
                        z0=np.tile(self._lamp_z[:, 0], len(hs)),
                        z1=np.tile(self._lamp_z[:, 1], len(hs)),
                        col=np.where(on[..., None], self._lamp_on, self._lamp_off).reshape(-1, 3),
                        emit=on.ravel(), show=np.ones(m, bool)))
                n_obj += n
                n_box += n
        if not n_box:
            return None
        B = {k: np.concatenate([p_[k] for p_ in parts]) for k in parts[0]}
        D = {k: np.concatenate([p_[k] for p_ in dparts]) for k in dparts[0]} if dparts else None
        return B, D, np.concatenate(feet)

    def _order(self, centre, yaw, foot):
        """Rank of every object (0 drawn first) from pairwise ray tests on the footprints."""
        n = len(foot)
        if n < 2:
            return np.zeros(n, int)
        ft = foot.transpose(1, 0, 2)                              # (4, n, 2)
        dx, dy = ft[..., 0] - centre[0], ft[..., 1] - centre[1]
        key = np.hypot(dx, dy).min(0)
        a = np.arctan2(dy, dx) - yaw
        a = (a + np.pi) % (2 * np.pi) - np.pi
        lo, hi = a.min(0), a.max(0)
        if self._triu is None or self._triu[0] != n:
            self._triu = (n, np.triu_indices(n, 1))
        I, J = self._triu[1]
        ov = (lo[I] < hi[J]) & (lo[J] < hi[I])
        I, J = I[ov], J[ov]
        if len(I):
            mid = 0.5 * (np.maximum(lo[I], lo[J]) + np.minimum(hi[I], hi[J])) + yaw
            t = _ray_entry(centre, np.concatenate([mid, mid]), ft[:, np.concatenate([I, J])])
            ti, tj = t[:len(I)], t[len(I):]
            ok = np.isfinite(ti) & np.isfinite(tj)
            closer = ti < tj
            near = np.where(closer, I, J)[ok]
            far = np.where(closer, J, I)[ok]
            for _ in range(32):
                bad = key[far] < key[near] + 1e-3
                if not bad.any():
                    break
                np.maximum.at(key, far[bad], key[near[bad]] + 1e-3)
        order = np.argsort(-key, kind="stable")
        rank = np.empty(n, int)
        rank[order] = np.arange(n)
        return rank

    def _faces(self, B, D, rank, cam_xyz, L: Lighting, snap: Snapshot):
        """Visible faces from cam_xyz in draw order: vertices (F,4,3) world, colours (F,3)."""
        foot, z0, z1 = B["foot"], B["z0"], B["z1"]
        q = foot[:, [1, 2, 3, 0]]
        e = q - foot                                              # (nb,4,2) edges
        ex, ey = e[..., 0], e[..., 1]
        inv = 1.0 / np.maximum(np.hypot(ex, ey), 1e-9)
        nx, ny = -ey * inv, ex * inv                              # outward normals
        vis = ((cam_xyz[0] - foot[..., 0]) * nx + (cam_xyz[1] - foot[..., 1]) * ny > 1e-6) \
            & ~B["hide"][:, None]
        bi, fi = np.nonzero(vis)
        ti = np.nonzero((cam_xyz[2] > z1 + 1e-6) & ~B["no_top"] & ~B["hide"])[0]
        bo = np.nonzero((cam_xyz[2] < z0 - 1e-6) & (z0 > 0.01))[0]
        ns, nt, nbt = len(bi), len(ti), len(bo)
        dk = np.zeros(0, int)
        if D is not None and len(D["box"]):
            dv = vis[D["box"], D["face"]] & (D["s1"] > D["s0"]) & (D["z1"] > D["z0"]) \
                & D["show"]
            dk = np.nonzero(dv)[0]
        nd = len(dk)
        F = ns + nt + nbt + nd
        V = np.empty((F, 4, 3))
        N = np.zeros((F, 3))
        C = np.empty((F, 3))
        box_of = np.empty(F, int)
        emit = np.zeros(F, bool)
        sub = np.zeros(F)
        # side faces
        p, qq = foot[bi, fi], q[bi, fi]
        a0, a1 = z0[bi], z1[bi]
        V[:ns, 0, :2] = p
        V[:ns, 0, 2] = a0
        V[:ns, 1, :2] = qq
        V[:ns, 1, 2] = a0
        V[:ns, 2, :2] = qq
        V[:ns, 2, 2] = a1
        V[:ns, 3, :2] = p
        V[:ns, 3, 2] = a1
        N[:ns, 0] = nx[bi, fi]
        N[:ns, 1] = ny[bi, fi]
        C[:ns] = B["col"][bi]
        box_of[:ns] = bi
        # tops and bottoms
        o = ns
        V[o:o + nt, :, :2] = foot[ti]
        V[o:o + nt, :, 2] = z1[ti, None]
        N[o:o + nt, 2] = 1.0
        C[o:o + nt] = B["top"][ti]
        box_of[o:o + nt] = ti
        o += nt
        V[o:o + nbt, :, :2] = foot[bo][:, ::-1]
        V[o:o + nbt, :, 2] = z0[bo, None]
        N[o:o + nbt, 2] = -1.0
        C[o:o + nbt] = B["col"][bo]
        box_of[o:o + nbt] = bo
        emit[o:o + nbt] = B["emit_bot"][bo]
        o += nbt
        if nd:
            db, df = D["box"][dk], D["face"][dk]
            p, e_ = foot[db, df], e[db, df]
            n_ = np.stack([nx[db, df], ny[db, df]], -1)
            s0, s1 = D["s0"][dk, None], D["s1"][dk, None]
            pa = p + e_ * s0 + n_ * 0.012
            pb = p + e_ * s1 + n_ * 0.012
            dz0, dz1 = D["z0"][dk], D["z1"][dk]
            V[o:, 0, :2] = pa
            V[o:, 0, 2] = dz0
            V[o:, 1, :2] = pb
            V[o:, 1, 2] = dz0
            V[o:, 2, :2] = pb
            V[o:, 2, 2] = dz1
            V[o:, 3, :2] = pa
            V[o:, 3, 2] = dz1
            N[o:, :2] = n_
            C[o:] = D["col"][dk]
            box_of[o:] = db
            emit[o:] = D["emit"][dk]
            sub[o:] = 1.0
        # shading
        cen = (V[:, 0] + V[:, 1] + V[:, 2] + V[:, 3]) * 0.25
        nz = N[:, 2:3]
        sd = L.sun_dir
        ndots = np.maximum(0.0, N[:, 0] * sd[0] + N[:, 1] * sd[1] + N[:, 2] * sd[2])
        light = L.ambient_bgr[None] * (0.8 + 0.2 * nz) + L.sun_bgr[None] * ndots[:, None]
        if L.night > 0.05:
            c, s = math.cos(snap.ego_yaw), math.sin(snap.ego_yaw)
            hx = cen[:, 0] - (snap.ego_xy[0] + 2.2 * c)
            hy = cen[:, 1] - (snap.ego_xy[1] + 2.2 * s)
            hz = cen[:, 2] - 0.7
            r = np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), 1e-6)
            phi = np.arccos(np.clip((hx * c + hy * s) / r, -1, 1))
            facing = np.maximum(0.0, -(N[:, 0] * hx + N[:, 1] * hy + N[:, 2] * hz) / r)
            hl_i = np.clip(1 - phi / 0.6, 0, 1) ** 1.5 / (1 + (r / 16.0) ** 2) * (0.3 + facing)
            light = light + (L.night * 0.8 * hl_i)[:, None]
        col = np.where(emit[:, None], C, C * light)
        dx, dy, dz = cen[:, 0] - cam_xyz[0], cen[:, 1] - cam_xyz[1], cen[:, 2] - cam_xyz[2]
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        T = np.exp(-L.fog_beta * np.maximum(0.0, dist - L.fog_start))
        T = np.where(emit, np.sqrt(T), T)[:, None]
        col = col * T + L.fog_bgr[None] * (1 - T)
        key = rank[B["obj"][box_of]] * 16.0 + B["level"][box_of] * 4.0 + sub
        order = np.argsort(key, kind="stable")
        return V[order], np.clip(col[order], 0, 255), None

    # -------------------------------------------------------------------------- render
    def render(self, snap: Snapshot, weather: Weather | None = None) -> dict:
        prof = self.profile
        t0 = time.perf_counter()
        w = weather or self.weather
        maps = self._weather_maps(w)
        L: Lighting = maps["L"]
        ego_xy = np.asarray(snap.ego_xy, float)
        yaw = float(snap.ego_yaw)
        imgs = {}
        t1 = time.perf_counter()
        t_sky = 0.0
        self._tb = {}
        # sky and ground
        g = self.ground
        ts = time.perf_counter()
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
            tg = time.perf_counter()
            t_sky += tg - ts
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
                def ground_layer(src, ppm, interp):
                    """A texture-space layer at `ppm` px/m warped to the ground rows."""
                    Sl = np.diag([ppm / g.px_per_m] * 2 + [1.0])
                    Tg = np.array([[1.0, 0, 0], [0, 1.0, vg0], [0, 0, 1.0]])
                    return cv2.warpPerspective(src, Sl @ tex0_from_img @ Tg,
                                               (cd["W"], cd["H"] - vg0),
                                               flags=interp | cv2.WARP_INVERSE_MAP,
                                               borderMode=cv2.BORDER_CONSTANT)

                lamp = None
                if cm["T"] is not None and L.night > 0.05:
                    lw = ground_layer(g.lamp_map, g.lamp_ppm, cv2.INTER_LINEAR)
                    lamp = cv2.multiply(gv, lw, scale=1.6 * L.night / 255.0)
                    lamp = cv2.multiply(lamp, cm["T"], scale=1 / 255.0)
                cv2.multiply(gv, cm["G"], dst=gv, scale=GAIN_SCALE / 255.0)
                cv2.add(gv, cm["F"], dst=gv)
                if lamp is not None:
                    cv2.add(gv, lamp, dst=gv)
                if cm["R"] is not None:
                    mk = ground_layer(g.road_mask, g.mask_ppm, cv2.INTER_NEAREST)
                    cv2.add(gv, cm["R"], dst=gv, mask=mk)
            imgs[cam.name] = img
            ts = time.perf_counter()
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
            self.stage_ms = {"weather_maps": (t1 - t0) * 1e3, "sky": t_sky * 1e3,
                             "ground": (t2 - t1 - t_sky) * 1e3, "boxes": (t3 - t2) * 1e3,
                             **{"boxes_" + k: v * 1e3 for k, v in self._tb.items()},
                             "rain": (t4 - t3) * 1e3, "faces_drawn": n_faces}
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

    def _world_to_cams(self, ego_xy, yaw, cam_ids):
        """(C,3,4) world -> camera matrices for this ego pose."""
        c, s = math.cos(yaw), math.sin(yaw)
        T = np.array([[c, s, 0, 0], [-s, c, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
        T[:2, 3] = -T[:2, :2] @ ego_xy
        return np.stack([(self._cams[i]["T"] @ T)[:3] for i in cam_ids])

    def _draw_boxes(self, imgs, snap, ego_xy, yaw, L: Lighting) -> int:
        c, s = math.cos(yaw), math.sin(yaw)
        ce = self._centre_ego
        centre = ego_xy + np.array([c * ce[0] - s * ce[1], s * ce[0] + c * ce[1]])
        tc0 = time.perf_counter()
        got = self._collect(snap, centre, yaw, L.night)
        tc1 = time.perf_counter()
        if got is None:
            return 0
        B, D, obj_foot = got
        rank = self._order(centre, yaw, obj_foot)
        tc2 = time.perf_counter()
        t_faces = 0.0
        groups = [(list(range(len(self._cams))), ce)] if self._shared_centre else \
            [([i], cd["cam"].position) for i, cd in enumerate(self._cams)]
        total = 0
        for cam_ids, pos_ego in groups:
            cw = np.array([ego_xy[0] + c * pos_ego[0] - s * pos_ego[1],
                           ego_xy[1] + s * pos_ego[0] + c * pos_ego[1], pos_ego[2]])
            if not self._shared_centre:
                rank = self._order(cw[:2], yaw, obj_foot)
            tf = time.perf_counter()
            V, col, _ = self._faces(B, D, rank, cw, L, snap)
            t_faces += time.perf_counter() - tf
            if not len(V):
                continue
            cols = col.tolist()
            nf = len(V)
            nc = len(cam_ids)
            M = self._world_to_cams(ego_xy, yaw, cam_ids)                  # (C,3,4)
            # vertex-major layout (C, 3 coords, 4 vertices, F): reductions over vertices are
            # plain element-wise ops (fast), not tiny last-axis reductions
            Vt = V.transpose(2, 1, 0).reshape(3, 4 * nf)                   # (3, 4F)
            pc = (M[:, :, :3] @ Vt + M[:, :, 3:]).reshape(nc, 3, 4, nf)
            x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]                         # (C, 4, F)
            tu = np.array([self._cams[i]["tan_u"] for i in cam_ids])[:, None, None]
            tv = np.array([self._cams[i]["tan_v"] for i in cam_ids])[:, None, None]
            tz, vz = tu * z, tv * z
            out = ((z.max(1) < NEAR) | ((x - tz).min(1) > 0) | ((x + tz).max(1) < 0)
                   | ((y - vz).min(1) > 0) | ((y + vz).max(1) < 0))
            easy = z.min(1) >= NEAR
            f = np.array([self._cams[i]["f"] for i in cam_ids])[:, None, None]
            cx = np.array([self._cams[i]["cx"] for i in cam_ids])[:, None, None]
            cy = np.array([self._cams[i]["cy"] for i in cam_ids])[:, None, None]
            zi = f / np.maximum(z, NEAR)
            u = np.clip(x * zi + cx, -1e6, 1e6)
            v = np.clip(y * zi + cy, -1e6, 1e6)
            u1, v1 = u[:, [1, 2, 3, 0]], v[:, [1, 2, 3, 0]]
            area = 0.5 * np.abs((u * v1 - u1 * v).sum(1))
            pts = np.empty((nc, nf, 4, 2), np.int32)
            pts[..., 0] = np.round(u * (1 << SHIFT)).transpose(0, 2, 1)
            pts[..., 1] = np.round(v * (1 << SHIFT)).transpose(0, 2, 1)
            keep = ~out & (~easy | (area >= MIN_AREA))
            fill = cv2.fillConvexPoly
            for k, ci in enumerate(cam_ids):
                cd = self._cams[ci]
                img = imgs[cd["cam"].name]
                idx = np.nonzero(keep[k])[0].tolist()
                hard = np.nonzero(keep[k] & ~easy[k])[0].tolist()
                pk = pts[k]
                if not hard:
                    for i in idx:
                        fill(img, pk[i], cols[i], cv2.LINE_8, SHIFT)
                else:
                    hard = set(hard)
                    fk, cxk, cyk = cd["f"], cd["cx"], cd["cy"]
                    for i in idx:
                        if i not in hard:
                            fill(img, pk[i], cols[i], cv2.LINE_8, SHIFT)
                            continue
                        poly = _clip_near(pc[k, :, :, i].T.tolist())
                        if len(poly) >= 3:
                            q = [(int(round((fk * a / cc + cxk) * 16)),
                                  int(round((fk * b / cc + cyk) * 16))) for a, b, cc in poly]
                            fill(img, np.array(q, np.int32), cols[i], cv2.LINE_8, SHIFT)
                total += len(idx)
        self._tb = {"collect": tc1 - tc0, "order": tc2 - tc1, "faces": t_faces,
                    "raster": time.perf_counter() - tc2 - t_faces}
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
