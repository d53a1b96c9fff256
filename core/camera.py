"""Camera intrinsics and the one place that converts OpenCV ↔ Blender camera frames.

OpenCV camera: x right, y down, looking along +Z (used inside tracking code).
Blender camera: x right, y up, looking along −Z (used in Blender data and report.json).
Pixel coordinates are OpenCV's: the centre of the top-left pixel is (0, 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field, asdict

import numpy as np

#: Phone default: 26 mm full-frame-equivalent focal length on a 36 mm wide sensor.
PHONE_FOCAL_MM = 26.0
SENSOR_WIDTH_MM = 36.0

#: Flips y and z: converts a camera frame between the OpenCV and Blender conventions.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])

DISTORTION_MODELS = {
    "pinhole": 0,  # no distortion
    "radial_k1": 1,  # k1 on normalised coordinates (COLMAP SIMPLE_RADIAL)
    "radial_k1k2": 2,  # k1, k2 (COLMAP RADIAL); Blender POLYNOMIAL with k3 = 0
}


@dataclass
class Intrinsics:
    """Pinhole intrinsics in pixels of the full-resolution footage, plus radial distortion."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion_model: str = "pinhole"
    distortion_params: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.distortion_model not in DISTORTION_MODELS:
            raise ValueError(f"unknown distortion model {self.distortion_model!r}")
        n = DISTORTION_MODELS[self.distortion_model]
        params = [float(p) for p in self.distortion_params]
        self.distortion_params = (params + [0.0] * n)[:n]

    @classmethod
    def phone_default(cls, width: int, height: int, focal_mm: float | None = None) -> "Intrinsics":
        """Square pixels, centred principal point, focal from the 35 mm equivalent.

        The 36 mm sensor width maps to the longer image side, so portrait and
        landscape clips of the same phone get the same focal length in pixels.
        """
        f_px = (focal_mm or PHONE_FOCAL_MM) / SENSOR_WIDTH_MM * max(width, height)
        return cls(f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def opencv_dist(self) -> np.ndarray:
        """Distortion coefficients in OpenCV's (k1, k2, p1, p2, k3) order."""
        k = list(self.distortion_params) + [0.0, 0.0]
        return np.array([k[0], k[1], 0.0, 0.0, 0.0])

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the same camera on an image resized by `factor` (pixel centres kept)."""
        return Intrinsics(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            int(round(self.width * factor)),
            int(round(self.height * factor)),
            self.distortion_model,
            list(self.distortion_params),
        )

    def focal_mm(self, sensor_width_mm: float = SENSOR_WIDTH_MM) -> float:
        """Focal length in mm for a sensor of `sensor_width_mm` across the longer side."""
        return self.fx * sensor_width_mm / max(self.width, self.height)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def blender_from_opencv_cam(world_from_cam: np.ndarray) -> np.ndarray:
    """Convert `world_from_cam` between the OpenCV and Blender camera conventions.

    The conversion flips the camera's y and z axes; it is its own inverse, so the
    same function converts Blender → OpenCV. Accepts (4, 4) or (N, 4, 4).
    """
    return np.asarray(world_from_cam, dtype=np.float64) @ _FLIP_YZ


opencv_from_blender_cam = blender_from_opencv_cam


def invert_rigid(dst_from_src: np.ndarray) -> np.ndarray:
    """Inverse of a 4×4 rigid or similarity transform (rotation may carry uniform scale)."""
    m = np.asarray(dst_from_src, dtype=np.float64)
    linear = m[..., :3, :3]
    inv = np.zeros_like(m)
    inv_linear = np.linalg.inv(linear)
    inv[..., :3, :3] = inv_linear
    inv[..., :3, 3] = -(inv_linear @ m[..., :3, 3, None])[..., 0]
    inv[..., 3, 3] = 1.0
    return inv


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """4×4 similarity `dst_from_src` minimising Σ‖dst − (s R src + t)‖² (Umeyama 1991); rigid if not with_scale."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    u, d, vt = np.linalg.svd(xd.T @ xs / len(src))
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
    rot = u @ sign @ vt
    var_s = (xs**2).sum() / len(src)
    scale = float(np.trace(np.diag(d) @ sign) / var_s) if with_scale and var_s > 0 else 1.0
    m = np.eye(4)
    m[:3, :3] = scale * rot
    m[:3, 3] = mu_d - scale * rot @ mu_s
    return m


def project(intr: Intrinsics, cam_from_world: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """Project world points with an OpenCV camera; returns (N, 2) pixels (NaN behind the camera)."""
    pts = np.asarray(points_world, dtype=np.float64)
    cam = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = cam[:, :2] / z[:, None]
    r2 = (xn**2).sum(axis=1)
    k = list(intr.distortion_params) + [0.0, 0.0]
    radial = 1.0 + k[0] * r2 + k[1] * r2**2
    xd = xn * radial[:, None]
    uv = np.stack([intr.fx * xd[:, 0] + intr.cx, intr.fy * xd[:, 1] + intr.cy], axis=1)
    uv[z <= 0] = np.nan
    return uv
