"""The tracker's output: intrinsics, per-frame camera poses and a coloured sparse cloud.

Poses are stored in the OpenCV camera convention (`world_from_cv_cam`); report.json and
Blender get the Blender convention through `core.camera.blender_from_opencv_cam`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Intrinsics


@dataclass
class Reconstruction:
    """A solved camera track.

    frames: Blender frame numbers (footage frame 1 is 1) of every registered frame.
    world_from_cv_cam: (F, 4, 4) poses of those frames, OpenCV camera convention.
    frame_error_px: (F,) mean reprojection error of each registered frame.
    frame_track_count: (F,) number of 2D tracks observed in each registered frame.
    points_xyz: (N, 3) world positions; points_rgb: (N, 3) uint8; points_error_px: (N,).
    observations: (M, 4) rows of [point index, frame number, x_px, y_px] in full-resolution
        OpenCV pixel coordinates; each point's rows form one 2D track.
    mode: "full" (6-DoF solve) or "tripod" (rotation only: points lie at unit depth).
    moving_observations: (K, 4) rows of [track id, frame number, x_px, y_px] of the 2D tracks on things
        that moved by themselves (no static point explains them); empty when none or not measured.
    scale_m_per_unit: metres per reconstruction unit, once a scale source is known.
    """

    intrinsics: Intrinsics
    frames: np.ndarray
    world_from_cv_cam: np.ndarray
    frame_error_px: np.ndarray
    frame_track_count: np.ndarray
    points_xyz: np.ndarray
    points_rgb: np.ndarray
    points_error_px: np.ndarray
    observations: np.ndarray
    mode: str = "full"
    quality: dict = field(default_factory=dict)
    moving_observations: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames, dtype=np.int64).reshape(-1)
        self.world_from_cv_cam = np.asarray(self.world_from_cv_cam, dtype=np.float64).reshape(-1, 4, 4)
        self.frame_error_px = np.asarray(self.frame_error_px, dtype=np.float64).reshape(-1)
        self.frame_track_count = np.asarray(self.frame_track_count, dtype=np.int64).reshape(-1)
        self.points_xyz = np.asarray(self.points_xyz, dtype=np.float64).reshape(-1, 3)
        self.points_rgb = np.asarray(self.points_rgb, dtype=np.uint8).reshape(-1, 3)
        self.points_error_px = np.asarray(self.points_error_px, dtype=np.float64).reshape(-1)
        self.observations = np.asarray(self.observations, dtype=np.float64).reshape(-1, 4)
        self.moving_observations = np.asarray(
            np.zeros((0, 4)) if self.moving_observations is None else self.moving_observations, dtype=np.float64
        ).reshape(-1, 4)
        n_f, n_p = len(self.frames), len(self.points_xyz)
        for name, arr, n in (
            ("world_from_cv_cam", self.world_from_cv_cam, n_f),
            ("frame_error_px", self.frame_error_px, n_f),
            ("frame_track_count", self.frame_track_count, n_f),
            ("points_rgb", self.points_rgb, n_p),
            ("points_error_px", self.points_error_px, n_p),
        ):
            if len(arr) != n:
                raise ValueError(f"{name} has {len(arr)} rows, expected {n}")
        if self.mode not in ("full", "tripod"):
            raise ValueError(f"unknown reconstruction mode {self.mode!r}")

    def pose(self, frame: int) -> np.ndarray | None:
        """world_from_cv_cam of a Blender frame number, or None if it was not registered."""
        idx = np.flatnonzero(self.frames == frame)
        return self.world_from_cv_cam[idx[0]] if len(idx) else None

    def frame_index(self, frame_numbers) -> tuple[np.ndarray, np.ndarray]:
        """(row of each frame number in `frames`, whether that frame is registered); rows of unregistered
        frames are meaningless."""
        frame_numbers = np.asarray(frame_numbers, dtype=np.int64)
        index = np.searchsorted(self.frames, frame_numbers)
        registered = (index < len(self.frames)) & (self.frames[np.minimum(index, len(self.frames) - 1)]
                                                   == frame_numbers)
        return index, registered

    def view_directions(self) -> np.ndarray:
        """(N, 3) unit direction from the cameras to each point: the mean of its observations' lines of sight
        (NaN for a point no registered frame observed). Tells a surface the cameras faced from one seen edge-on."""
        index, ok = self.frame_index(self.observations[:, 1])
        pid, index = self.observations[ok, 0].astype(np.int64), index[ok]
        sight = self.points_xyz[pid] - self.world_from_cv_cam[index, :3, 3]
        sight /= np.maximum(np.linalg.norm(sight, axis=1, keepdims=True), 1e-300)
        total = np.zeros((len(self.points_xyz), 3))
        np.add.at(total, pid, sight)
        norm = np.linalg.norm(total, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(norm > 0, total / norm, np.nan)

    def transformed(self, new_from_old: np.ndarray) -> "Reconstruction":
        """The same reconstruction in another world frame (a similarity: rotation, translation, scale)."""
        m = np.asarray(new_from_old, dtype=np.float64)
        scale = np.cbrt(np.linalg.det(m[:3, :3]))
        poses = m @ self.world_from_cv_cam
        poses[:, :3, :3] /= scale  # keep camera rotations orthonormal
        points = self.points_xyz @ m[:3, :3].T + m[:3, 3]
        return Reconstruction(
            self.intrinsics, self.frames.copy(), poses, self.frame_error_px.copy(),
            self.frame_track_count.copy(), points, self.points_rgb.copy(),
            self.points_error_px.copy(), self.observations.copy(), self.mode, dict(self.quality),
            self.moving_observations.copy(),
        )

    def save_npz(self, path) -> None:
        """Cache format: everything needed to rebuild the object without re-tracking."""
        import json

        np.savez_compressed(
            path,
            intrinsics=json.dumps(self.intrinsics.to_dict()),
            frames=self.frames,
            world_from_cv_cam=self.world_from_cv_cam,
            frame_error_px=self.frame_error_px,
            frame_track_count=self.frame_track_count,
            points_xyz=self.points_xyz,
            points_rgb=self.points_rgb,
            points_error_px=self.points_error_px,
            observations=self.observations,
            moving_observations=self.moving_observations,
            mode=self.mode,
            quality=json.dumps(self.quality),
        )

    @classmethod
    def load_npz(cls, path) -> "Reconstruction":
        import json

        d = np.load(path, allow_pickle=False)
        return cls(
            Intrinsics.from_dict(json.loads(str(d["intrinsics"]))),
            d["frames"], d["world_from_cv_cam"], d["frame_error_px"], d["frame_track_count"],
            d["points_xyz"], d["points_rgb"], d["points_error_px"], d["observations"],
            str(d["mode"]), json.loads(str(d["quality"])),
            d["moving_observations"] if "moving_observations" in d.files else None,
        )
