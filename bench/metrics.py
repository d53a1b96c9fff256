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


def pinned_points(points_world: np.ndarray, true_intr: Intrinsics, true_world_from_cam: np.ndarray,
                  est_intr: Intrinsics, est_world_from_cam: np.ndarray) -> np.ndarray:
    """Where the estimate puts each true surface point: its true image track triangulated with the estimated
    cameras (least squares on reprojection error), in the estimate's own world.

    This is the point an artist pins a virtual object to (the surface as the solve reconstructs it), and it
    needs no alignment between the two worlds. A Sim(3) fitted to camera centres instead leaves the rotation
    about a near-straight camera path loosely tied: on shake_960, whose centres lie near a line, it turned the
    estimate by 0.8 deg, which showed as 1.4 px of sliding that no viewer of the solve sees.
    Points seen in fewer than two frames (or not in front of the cameras) come back as NaN."""
    from scipy.optimize import least_squares

    true_cams = [invert_rigid(m) for m in true_world_from_cam]
    est_cams = [invert_rigid(m) for m in est_world_from_cam]
    out = np.full((len(points_world), 3), np.nan)
    for p, point in enumerate(np.asarray(points_world, float)):
        uv = np.array([project(true_intr, c, point[None])[0] for c in true_cams])
        seen = np.flatnonzero(_inside(uv, true_intr))
        if len(seen) < 2:
            continue
        guess = _triangulate_linear(est_intr, [est_cams[i] for i in seen], uv[seen])
        # a badly wrong solve can put the point behind some of its cameras: those frames cannot pin it
        seen = [i for i in seen if np.isfinite(project(est_intr, est_cams[i], guess[None])).all()]
        if len(seen) < 2:
            continue

        def residuals(x):
            r = np.concatenate([project(est_intr, est_cams[i], x[None])[0] - uv[i] for i in seen])
            return np.nan_to_num(r, nan=1e4)  # a step behind a camera costs, it does not stop the solve

        fit = least_squares(residuals, guess, method="lm")
        if np.all(np.abs(fit.fun) < 1e4):
            out[p] = fit.x
    return out


def _inside(uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    return np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= intr.width - 1) & \
        (uv[:, 1] >= 0) & (uv[:, 1] <= intr.height - 1)


def _triangulate_linear(intr: Intrinsics, cams_from_world: list, uv: np.ndarray) -> np.ndarray:
    """DLT on undistorted pixels: the start for the least-squares triangulation."""
    import cv2

    und = cv2.undistortPoints(uv.reshape(-1, 1, 2), intr.K, intr.opencv_dist(), P=intr.K).reshape(-1, 2)
    rows = []
    for cam, (u, v) in zip(cams_from_world, und):
        P = intr.K @ cam[:3]
        rows += [u * P[2] - P[0], v * P[2] - P[1]]
    h = np.linalg.svd(np.array(rows))[2][-1]
    return h[:3] / h[3]


