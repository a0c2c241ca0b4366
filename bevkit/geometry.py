"""Frames, units and the BEV raster: the one source of truth for geometry.

World frame: x east, y north, z up, yaw counter-clockwise from +x (radians).
Ego frame: x forward, y left, z up. Its origin is the centre of the ego's footprint on the ground
(the reference point of highway-env's bicycle model, which integrates the box centre); every
pose, sensor, infraction and BEV pixel in bevkit refers to that point.

BEV (SPEC 7): a 38.4 m square, heading up, ego centred left-right, 8 m of view behind the ego.
Pixel coordinates follow OpenCV: column u to the right, row v down, integer values at pixel
centres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

BEV_AREA_M = 38.4          # side of the BEV square
BEV_BEHIND_M = 8.0         # metres of view behind the ego reference point

# WGS84, for the local tangent-plane GNSS conversion.
_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def clip_scalar(x, lo, hi) -> float:
    """``float(np.clip(x, lo, hi))`` for one number, without numpy's per-call overhead (the same
    result, signed zeros and NaN included: both keep x when lo <= x <= hi)."""
    return float(min(max(x, lo), hi))


def wrap_angle(a):
    """Wrap radians to [-pi, pi)."""
    w = (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
    # just below -pi the modulo rounds up to exactly 2 pi, which would give +pi
    return w - 2 * np.pi * (w >= np.pi)


@njit(cache=True)
def wrap_angle_scalar(a: float) -> float:
    """`wrap_angle` of one number, compiled (for numba kernels), with the same arithmetic."""
    w = (a + math.pi) % (2 * math.pi) - math.pi
    return w - 2 * math.pi if w >= math.pi else w - 0.0


def rot2(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def world_to_ego(points, ego_xy, ego_yaw: float) -> np.ndarray:
    """World (N,2) -> ego frame (N,2)."""
    p = np.asarray(points, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], axis=-1)


def ego_to_world(points, ego_xy, ego_yaw: float) -> np.ndarray:
    """Ego frame (N,2) -> world (N,2)."""
    p = np.asarray(points, dtype=np.float64)
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    out = np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], axis=-1)
    return out + np.asarray(ego_xy, dtype=np.float64)


@dataclass(frozen=True)
class BevGrid:
    """The BEV raster at one resolution (the area is fixed by SPEC 7)."""

    size_px: int
    px_per_m: float

    def __post_init__(self):
        if self.size_px <= 0 or self.px_per_m <= 0:
            raise ValueError("BEV size and resolution must be positive")
        if abs(self.size_px / self.px_per_m - BEV_AREA_M) > 1e-6:
            raise ValueError(f"BEV {self.size_px} px at {self.px_per_m} px/m does not cover "
                             f"{BEV_AREA_M} m; use size_px = {BEV_AREA_M} * px_per_m")

    @property
    def origin_uv(self) -> tuple[float, float]:
        """Continuous pixel coordinates (OpenCV convention) of the ego reference point."""
        return (self.size_px / 2 - 0.5, self.size_px - BEV_BEHIND_M * self.px_per_m - 0.5)

    def ego_to_px(self, points) -> np.ndarray:
        """Ego-frame metres (N,2) -> BEV pixel coordinates (N,2) as (u, v)."""
        p = np.asarray(points, dtype=np.float64)
        u0, v0 = self.origin_uv
        return np.stack([u0 - p[..., 1] * self.px_per_m, v0 - p[..., 0] * self.px_per_m], -1)

    def px_to_ego(self, uv) -> np.ndarray:
        q = np.asarray(uv, dtype=np.float64)
        u0, v0 = self.origin_uv
        return np.stack([(v0 - q[..., 1]) / self.px_per_m, (u0 - q[..., 0]) / self.px_per_m], -1)

    def world_to_px_affine(self, ego_xy, ego_yaw: float) -> np.ndarray:
        """2x3 matrix taking world metres to BEV pixels for this ego pose."""
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        k = self.px_per_m
        u0, v0 = self.origin_uv
        # ego x = c*dx + s*dy ; ego y = -s*dx + c*dy ; u = u0 - k*y ; v = v0 - k*x
        a = np.array([[k * s, -k * c], [-k * c, -k * s]])
        t = np.array([u0, v0]) - a @ np.asarray(ego_xy, dtype=np.float64)
        return np.hstack([a, t[:, None]])

    def cell_centres_ego(self) -> np.ndarray:
        """Ego-frame metres of every pixel centre, shape (H, W, 2)."""
        v, u = np.mgrid[0:self.size_px, 0:self.size_px].astype(np.float64)
        return self.px_to_ego(np.stack([u, v], -1))


@dataclass(frozen=True)
class GeoOrigin:
    """A town's geodetic origin; local tangent-plane conversion (SPEC 3)."""

    lat0: float
    lon0: float
    alt0: float = 0.0

    def _radii(self) -> tuple[float, float]:
        phi = math.radians(self.lat0)
        w = 1.0 - _WGS84_E2 * math.sin(phi) ** 2
        meridian = _WGS84_A * (1 - _WGS84_E2) / w ** 1.5
        normal = _WGS84_A / math.sqrt(w)
        return meridian, normal * math.cos(phi)

    def to_gnss(self, xy, z=0.0) -> np.ndarray:
        """Local metres (x east, y north) -> (lat, lon, alt) in degrees / metres."""
        m, n = self._radii()
        p = np.asarray(xy, dtype=np.float64)
        if p.shape == (2,) and np.ndim(z) == 0:  # one point (every step's GNSS): no arrays
            return np.array([self.lat0 + math.degrees(p[1] / m),
                             self.lon0 + math.degrees(p[0] / n), self.alt0 + float(z)])
        lat = self.lat0 + np.degrees(p[..., 1] / m)
        lon = self.lon0 + np.degrees(p[..., 0] / n)
        alt = self.alt0 + np.broadcast_to(np.asarray(z, dtype=np.float64), lat.shape)
        return np.stack([lat, lon, alt], -1)

    def to_local(self, lla) -> np.ndarray:
        """(lat, lon[, alt]) in degrees -> local metres (x east, y north)."""
        m, n = self._radii()
        q = np.asarray(lla, dtype=np.float64)
        return np.stack([np.radians(q[..., 1] - self.lon0) * n,
                         np.radians(q[..., 0] - self.lat0) * m], -1)


