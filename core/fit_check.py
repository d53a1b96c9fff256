"""Re-verify a gallery object at a given pose (an artist's nudge) against the points it should explain."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import invert_rigid
from .fitting_search import truncated_score
from .gallery import GalleryModel


@dataclass
class PoseCheck:
    score: float  # truncated-quadratic score: 1 when every point lies on the surface
    inlier_ratio: float  # points within `inlier_m` of the surface
    residual_m: float | None  # median distance of the inliers


def check_pose(model: GalleryModel, world_from_object: np.ndarray, points_world: np.ndarray,
               inlier_m: float = 0.006) -> PoseCheck:
    """Distances from the points to the entry's surface samples at `world_from_object` (which may carry
    a uniform scale, as fits made before the metric scale was known do)."""
    points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if not len(points):
        return PoseCheck(0.0, 0.0, None)
    m = np.asarray(world_from_object, dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    local = points @ invert_rigid(m)[:3, :3].T + invert_rigid(m)[:3, 3]
    dist_m = model.tree.query(local)[0] * scale
    inliers = dist_m <= inlier_m
    return PoseCheck(truncated_score(dist_m, inlier_m), float(inliers.mean()),
                     float(np.median(dist_m[inliers])) if inliers.any() else None)
