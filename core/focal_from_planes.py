"""The focal length that squares a room: a correction of a weakly observed self-calibrated focal.

On short, low-resolution orbits the free focal is barely observable (orbit_320: it lowers the reprojection
cost by 0.3 % and lands 2.6 % short), and a focal error bends depth: the room's floor and walls then meet at
81-88° instead of 90°, and the cloud stands 6-12 cm off its true surfaces. When the largest planes come out
nearly, but not quite, perpendicular or parallel, the focal that makes them so is taken, provided the images
fit it about as well (bench/results/planes.md, occlusion.md).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .camera import invert_rigid
from .reconstruction import Reconstruction
from .tracking.bundle import CameraModel, bundle_adjust, reprojection_errors

MIN_INLIERS = 100  # planes smaller than this are not trusted to give a normal to a fraction of a degree
MAX_PLANES = 6
NEAR_DEG = 12.0  # a pair within this of 90° (0°) is taken for perpendicular (parallel) surfaces
TRIGGER_DEG = 1.5  # a worst pair within this of square is left alone (good solves: 0.0-0.9°)
SEARCH = 0.08  # focal factors tried: 1 ± SEARCH
STEPS = 9
#: The squared room's mean squared reprojection error may exceed the solve's by this. Where the focal is weakly
#: observed the cost hardly moves (orbit_320: +0.4 % for the true focal, 2.8 % away); where the images do fix it,
#: planes off square are the cloud's noise, not the focal (shake_960: 3.1° off with a focal 0.15 % from the
#: truth; squaring it would cost +2.1 % and move the focal 1.6 % away), and the images win.
MAX_COST_INCREASE = 0.01
ITERATIONS = 20


@dataclass
class FocalFromPlanes:
    focal_px_before: float
    focal_px_after: float
    worst_deg_before: float
    worst_deg_after: float
    cost_ratio: float  # mean squared reprojection error after / before (each after the same adjustment)
    applied: bool
    reason: str

    def to_report(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def square_room_focal(rec: Reconstruction, planes: list) -> tuple[Reconstruction, FocalFromPlanes | None]:
    """(reconstruction with the corrected focal, what was done); (rec, None) when there is nothing to correct (a
    tripod solve, a focal held as given) or the planes give no evidence."""
    if rec.mode != "full" or not rec.quality.get("focal_refined"):
        return rec, None
    big = sorted((p for p in planes if len(p.inlier_indices) >= MIN_INLIERS),
                 key=lambda p: -len(p.inlier_indices))[:MAX_PLANES]
    pairs = _square_pairs([np.asarray(p.normal, float) for p in big])
    if not any(target == 90.0 for _, _, target in pairs):
        return rec, None
    worst_before = _worst_deviation([np.asarray(p.normal, float) for p in big], pairs)
    if worst_before <= TRIGGER_DEG:
        return rec, None
    solve = _Solve(rec)
    inliers = [np.asarray(p.inlier_indices) for p in big]

    def evaluate(f: float) -> tuple[float, float, tuple]:
        """(RMS deviation from square, reprojection cost, adjusted state) with the focal held at f."""
        state = solve.adjust(f)
        normals = [_plane_normal(state[3][idx]) for idx in inliers]
        return _rms_deviation(normals, pairs), solve.cost(state), state

    f0 = solve.cam.f
    factors = np.linspace(1.0 - SEARCH, 1.0 + SEARCH, STEPS)  # its middle one is the solve's own focal
    grid = [evaluate(f0 * k) for k in factors]
    scores = [score for score, _, _ in grid]
    best = int(np.argmin(scores))
    k = factors[best]
    _, cost_after, state = grid[best]
    if 0 < best < STEPS - 1:  # a parabola through the best and its neighbours
        a, b, c = scores[best - 1], scores[best], scores[best + 1]
        denom = a - 2.0 * b + c
        if denom > 0:
            k += 0.5 * (a - c) / denom * (factors[1] - factors[0])
            _, cost_after, state = evaluate(f0 * k)
    cost_before = grid[STEPS // 2][1]
    worst_after = _worst_deviation([_plane_normal(state[3][idx]) for idx in inliers], pairs)
    ratio = cost_after / max(cost_before, 1e-12)
    info = FocalFromPlanes(float(f0), float(f0 * k), float(worst_before), float(worst_after), float(ratio), False, "")
    if best in (0, STEPS - 1):
        info.reason = f"the squaring focal lies beyond ±{SEARCH:.0%} of the solved one: kept"
    elif worst_after > 0.5 * worst_before:
        info.reason = f"no focal squares the planes (worst pair {worst_after:.2f}° off): kept"
    elif ratio > 1.0 + MAX_COST_INCREASE:
        info.reason = f"the images fit the squaring focal {ratio - 1.0:.1%} worse: kept"
    else:
        info.applied = True
        info.reason = (f"planes {worst_before:.1f}° off square with the self-calibrated focal, "
                       f"{worst_after:.2f}° with {f0 * k:.1f} px ({k - 1.0:+.1%})")
        return solve.reconstruction(state), info
    return rec, info


def _square_pairs(normals: list[np.ndarray]) -> list[tuple[int, int, float]]:
    out = []
    for i in range(len(normals)):
        for j in range(i + 1, len(normals)):
            angle = _angle_deg(normals[i], normals[j])
            if abs(angle - 90.0) < NEAR_DEG:
                out.append((i, j, 90.0))
            elif angle < NEAR_DEG:
                out.append((i, j, 0.0))
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(float(a @ b)) / np.linalg.norm(a) / np.linalg.norm(b), 0.0, 1.0))))


def _worst_deviation(normals, pairs) -> float:
    return max(abs(_angle_deg(normals[i], normals[j]) - target) for i, j, target in pairs)


def _rms_deviation(normals, pairs) -> float:
    return float(np.sqrt(np.mean([(_angle_deg(normals[i], normals[j]) - target) ** 2 for i, j, target in pairs])))


def _plane_normal(points: np.ndarray) -> np.ndarray:
    """Smallest principal direction about the median (`planes.fit_plane` centres on the mean, which a plane's
    stray inliers in a low-resolution cloud pull: orbit_320's squared focal 231.5 px with the median, 232.5 with
    the mean; truth 231.1)."""
    return np.linalg.svd(points - np.median(points, axis=0), full_matrices=False)[2][2]


class _Solve:
    """The reconstruction as bundle-adjustment arrays, re-adjusted with the focal held at a given value."""

    def __init__(self, rec: Reconstruction) -> None:
        self.rec = rec
        intr = rec.intrinsics
        k1 = float(intr.distortion_params[0]) if intr.distortion_model == "radial_k1" else 0.0
        self.cam = CameraModel(0.5 * (intr.fx + intr.fy), intr.cx, intr.cy, k1, intr.width, intr.height)
        cam_from_world = invert_rigid(rec.world_from_cv_cam)
        self.R, self.t = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
        obs = rec.observations[np.isin(rec.observations[:, 1].astype(np.int64), rec.frames)]
        order = np.argsort(rec.frames)
        self.obs_pt = obs[:, 0].astype(np.int64)
        self.obs_cam = order[np.searchsorted(rec.frames[order], obs[:, 1].astype(np.int64))]
        self.obs_xy = obs[:, 2:4].astype(np.float64)

    def adjust(self, f: float) -> tuple:
        cam = replace(self.cam, f=float(f))
        return bundle_adjust(cam, self.R, self.t, self.rec.points_xyz.astype(np.float64), self.obs_cam, self.obs_pt,
                             self.obs_xy, max_iterations=ITERATIONS)

    def cost(self, state: tuple, cap_px: float = 4.0) -> float:
        cam, R, t, X = state
        err = reprojection_errors(cam, R, t, X, self.obs_cam, self.obs_pt, self.obs_xy)
        return float(np.mean(np.minimum(err, cap_px) ** 2))

    def reconstruction(self, state: tuple) -> Reconstruction:
        cam, R, t, X = state
        cam_from_world = np.tile(np.eye(4), (len(R), 1, 1))
        cam_from_world[:, :3, :3], cam_from_world[:, :3, 3] = R, t
        world_from_cam = invert_rigid(cam_from_world)
        err = reprojection_errors(cam, R, t, X, self.obs_cam, self.obs_pt, self.obs_xy)
        per_point = np.bincount(self.obs_pt, weights=np.where(np.isfinite(err), err, 0.0), minlength=len(X))
        counts = np.maximum(np.bincount(self.obs_pt, minlength=len(X)), 1)
        per_frame = np.bincount(self.obs_cam, weights=np.where(np.isfinite(err), err, 0.0), minlength=len(R))
        frame_counts = np.maximum(np.bincount(self.obs_cam, minlength=len(R)), 1)
        intr = replace(self.rec.intrinsics, fx=cam.f, fy=cam.f)
        return replace(self.rec, intrinsics=intr, world_from_cv_cam=world_from_cam, points_xyz=X,
                       points_error_px=per_point / counts, frame_error_px=per_frame / frame_counts,
                       quality=dict(self.rec.quality))
