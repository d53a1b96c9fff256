"""Camera-tracking accuracy metrics against synthetic ground truth (pure numpy).

Poses are `world_from_cam` (4×4) in the OpenCV camera convention; frames are matched by number.
"""
from __future__ import annotations

import numpy as np

from core.camera import Intrinsics, invert_rigid, project, umeyama  # noqa: F401  (umeyama: re-exported)


def align_rotations(est_world_from_cam: np.ndarray, true_world_from_cam: np.ndarray) -> np.ndarray:
    """Rotation `true_world_from_est_world` best mapping the estimated camera orientations onto the true ones."""
    m = sum(t[:3, :3] @ e[:3, :3].T for e, t in zip(est_world_from_cam, true_world_from_cam))
    u, _, vt = np.linalg.svd(m)
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ sign @ vt


def align_poses(est_world_from_cam: np.ndarray, true_world_from_cam: np.ndarray, ahead_m: float = 1.5,
                with_scale: bool = True) -> np.ndarray:
    """Similarity `true_from_est` from the camera centres and a point `ahead_m` (true metres) ahead of each.

    For scene geometry (planes, occluders) rather than ATE: on a short orbit the centres lie near a line,
    which leaves the rotation about that chord loosely tied (0.25 deg on orbit_960d, which put the table top
    5 mm high); the points ahead tie it by where the cameras look."""
    est, true = np.asarray(est_world_from_cam, float), np.asarray(true_world_from_cam, float)
    scale = float(np.cbrt(np.linalg.det(umeyama(est[:, :3, 3], true[:, :3, 3], with_scale)[:3, :3])))
    est_ahead = est[:, :3, 3] + est[:, :3, 2] * ahead_m / scale
    true_ahead = true[:, :3, 3] + true[:, :3, 2] * ahead_m
    return umeyama(np.vstack([est[:, :3, 3], est_ahead]), np.vstack([true[:, :3, 3], true_ahead]), with_scale)