def ar_sliding(est_points: np.ndarray, est_intr: Intrinsics, est_world_from_cam: np.ndarray,
               true_points: np.ndarray, true_intr: Intrinsics, true_world_from_cam: np.ndarray) -> dict:
    """How much a virtual object pinned to real surface points slides against the real image.

    Projects each pinned point with the estimated cameras (`est_points`, in the estimate's world) and the
    true one with the true cameras; the per-frame pixel error vector of each point gives drift = RMS spread
    about its own mean over the clip (a constant offset is invisible to the viewer) and jitter = RMS of its
    frame-to-frame change. Points outside the true image, behind a camera or not pinned (NaN) are left out.
    """
    errs = []
    for est, true in zip(est_world_from_cam, true_world_from_cam):
        uv_est = project(est_intr, invert_rigid(est), est_points)
        uv_true = project(true_intr, invert_rigid(true), true_points)
        e = uv_est - uv_true
        e[~_inside(uv_true, true_intr)] = np.nan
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

    Full clips: Sim(3)-align the estimated camera centres to the truth (ATE); the AR sliding metric pins each
    anchor where the estimate reconstructs it (`pinned_points`), with no alignment. Tripod clips (the true
    centre never moves, so nothing can be triangulated): align only the rotations, put the estimated cameras
    at the true centres and pin the true points; report rotation error instead of ATE.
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
        rel = relative_rotation_error_deg(est, true)
        out["rotation_median_deg"], out["rotation_max_deg"] = rel["median_deg"], rel["max_deg"]
        at_true_centres = true.copy()
        at_true_centres[:, :3, :3] = align_rotations(est, true)[None] @ est[:, :3, :3]
        est, pinned = at_true_centres, anchor_points_world
    else:
        a = ate(est, true)
        out["ate_pct"], out["ate_m"] = a["ate_pct"], a["rmse_m"]
        pinned = pinned_points(anchor_points_world, true_intr, true, est_intr, est)
    slide = ar_sliding(pinned, est_intr, est, anchor_points_world, true_intr, true)
    out["drift_px"], out["jitter_px"] = slide["drift_px"], slide["jitter_px"]
    return out


def _true_cameras(gt: dict) -> tuple[Intrinsics, np.ndarray]:
    """The clip's true intrinsics and OpenCV world_from_cam per frame (row f - 1 for 1-based frame f)."""
    from core.camera import opencv_from_blender_cam

    return (Intrinsics.from_dict(gt["intrinsics"]),
            opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]])))


def true_track_points(rec, gt: dict) -> np.ndarray:
    """(N, 3) metric position of each of the reconstruction's tracks: its 2D observations triangulated (DLT) with
    the TRUE cameras (NaN where they do not determine it)."""
    intr, true_cv = _true_cameras(gt)
    proj = np.einsum("ij,fjk->fik", intr.K, invert_rigid(true_cv)[:, :3, :])
    obs = rec.observations
    pid, frame = obs[:, 0].astype(int), obs[:, 1].astype(int)
    p = proj[frame - 1]
    rows = np.concatenate([obs[:, 2:3] * p[:, 2] - p[:, 0], obs[:, 3:4] * p[:, 2] - p[:, 1]])
    a = np.zeros((len(rec.points_xyz), 4, 4))
    np.add.at(a, np.concatenate([pid, pid]), np.einsum("ni,nj->nij", rows, rows))
    h = np.linalg.eigh(a)[1][:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[:, :3] / h[:, 3:]


def reprojection_px(rec, intr: Intrinsics, world_from_cv_cam: np.ndarray, points: np.ndarray) -> float:
    """Mean reprojection error (px) of the reconstruction's observations under the given cameras (row f - 1 for
    1-based frame f) and points (one per track)."""
    obs = rec.observations
    pid, frame = obs[:, 0].astype(int), obs[:, 1].astype(int)
    cam_from_world = invert_rigid(world_from_cv_cam)
    err = np.full(len(obs), np.nan)
    for f in np.unique(frame):
        rows = np.flatnonzero(frame == f)
        err[rows] = np.linalg.norm(project(intr, cam_from_world[f - 1], points[pid[rows]]) - obs[rows, 2:4], axis=1)
    return float(np.nanmean(err))


def track_reprojection_px(rec, gt: dict, true_points: np.ndarray | None = None) -> tuple[float, float]:
    """(solve, truth): the mean reprojection error of a solve's own tracks under the solve, and under the TRUE
    cameras with each track triangulated by them (`true_track_points`). A truth no better than the solve means the
    tracks do not prefer the true scene to the solve: what still separates the two is beyond what they measure."""
    intr, true_cv = _true_cameras(gt)
    ours = np.repeat(np.eye(4)[None], len(true_cv), axis=0)
    ours[rec.frames - 1] = rec.world_from_cv_cam
    if true_points is None:
        true_points = true_track_points(rec, gt)
    return (reprojection_px(rec, rec.intrinsics, ours, rec.points_xyz),
            reprojection_px(rec, intr, true_cv, true_points))
