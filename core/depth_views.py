"""A LiDAR capture's depth maps with their cameras in the scene's world, read once: the sight lines the
gallery fit's checks use (`core.depth_fit_check`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics
from .depth_fusion import FRAMES_USED, pixel_points, spread_frames
from .depth_planes import MIN_CONFIDENCE


@dataclass
class DepthViews:
    """Depth maps (metres, NaN = none) with their confidence maps (or None), intrinsics at the depth resolution,
    a world_from_cv_cam per map (world units; None: no camera) and the phone metres per world unit."""

    depths: list
    confidences: list | None
    intrinsics: Intrinsics
    cameras: list
    m_per_unit: float

    @classmethod
    def load(cls, depths, confidences, intrinsics: Intrinsics, cameras: list, m_per_unit: float,
             max_frames: int = FRAMES_USED) -> "DepthViews":
        """At most max_frames of the maps, evenly spread over those with a camera, read once."""
        return cls(depths, confidences, intrinsics, cameras, m_per_unit).subset(spread_frames(cameras, max_frames))

    def subset(self, frames: list[int]) -> "DepthViews":
        """These maps only (indices into this one's)."""
        return DepthViews([self.depths[k] for k in frames],
                          None if self.confidences is None else [self.confidences[k] for k in frames],
                          self.intrinsics, [self.cameras[k] for k in frames], self.m_per_unit)

    def sight_lines(self, centre_world, radius_world: float) -> tuple[np.ndarray, np.ndarray]:
        """(origins, targets), world (N, 3) each: every confident depth pixel whose ray passes within
        radius_world of centre_world, from its camera centre to the surface it measured."""
        centre = np.asarray(centre_world, float)
        intr = self.intrinsics
        origins, targets = [], []
        for k, world_from_cam in enumerate(self.cameras):
            pose = np.asarray(world_from_cam, float)
            c = pose[:3, :3].T @ (centre - pose[:3, 3])
            if c[2] <= radius_world:
                continue  # the sphere reaches behind the camera: its image is not a box
            depth = np.asarray(self.depths[k], np.float32)
            h, w = depth.shape
            # the sphere's image lies within this box (its centre's projection ± the radius at its near side)
            reach_px = max(intr.fx, intr.fy) * radius_world / (c[2] - radius_world)
            u0, v0 = intr.fx * c[0] / c[2] + intr.cx, intr.fy * c[1] / c[2] + intr.cy
            cols = slice(max(int(u0 - reach_px), 0), min(int(np.ceil(u0 + reach_px)) + 1, w))
            rows = slice(max(int(v0 - reach_px), 0), min(int(np.ceil(v0 + reach_px)) + 1, h))
            valid = np.zeros(depth.shape, bool)
            valid[rows, cols] = True
            valid &= np.isfinite(depth) & (depth > 0)
            if self.confidences is not None:
                valid &= np.asarray(self.confidences[k]) >= MIN_CONFIDENCE
            if not valid.any():
                continue
            _, _, points = pixel_points(depth.astype(np.float64) / self.m_per_unit, valid, intr, pose)
            targets.append(points)
            origins.append(np.broadcast_to(pose[:3, 3], points.shape))
        if not targets:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.concatenate(origins), np.concatenate(targets)
