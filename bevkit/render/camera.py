"""Pinhole cameras and the three-camera rig of SPEC 8.

Conventions
- Ego frame (geometry.py): x forward, y left, z up, origin at the ego footprint centre on the
  ground. A camera's mounting yaw is counter-clockwise from ego +x, so **positive yaw looks
  left**: `cam_left` has yaw +60 deg, `cam_right` -60 deg.
- Camera frame: OpenCV convention, x right, y down, z forward (optical axis).
- Pixels: OpenCV convention, u to the right, v down, integer values at pixel centres. The
  principal point is the exact image centre ((W-1)/2, (H-1)/2); the focal length (square pixels)
  follows from the horizontal field of view: f = (W/2) / tan(hfov/2). No lens distortion.
- Extrinsics `T_cam_from_ego` (4x4) take homogeneous ego-frame points to the camera frame; the
  projection of an ego point p is K @ (R p + t), divided by its depth (camera z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevkit import BevkitError

CAMERA_NAMES = ("cam_left", "cam_front", "cam_right")


@dataclass(frozen=True)
class Camera:
    """One pinhole camera mounted on the ego (pose in the ego frame, angles in degrees)."""

    name: str
    width: int
    height: int
    fov_deg: float                 # horizontal field of view
    x: float = 1.3                 # mounting position in the ego frame [m]
    y: float = 0.0
    z: float = 2.3
    yaw_deg: float = 0.0           # + looks left (counter-clockwise seen from above)
    pitch_deg: float = 0.0         # + looks down
    roll_deg: float = 0.0

    def __post_init__(self):
        for key in ("width", "height"):
            v = getattr(self, key)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise BevkitError(f"camera '{self.name}': {key} must be a positive integer number "
                                  f"of pixels, got {v!r}")
        f = self.fov_deg
        if not isinstance(f, (int, float, np.floating, np.integer)) or not math.isfinite(f) \
                or f <= 0 or f >= 180:
            raise BevkitError(f"camera '{self.name}': horizontal FOV must be in (0, 180) degrees, "
                              f"got {f!r}")
        for key in ("x", "y", "z", "yaw_deg", "pitch_deg", "roll_deg"):
            if not math.isfinite(float(getattr(self, key))):
                raise BevkitError(f"camera '{self.name}': {key} must be finite")

    # intrinsics --------------------------------------------------------------------------
    @property
    def focal(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def principal_point(self) -> tuple[float, float]:
        return ((self.width - 1) / 2.0, (self.height - 1) / 2.0)

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan((self.height / 2.0) / self.focal))

    @property
    def K(self) -> np.ndarray:
        f = self.focal
        cx, cy = self.principal_point
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    # extrinsics --------------------------------------------------------------------------
    @property
    def R_cam_from_ego(self) -> np.ndarray:
        """Rotation taking ego-frame vectors to the camera frame."""
        yaw, pitch, roll = (math.radians(a) for a in (self.yaw_deg, self.pitch_deg,
                                                      self.roll_deg))
        # camera axes for zero angles, expressed in the ego frame: x right, y down, z forward
        base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        cz, sz = math.cos(yaw), math.sin(yaw)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cr, sr = math.cos(roll), math.sin(roll)
        r_yaw = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])        # about ego z
        r_pitch = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])      # + nose down
        r_roll = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])       # about forward
        r_ego_from_cam = r_yaw @ r_pitch @ r_roll @ base.T
        return r_ego_from_cam.T

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z], dtype=np.float64)

    @property
    def T_cam_from_ego(self) -> np.ndarray:
        R = self.R_cam_from_ego
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ self.position
        return T

    @property
    def T_ego_from_cam(self) -> np.ndarray:
        return np.linalg.inv(self.T_cam_from_ego)

    @property
    def rvec_tvec(self) -> tuple[np.ndarray, np.ndarray]:
        """Rodrigues vector and translation of ego->camera (for cv2.projectPoints)."""
        import cv2
        T = self.T_cam_from_ego
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        return rvec.ravel(), T[:3, 3].copy()

    # projection --------------------------------------------------------------------------
    def ego_to_cam(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        T = self.T_cam_from_ego
        return p @ T[:3, :3].T + T[:3, 3]

    def project_cam(self, pc) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) -> (uv (..., 2), depth (...,)). Points at or behind the
        camera (depth <= 0) get NaN pixel coordinates."""
        pc = np.asarray(pc, dtype=np.float64)
        z = pc[..., 2]
        f = self.focal
        cx, cy = self.principal_point
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(z > 0, 1.0 / z, np.nan)
        uv = np.stack([f * pc[..., 0] * inv + cx, f * pc[..., 1] * inv + cy], -1)
        return uv, z

    def project_ego(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame points (..., 3) -> (uv, depth)."""
        return self.project_cam(self.ego_to_cam(points))

    def project_world(self, points, ego_xy, ego_yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) (z up from the ground) -> (uv, depth) for this ego pose."""
        return self.project_ego(world_to_ego_3d(points, ego_xy, ego_yaw))

    def in_image(self, uv, depth, margin: float = 0.0) -> np.ndarray:
        uv = np.asarray(uv)
        return ((np.asarray(depth) > 0) & (uv[..., 0] >= -0.5 - margin)
                & (uv[..., 0] <= self.width - 0.5 + margin) & (uv[..., 1] >= -0.5 - margin)
                & (uv[..., 1] <= self.height - 0.5 + margin))

    def world_to_cam_matrix(self, ego_xy, ego_yaw: float) -> np.ndarray:
        """3x4 matrix taking homogeneous world points to the camera frame for this ego pose."""
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        T_ego_from_world = np.array([[c, s, 0, 0], [-s, c, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
        T_ego_from_world[:2, 3] = -T_ego_from_world[:2, :2] @ np.asarray(ego_xy, np.float64)
        return (self.T_cam_from_ego @ T_ego_from_world)[:3]

    def turn_homography(self, delta_deg: float) -> np.ndarray:
        """3x3 map from this camera's pixels to its pixels after the ego turned by
        ``delta_deg`` (+ = left, counter-clockwise from above) about the vertical axis through
        the camera: H = K R Rz(-delta) R^T K^-1, R = `R_cam_from_ego`. Exact for a rotation about
        the camera centre; turning about the ego centre also moves the camera by at most
        |x| * delta (2.3 cm per degree for the SPEC rig), which shifts a point at depth d by
        f * that / d pixels (0.1 px at 28 m)."""
        c, s = math.cos(math.radians(-delta_deg)), math.sin(math.radians(-delta_deg))
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R, K = self.R_cam_from_ego, self.K
        return K @ R @ rz @ R.T @ np.linalg.inv(K)

    # records -----------------------------------------------------------------------------
    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (same FOV)."""
        return Camera(self.name, int(width), int(height), self.fov_deg, self.x, self.y, self.z,
                      self.yaw_deg, self.pitch_deg, self.roll_deg)

    def to_dict(self) -> dict:
        return {
            "name": self.name, "width": int(self.width), "height": int(self.height),
            "fov_deg": float(self.fov_deg),
            "position_ego_m": [float(self.x), float(self.y), float(self.z)],
            "yaw_deg": float(self.yaw_deg), "pitch_deg": float(self.pitch_deg),
            "roll_deg": float(self.roll_deg),
            "K": self.K.tolist(), "dist_coeffs": [0.0] * 5,
            "T_cam_from_ego": self.T_cam_from_ego.tolist(),
            "convention": "ego x forward, y left, z up (origin: footprint centre on the ground); "
                          "camera OpenCV x right, y down, z forward; yaw + = left; "
                          "pixel centres at integers",
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        x, y, z = d.get("position_ego_m", (1.3, 0.0, 2.3))
        return cls(d["name"], int(d["width"]), int(d["height"]), float(d["fov_deg"]), x, y, z,
                   float(d.get("yaw_deg", 0.0)), float(d.get("pitch_deg", 0.0)),
                   float(d.get("roll_deg", 0.0)))


@dataclass(frozen=True)
class CameraRig:
    """An ordered set of cameras (left, front, right for the SPEC 8 rig)."""

    cameras: tuple[Camera, ...]

    def __post_init__(self):
        if not self.cameras:
            raise BevkitError("a camera rig needs at least one camera")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise BevkitError(f"camera names must be unique, got {names}")

    def __iter__(self):
        return iter(self.cameras)

    def __len__(self):
        return len(self.cameras)

    def __getitem__(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def scaled(self, width: int, height: int) -> "CameraRig":
        return CameraRig(tuple(c.scaled(width, height) for c in self.cameras))

    def to_dict(self) -> dict:
        return {"cameras": [c.to_dict() for c in self.cameras]}

    @classmethod
    def from_dict(cls, d: dict) -> "CameraRig":
        return cls(tuple(Camera.from_dict(c) for c in d["cameras"]))


def turn_views(images: np.ndarray, cameras, delta_deg: float) -> np.ndarray:
    """The views (N, 3, H, W) (or (N, H, W, 3)) uint8 of the cameras ``cameras`` (each at the
    images' size) as they would look with the ego turned by ``delta_deg`` (+ = left): each image
    warped by its `Camera.turn_homography` (bilinear), the strip the turn brings in from outside
    the field of view filled by repeating the edge pixels. A data augmentation for the ego's
    heading at a stop (`bevkit train redlight --turn-jitter`)."""
    import cv2
    images = np.asarray(images)
    chw = images.shape[1] == 3 and images.shape[-1] != 3
    out = np.empty_like(images)
    for k, cam in enumerate(cameras):
        img = images[k].transpose(1, 2, 0) if chw else images[k]
        h, w = img.shape[:2]
        if (cam.width, cam.height) != (w, h):
            raise BevkitError(f"turn_views: camera '{cam.name}' is {cam.width}x{cam.height}, "
                              f"its image {w}x{h}; scale the camera to the image first")
        warped = cv2.warpPerspective(np.ascontiguousarray(img), cam.turn_homography(delta_deg),
                                     (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        out[k] = warped.transpose(2, 0, 1) if chw else warped
    return out


def default_rig(width: int = 320, height: int = 160, fov_deg: float = 100.0, x: float = 1.3,
                z: float = 2.3, side_yaw_deg: float = 60.0) -> CameraRig:
    """The SPEC 8 rig: cam_left (+60 deg, i.e. to the left), cam_front, cam_right (-60 deg)."""
    return CameraRig((
        Camera("cam_left", width, height, fov_deg, x, 0.0, z, +side_yaw_deg),
        Camera("cam_front", width, height, fov_deg, x, 0.0, z, 0.0),
        Camera("cam_right", width, height, fov_deg, x, 0.0, z, -side_yaw_deg),
    ))


def world_to_ego_3d(points, ego_xy, ego_yaw: float) -> np.ndarray:
    """World (..., 3) -> ego frame (..., 3); z is unchanged (flat ground)."""
    p = np.asarray(points, dtype=np.float64)
    dx = p[..., 0] - ego_xy[0]
    dy = p[..., 1] - ego_xy[1]
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    return np.stack([c * dx + s * dy, -s * dx + c * dy, p[..., 2]], -1)
