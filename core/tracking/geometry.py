"""Two-view and multi-view geometry on pinhole pixels: essential matrix, PnP, triangulation.

Poses are cam_from_world (R, t). Pixels passed here are already undistorted.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class TwoView:
    R: np.ndarray  # cam1_from_cam0 rotation
    t: np.ndarray  # unit translation
    inliers: np.ndarray  # bool mask over the input correspondences
    median_angle_deg: float  # triangulation angle of the inliers
    homography_ratio: float  # share of essential inliers a homography also explains


def two_view(xy0: np.ndarray, xy1: np.ndarray, K: np.ndarray, threshold_px: float = 1.0) -> TwoView | None:
    """Relative pose from a robust essential matrix (MAGSAC), or None when degenerate."""
    if len(xy0) < 15:
        return None
    E, mask = cv2.findEssentialMat(xy0, xy1, K, method=cv2.USAC_MAGSAC, prob=0.9999, threshold=threshold_px)
    if E is None or E.shape != (3, 3) or mask is None:
        return None
    inl = np.flatnonzero(mask.ravel())
    if len(inl) < 15:
        return None
    # the cheirality vote needs a couple of hundred points, not all of them
    vote = inl[:: max(1, len(inl) // 200)]
    n, R, t, _ = cv2.recoverPose(E, xy0[vote], xy1[vote], K)
    if n < min(15, len(vote)):
        return None
    t = t.ravel() / np.linalg.norm(t)
    X = triangulate(K, np.eye(3), np.zeros(3), R, t, xy0[inl], xy1[inl])
    depth0, depth1 = X[:, 2], (X @ R.T + t)[:, 2]
    # in front of both cameras and nearer than 50 baselines (recoverPose's own test)
    front = np.isfinite(depth0) & (depth0 > 0) & (depth1 > 0) & (depth0 < 50.0)
    if front.sum() < 15:
        return None
    good = np.zeros(len(xy0), bool)
    good[inl[front]] = True
    X = X[front]
    angles = triangulation_angle_deg(np.zeros(3), -R.T @ t, X)
    # share of the pose inliers a homography explains (a pure rotation with a wrong focal still
    # fits an essential matrix with apparent parallax, but always fits a homography); measured
    # on explicit transfer errors, MAGSAC's own mask being stricter than its threshold
    H, _ = cv2.findHomography(xy0[good], xy1[good], cv2.USAC_MAGSAC, 2.0 * threshold_px)
    h_ratio = 0.0
    if H is not None:
        moved = cv2.perspectiveTransform(xy0[good].reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
        h_ratio = float((np.linalg.norm(moved - xy1[good], axis=1) < 2.0 * threshold_px).mean())
    return TwoView(R, t, good, float(np.median(angles)), h_ratio)


def triangulate(K, R0, t0, R1, t1, xy0, xy1) -> np.ndarray:
    """Linear (DLT) triangulation of correspondences between two cameras."""
    P0 = K @ np.hstack([R0, np.asarray(t0).reshape(3, 1)])
    P1 = K @ np.hstack([R1, np.asarray(t1).reshape(3, 1)])
    Xh = cv2.triangulatePoints(P0, P1, np.asarray(xy0, np.float64).T, np.asarray(xy1, np.float64).T)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (Xh[:3] / Xh[3]).T


def triangulate_pairs(K, R0, t0, R1, t1, xy0, xy1) -> np.ndarray:
    """DLT triangulation with a different camera pair per point: R* (N, 3, 3), t* (N, 3)."""
    P0 = K @ np.concatenate([R0, t0[:, :, None]], axis=2)
    P1 = K @ np.concatenate([R1, t1[:, :, None]], axis=2)
    A = np.stack([
        xy0[:, 0, None] * P0[:, 2] - P0[:, 0], xy0[:, 1, None] * P0[:, 2] - P0[:, 1],
        xy1[:, 0, None] * P1[:, 2] - P1[:, 0], xy1[:, 1, None] * P1[:, 2] - P1[:, 1],
    ], axis=1)
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    Xh = np.linalg.svd(A)[2][:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:]


def triangulation_angle_deg(c0: np.ndarray, c1: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Angle at each point between the rays to camera centres c0 and c1 (each (3,) or (N, 3))."""
    a = np.asarray(c0) - X
    b = np.asarray(c1) - X
    cos = (a * b).sum(axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def project_pinhole(K, R, t, X) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and depths of X (N, 3) in one camera."""
    cam = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[:, :2] / cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, cam[:, 2]


def pnp(X: np.ndarray, xy: np.ndarray, K: np.ndarray, threshold_px: float = 2.0,
        min_inliers: int = 12, seed: tuple[np.ndarray, np.ndarray] | None = None,
        min_seed_inlier_ratio: float = 0.8) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Camera pose from 2D-3D matches: USAC MAGSAC PnP, then Levenberg-Marquardt on the inliers.

    With a seed pose (a neighbouring frame's), the seed's inliers are refined directly and RANSAC
    only runs when they are too few: between video frames the seed is close, which saves the
    sampling on almost every frame.
    """
    if len(X) < min_inliers:
        return None
    if seed is not None:
        seeded = _refine_seed(X, xy, K, seed, threshold_px)
        if seeded is not None and seeded[2].sum() >= max(min_inliers, min_seed_inlier_ratio * len(X)):
            return seeded
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        np.ascontiguousarray(X, np.float64), np.ascontiguousarray(xy, np.float64), K, None,
        reprojectionError=threshold_px, confidence=0.9999, iterationsCount=2000, flags=cv2.USAC_MAGSAC)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    R, t = refine_pose(X[inl.ravel()], xy[inl.ravel()], K, cv2.Rodrigues(rvec)[0], tvec.ravel())
    uv, z = project_pinhole(K, R, t, X)
    err = np.linalg.norm(uv - xy, axis=1)
    inliers = (z > 0) & (err < threshold_px)
    if inliers.sum() < min_inliers:
        return None
    return R, t, inliers