def apply_similarity(new_from_old: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """Camera poses in the new world; scale is removed from the rotations (cameras stay rigid)."""
    scale = np.cbrt(np.linalg.det(new_from_old[:3, :3]))
    out = new_from_old @ np.asarray(world_from_cam, float)
    out[:, :3, :3] /= scale
    return out


def path_length(centres: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())


def ate(est_world_from_cam: np.ndarray, true_world_from_cam: np.ndarray) -> dict:
    """Absolute trajectory error of camera centres after Sim(3) alignment, also as % of the true path length."""
    est_c, true_c = est_world_from_cam[:, :3, 3], true_world_from_cam[:, :3, 3]
    true_from_est = umeyama(est_c, true_c)
    aligned = est_c @ true_from_est[:3, :3].T + true_from_est[:3, 3]
    rmse = float(np.sqrt(((aligned - true_c) ** 2).sum(axis=1).mean()))
    length = path_length(true_c)
    return {"rmse_m": rmse, "path_m": length, "ate_pct": 100.0 * rmse / length if length > 0 else None,
            "true_from_est": true_from_est}


def rotation_angle_deg(r: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices (…, 3, 3) in degrees."""
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def relative_rotation_error_deg(est_world_from_cam: np.ndarray, true_world_from_cam: np.ndarray) -> dict:
    """Error of each frame's rotation relative to the first frame (a tripod solve's own reference)."""
    est_r, true_r = est_world_from_cam[:, :3, :3], true_world_from_cam[:, :3, :3]
    est_rel = np.swapaxes(est_r[0], -1, -2)[None] @ est_r
    true_rel = np.swapaxes(true_r[0], -1, -2)[None] @ true_r
    err = rotation_angle_deg(np.swapaxes(est_rel, -1, -2) @ true_rel)
    return {"median_deg": float(np.median(err)), "max_deg": float(err.max())}


def focal_error_pct(est: Intrinsics, truth: Intrinsics) -> float:
    return 100.0 * abs(est.fx - truth.fx) / truth.fx


def frames_registered_pct(frames: np.ndarray, frame_count: int) -> float:
    return 100.0 * len(np.unique(frames)) / frame_count


def ar_sliding(points_world: np.ndarray, est_intr: Intrinsics, est_world_from_cam: np.ndarray,
               true_intr: Intrinsics, true_world_from_cam: np.ndarray) -> dict:
    """How much a virtual object pinned to real surface points slides against the real image.

    Projects the true points with the (aligned) estimated cameras and the true cameras; the per-frame
    pixel error vector of each point gives drift = RMS spread about its own mean over the clip (a
    constant offset is invisible to the viewer) and jitter = RMS of its frame-to-frame change.
    Points outside the true image or behind a camera in a frame are left out of that frame.
    """
    errs = []
    for est, true in zip(est_world_from_cam, true_world_from_cam):
        uv_est = project(est_intr, invert_rigid(est), points_world)
        uv_true = project(true_intr, invert_rigid(true), points_world)
        inside = (uv_true[:, 0] >= 0) & (uv_true[:, 0] <= true_intr.width - 1) & \
                 (uv_true[:, 1] >= 0) & (uv_true[:, 1] <= true_intr.height - 1)
        e = uv_est - uv_true
        e[~inside] = np.nan
        errs.append(e)
    errs = np.asarray(errs)  # (F, P, 2)
    spread, steps = [], []
    for p in range(errs.shape[1]):
        e = errs[:, p]
        ok = np.all(np.isfinite(e), axis=1)
        if ok.sum() < 2:
            continue
        spread.append(e[ok] - e[ok].mean(axis=0))
        consecutive = ok[1:] & ok[:-1]
        steps.append((e[1:] - e[:-1])[consecutive])
    if not spread:
        return {"drift_px": None, "jitter_px": None, "points": 0}
    spread, steps = np.concatenate(spread), np.concatenate(steps)
    return {"drift_px": float(np.sqrt((spread**2).sum(axis=1).mean())),
            "jitter_px": float(np.sqrt((steps**2).sum(axis=1).mean())) if len(steps) else None,
            "points": len(spread)}


def evaluate(frames: np.ndarray, est_world_from_cam: np.ndarray, est_intr: Intrinsics,
             true_frames: np.ndarray, true_world_from_cam: np.ndarray, true_intr: Intrinsics,
             anchor_points_world: np.ndarray, tripod: bool) -> dict:
    """Every tracking metric of one solve against the truth.

    Full clips: Sim(3)-align the estimated camera centres to the truth (ATE), then apply that alignment
    to the cameras for the AR sliding metric. Tripod clips (the true centre never moves): align only
    the rotations and put the estimated cameras at the true centres; report rotation error instead of ATE.
    """
    frame_count = len(true_frames)
    out = {"frames_registered_pct": frames_registered_pct(frames, frame_count) if len(frames) else 0.0,
           "focal_error_pct": focal_error_pct(est_intr, true_intr),
           "ate_pct": None, "ate_m": None, "drift_px": None, "jitter_px": None,
           "rotation_median_deg": None, "rotation_max_deg": None}
    index = {int(f): i for i, f in enumerate(true_frames)}
    common = [(i, index[int(f)]) for i, f in enumerate(frames) if int(f) in index]
    if len(common) < 2:
        return out
    est = np.asarray(est_world_from_cam)[[i for i, _ in common]]
    true = np.asarray(true_world_from_cam)[[j for _, j in common]]
    if tripod:
        rot = align_rotations(est, true)
        aligned = true.copy()
        aligned[:, :3, :3] = rot[None] @ est[:, :3, :3]
        rel = relative_rotation_error_deg(est, true)
        out["rotation_median_deg"], out["rotation_max_deg"] = rel["median_deg"], rel["max_deg"]
    else:
        a = ate(est, true)
        out["ate_pct"], out["ate_m"] = a["ate_pct"], a["rmse_m"]
        aligned = apply_similarity(a["true_from_est"], est)
    slide = ar_sliding(anchor_points_world, est_intr, aligned, true_intr, true)
    out["drift_px"], out["jitter_px"] = slide["drift_px"], slide["jitter_px"]
    return out
