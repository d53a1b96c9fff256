"""Occlusion and physics metrics for the occlusion benchmark (pure numpy/scipy, no Blender).

Masks are boolean (H, W) images of the pixels where a virtual probe is visible; cameras are OpenCV
(`cam_from_world`, `core.camera.Intrinsics`), so pixel (row i, column j) is the ray through (x=j, y=i).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.camera import Intrinsics

#: A pixel shows the probe when the render's alpha is at least this (anti-aliased edges split evenly).
ALPHA_THRESHOLD = 0.5


def alpha_mask(rgba: np.ndarray, threshold: float = ALPHA_THRESHOLD) -> np.ndarray:
    """Visible-probe mask from an RGBA render (uint8 or uint16 PNG, or float in 0..1)."""
    alpha = np.asarray(rgba)[..., 3]
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(alpha.dtype, 1.0)
    return alpha.astype(np.float64) / scale >= threshold


def iou(a: np.ndarray, b: np.ndarray) -> float | None:
    """Intersection over union of two masks; None when both are empty (nothing to compare)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else None


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) unit ray directions in the OpenCV camera through every pixel centre."""
    j, i = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    rays = np.stack([(j - intr.cx) / intr.fx, (i - intr.cy) / intr.fy, np.ones_like(j)], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def sphere_mask(intr: Intrinsics, cam_from_world: np.ndarray, centre_world: np.ndarray, radius: float,
                rays: np.ndarray | None = None) -> np.ndarray:
    """Exact silhouette of a sphere with nothing in front of it: the pixels whose ray passes within
    `radius` of the centre (in front of the camera)."""
    rays = pixel_rays(intr) if rays is None else rays
    centre = cam_from_world[:3, :3] @ np.asarray(centre_world, float) + cam_from_world[:3, 3]
    dist = np.linalg.norm(centre)
    if dist <= radius:
        return np.ones(rays.shape[:2], dtype=bool)
    along = rays @ centre
    return (along > 0) & (along >= np.sqrt(dist**2 - radius**2))


def dilate(mask: np.ndarray, pixels: int) -> np.ndarray:
    """Grow a mask by a square of ±`pixels` (used to keep render batches apart)."""
    out = mask.copy()
    for axis in (0, 1):
        grown = out.copy()
        for k in range(1, pixels + 1):
            grown |= np.roll(out, k, axis=axis) | np.roll(out, -k, axis=axis)
        out = grown
    return out


def score_frames(est: dict[int, np.ndarray], truth: dict[int, np.ndarray], min_pixels: int = 1) -> dict:
    """Per-frame IoU over the frames where the true visible mask is not empty, and the frames where
    the probe should be hidden but shows (`leak_frames`: at least 20 pixels visible)."""
    ious, leaks = {}, []
    for frame, gt in truth.items():
        if gt.sum() >= min_pixels:
            ious[frame] = iou(est[frame], gt)
        elif est[frame].sum() >= 20:
            leaks.append(frame)
    values = list(ious.values())
    return {"iou": ious, "min_iou": min(values) if values else None,
            "mean_iou": float(np.mean(values)) if values else None, "leak_frames": leaks}


# ------------------------------------------------------------------ physics

def winding_number(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                   max_pairs: int = 2_000_000) -> np.ndarray:
    """Generalised winding number of a closed triangle mesh at each point (≈1 inside, ≈0 outside);
    robust to small holes, needs no spatial index (Van Oosterom–Strackee solid angles)."""
    tri = np.asarray(vertices, float)[np.asarray(faces)]
    out = np.zeros(len(points))
    step = max(1, max_pairs // max(len(tri), 1))
    for start in range(0, len(points), step):
        p = np.asarray(points[start:start + step], float)
        a, b, c = (tri[None, :, k, :] - p[:, None, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        denom = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
                 + np.einsum("pfi,pfi->pf", c, a) * lb)
        out[start:start + len(p)] = np.arctan2(det, denom).sum(axis=1) / (2.0 * np.pi)
    return out


class Solid:
    """A closed mesh for penetration tests: inside by winding number, depth by distance to dense surface samples."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, spacing_m: float = 0.002):
        self.vertices = np.asarray(vertices, float)
        self.faces = np.asarray(faces, int)
        tri = self.vertices[self.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        rng = np.random.default_rng(0)
        counts = rng.poisson(area / spacing_m**2) + 1
        idx = np.repeat(np.arange(len(tri)), counts)
        u, v = rng.random((2, len(idx)))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[idx]
        samples = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        self.tree = cKDTree(np.vstack([samples, self.vertices]))
        self.lo, self.hi = self.vertices.min(axis=0), self.vertices.max(axis=0)

    def penetration_m(self, points: np.ndarray) -> float:
        """How deep the deepest of `points` lies inside the solid (0 when none is inside)."""
        pts = np.asarray(points, float)
        near = np.all((pts >= self.lo) & (pts <= self.hi), axis=1)
        if not near.any():
            return 0.0
        pts = pts[near]
        inside = winding_number(pts, self.vertices, self.faces) > 0.5
        if not inside.any():
            return 0.0
        return float(self.tree.query(pts[inside])[0].max())


def box_samples(half_extent: float, per_side: int = 7) -> np.ndarray:
    """A regular grid filling a cube of ±`half_extent` (its own frame), surface included."""
    g = np.linspace(-half_extent, half_extent, per_side)
    return np.stack(np.meshgrid(g, g, g), axis=-1).reshape(-1, 3)