def box_corners(xy, yaw, length, width) -> np.ndarray:
    """Corners (N,4,2) of oriented boxes: front-left, front-right, rear-right, rear-left.
    Each argument is one value or one per box (one yaw for many centres, say)."""
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    yaw, length, width = (np.atleast_1d(np.asarray(v, dtype=np.float64))
                          for v in (yaw, length, width))
    n = max(len(xy), len(yaw), len(length), len(width))
    if any(len(v) not in (1, n) for v in (xy, yaw, length, width)):
        raise ValueError(f"box_corners: {len(xy)} centres, {len(yaw)} yaws, {len(length)} "
                         f"lengths and {len(width)} widths do not match (give 1 or {n} of each)")
    out = np.empty((n, 4, 2))
    box_corners_into(out, xy, yaw, length, width)
    return out


_SIGN_L = (1.0, 1.0, -1.0, -1.0)
_SIGN_W = (1.0, -1.0, -1.0, 1.0)


@njit(cache=True)
def box_corners_into(out, xy, yaw, length, width):
    """`box_corners` into `out` (N, 4, 2), compiled (for kernels); an argument with one row
    serves every box."""
    for i in range(len(out)):
        x, y = xy[min(i, len(xy) - 1), 0], xy[min(i, len(xy) - 1), 1]
        a = yaw[min(i, len(yaw) - 1)]
        hl, hw = length[min(i, len(length) - 1)] / 2, width[min(i, len(width) - 1)] / 2
        c, s = math.cos(a), math.sin(a)
        for k in range(4):
            lx, ly = hl * _SIGN_L[k], hw * _SIGN_W[k]
            out[i, k, 0] = x + c * lx - s * ly
            out[i, k, 1] = y + s * lx + c * ly


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for pairs of convex quads a[i], b[i] (N,4,2) -> (N,) bool."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return _boxes_overlap(a.reshape(-1, 4, 2), b.reshape(-1, 4, 2))


@njit(cache=True)
def _boxes_overlap(a, b):
    """`quads_overlap` of each pair a[i], b[i]."""
    out = np.empty(len(a), np.bool_)
    for i in range(len(a)):
        out[i] = quads_overlap(a[i], b[i])
    return out


@njit(cache=True)
def quads_overlap(a, b) -> bool:
    """Separating-axis test of two convex quads (4, 2): the normals of edges 0->1 and 1->2 of
    each quad are the candidate axes (a quad's opposite edges are parallel)."""
    for q in (a, b):
        for k in range(2):
            nx, ny = -(q[k + 1, 1] - q[k, 1]), q[k + 1, 0] - q[k, 0]
            a_lo, a_hi, b_lo, b_hi = np.inf, -np.inf, np.inf, -np.inf
            for j in range(4):
                pa = nx * a[j, 0] + ny * a[j, 1]
                pb = nx * b[j, 0] + ny * b[j, 1]
                a_lo, a_hi = min(a_lo, pa), max(a_hi, pa)
                b_lo, b_hi = min(b_lo, pb), max(b_hi, pb)
            if a_hi < b_lo or b_hi < a_lo:
                return False
    return True