def _refine_seed(X, xy, K, seed, threshold_px):
    """Two rounds of LM from the seed on its inliers (a loose gate first, then the threshold)."""
    R, t = seed
    for gate in (4.0 * threshold_px, threshold_px):
        uv, z = project_pinhole(K, R, t, X)
        inl = (z > 0) & (np.linalg.norm(uv - xy, axis=1) < gate)
        if inl.sum() < 6:
            return None
        R, t = refine_pose(X[inl], xy[inl], K, R, t)
    uv, z = project_pinhole(K, R, t, X)
    return R, t, (z > 0) & (np.linalg.norm(uv - xy, axis=1) < threshold_px)


def refine_pose(X, xy, K, R, t) -> tuple[np.ndarray, np.ndarray]:
    """Motion-only least squares (map fixed) from an initial pose."""
    rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(X, np.float64), np.ascontiguousarray(xy, np.float64),
                                      K, None, cv2.Rodrigues(R)[0], np.array(t, np.float64).reshape(3, 1))  # a copy: refined in place
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def refine_points(K, R, t, X, obs_cam, obs_pt, xy, iterations: int = 3, loss_scale_px: float = 1.0,
                  chunk_rows: int = 65536) -> np.ndarray:
    """Structure-only least squares (poses fixed): every point is independent, so Gauss-Newton runs
    on all of them at once with a 3x3 system per point; Cauchy weights as in the bundle adjustment.

    R (C, 3, 3), t (C, 3) cam_from_world; obs_cam/obs_pt index them and X (P, 3); xy (N, 2) pixels.
    Points whose system is singular or that go behind a camera keep their input position.
    The points are worked in runs of about chunk_rows observations: a row's Jacobians take ~400 bytes,
    which over a whole clip's observations would make the peak memory grow with its length.
    """
    X = np.array(X, np.float64)
    obs_pt = np.asarray(obs_pt)
    if len(obs_pt) <= chunk_rows:
        return _refine_points(K, R, t, X, obs_cam, obs_pt, xy, iterations, loss_scale_px)
    order = np.argsort(obs_pt, kind="stable")
    ends = np.cumsum(np.bincount(obs_pt, minlength=len(X)))  # rows of points 0..p end at ends[p]
    for lo, hi in point_runs(ends, chunk_rows):
        rows = order[(ends[lo - 1] if lo else 0):ends[hi - 1]]
        if len(rows):
            X[lo:hi] = _refine_points(K, R, t, X[lo:hi], obs_cam[rows], obs_pt[rows] - lo, xy[rows],
                                      iterations, loss_scale_px)
    return X


def point_runs(ends: np.ndarray, rows_per_run: int) -> list[tuple[int, int]]:
    """(lo, hi) ranges of consecutive point ids with about rows_per_run observations each, no point split;
    ends[p] is where point p's rows end when sorted by point (the cumulative count)."""
    cuts = np.searchsorted(ends, np.arange(rows_per_run, ends[-1] if len(ends) else 0, rows_per_run), side="right")
    bounds = np.unique(np.concatenate([[0], cuts, [len(ends)]]))
    return [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:])]


def _refine_points(K, R, t, X, obs_cam, obs_pt, xy, iterations: int, loss_scale_px: float) -> np.ndarray:
    f = np.array([K[0, 0], K[1, 1]])
    c = np.array([K[0, 2], K[1, 2]])
    n_pts = len(X)
    for _ in range(iterations):
        Rn = R[obs_cam]
        cam = np.einsum("nij,nj->ni", Rn, X[obs_pt]) + t[obs_cam]
        z = cam[:, 2]
        if not (z > 1e-9).all():
            behind = np.unique(obs_pt[~(z > 1e-9)])
            keep = ~np.isin(obs_pt, behind)
            Rn, cam, z, oc, op, oxy = Rn[keep], cam[keep], z[keep], obs_cam[keep], obs_pt[keep], xy[keep]
        else:
            oc, op, oxy = obs_cam, obs_pt, xy
        r = cam[:, :2] / z[:, None] * f + c - oxy  # (N, 2)
        # d(uv)/d(cam) = f/z [[1, 0, -x/z], [0, 1, -y/z]]; d(cam)/dX = R
        dproj = np.zeros((len(z), 2, 3))
        dproj[:, 0, 0] = f[0] / z
        dproj[:, 1, 1] = f[1] / z
        dproj[:, :, 2] = -cam[:, :2] * f / (z * z)[:, None]
        J = np.einsum("nij,njk->nik", dproj, Rn)
        w = 1.0 / (1.0 + (r**2).sum(axis=1) / loss_scale_px**2)  # Cauchy IRLS weight
        JtJ = (np.einsum("nji,njk->nik", J, J) * w[:, None, None]).reshape(-1, 9)
        Jtr = np.einsum("nji,nj->ni", J, r) * w[:, None]
        H = np.stack([np.bincount(op, JtJ[:, k], n_pts) for k in range(9)], axis=1).reshape(-1, 3, 3)
        g = np.stack([np.bincount(op, Jtr[:, k], n_pts) for k in range(3)], axis=1)
        ok = np.linalg.det(H) > 1e-12 * np.maximum(np.einsum("nii->n", H), 1e-300) ** 3
        step = np.zeros_like(X)
        step[ok] = np.linalg.solve(H[ok], -g[ok][:, :, None])[:, :, 0]
        X = X + step
    return X
