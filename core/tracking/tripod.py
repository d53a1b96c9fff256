"""Rotation-only (tripod / nodal pan) solve: camera centres fixed at the origin, points as rays.

Used when the footage carries no usable parallax. Rotations start from homographies between
keyframes (H = K R K^-1) and are refined jointly with the focal length and k1 by a robust
sparse least-squares fit (scipy), points being unit directions placed at unit depth.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares, minimize_scalar
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from ..progress import check_cancel
from .bundle import CameraModel
from .observations import Observations


@dataclass
class TripodSolution:
    cam: CameraModel
    rotations: dict  # frame -> cam_from_world rotation
    track_ids: np.ndarray  # tracks with a direction
    directions: np.ndarray  # (N, 3) unit rays in the world frame
    mean_error_px: float


def _rays(cam: CameraModel, xy: np.ndarray) -> np.ndarray:
    und = cam.undistort(xy)
    d = np.column_stack([(und - [cam.cx, cam.cy]) / cam.f, np.ones(len(und))])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _angles(d: np.ndarray) -> np.ndarray:
    return np.column_stack([np.arctan2(d[:, 0], d[:, 2]), np.arcsin(np.clip(d[:, 1], -1, 1))])


def _dirs(ang: np.ndarray) -> np.ndarray:
    az, el = ang[:, 0], ang[:, 1]
    return np.column_stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


def _project(cam_f, k1, cx, cy, R, d):
    p = np.einsum("nij,nj->ni", R, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = p[:, :2] / p[:, 2:3]
    radial = 1.0 + k1 * (xn**2).sum(axis=1)
    uv = xn * radial[:, None] * cam_f + [cx, cy]
    return np.where(p[:, 2:3] > 1e-6, uv, uv + 1e3)


def rotation_between(cam: CameraModel, xy0: np.ndarray, xy1: np.ndarray) -> tuple[np.ndarray, float] | None:
    """cam1_from_cam0 rotation from a homography of two views; also its median residual in px."""
    if len(xy0) < 12:
        return None
    u0, u1 = cam.undistort(xy0), cam.undistort(xy1)
    H, mask = cv2.findHomography(u0, u1, cv2.USAC_MAGSAC, 1.5)
    if H is None:
        return None
    K = cam.K
    M = np.linalg.inv(K) @ H @ K
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = -R
    r0, r1 = _rays(cam, xy0), _rays(cam, xy1)
    pred = _project(cam.f, 0.0, cam.cx, cam.cy, np.broadcast_to(R, (len(r0), 3, 3)), r0)
    return R, float(np.median(np.linalg.norm(pred - u1, axis=1)))


def _fit(cam: CameraModel, frames: list[int], R0: dict, obs: Observations, rows: np.ndarray,
         refine_focal: bool, refine_k1: bool, fixed_first: bool = True, max_nfev: int = 30):
    """Joint robust fit of rotations, ray directions and intrinsics over the given rows."""
    frame_index = {f: i for i, f in enumerate(frames)}
    tracks, pt_of_row = np.unique(obs.track[rows], return_inverse=True)
    cam_of_row = np.array([frame_index[int(f)] for f in obs.frame[rows]], np.int64)
    # initial rays: average of each track's back-projected observations
    world_rays = np.einsum("nji,nj->ni", np.stack([R0[int(f)] for f in obs.frame[rows]]), _rays(cam, obs.xy[rows]))
    d0 = np.zeros((len(tracks), 3))
    np.add.at(d0, pt_of_row, world_rays)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    n_var_cams = len(frames) - (1 if fixed_first else 0)
    first_var = 1 if fixed_first else 0
    n_intr = int(refine_focal) + int(refine_k1)
    x0 = np.concatenate([
        np.concatenate([Rotation.from_matrix(R0[f]).as_rotvec() for f in frames[first_var:]]) if n_var_cams else [],
        _angles(d0).ravel(), [cam.f] if refine_focal else [], [cam.k1] if refine_k1 else []])
    xy = obs.xy[rows]
    fixed_R = R0[frames[0]]

    def unpack(x):
        rv = x[: 3 * n_var_cams].reshape(-1, 3)
        Rs = Rotation.from_rotvec(rv).as_matrix() if n_var_cams else np.zeros((0, 3, 3))
        if fixed_first:
            Rs = np.concatenate([fixed_R[None], Rs])
        ang = x[3 * n_var_cams: 3 * n_var_cams + 2 * len(tracks)].reshape(-1, 2)
        tail = x[3 * n_var_cams + 2 * len(tracks):]
        f = tail[0] if refine_focal else cam.f
        k1 = tail[-1] if refine_k1 else cam.k1
        return Rs, ang, f, k1

    def residuals(x):
        Rs, ang, f, k1 = unpack(x)
        return (_project(f, k1, cam.cx, cam.cy, Rs[cam_of_row], _dirs(ang)[pt_of_row]) - xy).ravel()

    sparsity = _sparsity(cam_of_row, pt_of_row, first_var, n_var_cams, len(x0), n_intr)
    sol = least_squares(residuals, x0, jac_sparsity=sparsity, loss="cauchy", f_scale=1.0,
                        x_scale="jac", method="trf", max_nfev=max_nfev, tr_solver="lsmr")
    Rs, ang, f, k1 = unpack(sol.x)
    err = np.linalg.norm(sol.fun.reshape(-1, 2), axis=1)
    new_cam = CameraModel(float(f), cam.cx, cam.cy, float(k1), cam.width, cam.height)
    return new_cam, {fr: Rs[i] for fr, i in frame_index.items()}, tracks, _dirs(ang), err, float(sol.cost)


def _fit_with_focal(cam: CameraModel, frames, R0, obs, rows, refine_k1: bool):
    """Focal by a bounded 1-D search around the prior, rotations/rays/k1 solved inside.

    Focal is strongly coupled with every rotation and ray, which makes a joint trust-region
    step crawl; with the focal fixed the inner problem converges in a few iterations.
    """
    state = {"R": R0}

    def cost(log_f):
        trial = CameraModel(float(np.exp(log_f)), cam.cx, cam.cy, cam.k1, cam.width, cam.height)
        out = _fit(trial, frames, state["R"], obs, rows, False, refine_k1, max_nfev=8)
        state["R"], state["best"] = out[1], out
        return out[-1]

    log_f0 = np.log(cam.f)
    res = minimize_scalar(cost, bounds=(log_f0 - 0.7, log_f0 + 0.7), method="bounded", options={"xatol": 2e-4})
    cost(res.x)
    return state["best"]


def solve_tripod(obs: Observations, cam: CameraModel, keyframes: list[int], refine_focal: bool,
                 refine_k1: bool, progress, should_cancel, max_error_px: float = 1.0) -> TripodSolution | None:
    """Rotation-only solve of every frame; None when a rotation model does not fit the tracks."""
    cv2.setRNGSeed(0)  # MAGSAC homographies seed the focal search: keep runs reproducible
    R0 = {keyframes[0]: np.eye(3)}
    for a, b in zip(keyframes[:-1], keyframes[1:]):
        check_cancel(should_cancel)
        ra, rb = obs.common(a, b)
        rel = rotation_between(cam, obs.xy[ra], obs.xy[rb])
        if rel is None:
            return None
        R0[b] = rel[0] @ R0[a]
    progress(0.3, "fitting rotations")
    rows = np.concatenate([obs.rows(k) for k in keyframes])
    rows = rows[_tracks_seen_twice(obs.track[rows])]
    if refine_focal:
        cam, R0, _, _, _, _ = _fit_with_focal(cam, keyframes, R0, obs, rows, refine_k1)
    cam, R_key, _, _, err, _ = _fit(cam, keyframes, R0, obs, rows, False, False)
    inl = err < 3 * max_error_px
    if inl.mean() < 0.7 or err[inl].mean() > max_error_px:
        return None
    check_cancel(should_cancel)
    progress(0.6, "solving every frame")
    # every other frame: rotation aligning its rays with the keyframe rays (Kabsch), no refit
    cam, R_all, tracks, dirs, err, _ = _fit(cam, keyframes, R_key, obs, rows[inl], False, False, max_nfev=10)
    dir_of_track = np.full((obs.n_tracks, 3), np.nan)
    dir_of_track[tracks] = dirs
    for f in obs.frames.tolist():
        if f in R_all:
            continue
        r = obs.rows(f)
        d = dir_of_track[obs.track[r]]
        ok = np.isfinite(d[:, 0])
        if ok.sum() < 12:
            continue
        R_all[f] = _kabsch(d[ok], _rays(cam, obs.xy[r[ok]]))
    # rays of the tracks no keyframe saw, averaged over the frames that did
    rows = np.concatenate([obs.rows(f) for f in R_all])
    rows = rows[~np.isfinite(dir_of_track[obs.track[rows], 0])]
    if len(rows):
        world = np.einsum("nji,nj->ni", np.stack([R_all[int(f)] for f in obs.frame[rows]]), _rays(cam, obs.xy[rows]))
        acc = np.zeros((obs.n_tracks, 3))
        np.add.at(acc, obs.track[rows], world)
        new = np.unique(obs.track[rows])
        dir_of_track[new] = acc[new] / np.linalg.norm(acc[new], axis=1, keepdims=True)
    tracks = np.flatnonzero(np.isfinite(dir_of_track[:, 0]))
    return TripodSolution(cam, R_all, tracks, dir_of_track[tracks], float(err.mean()))


def _kabsch(world: np.ndarray, cam_rays: np.ndarray) -> np.ndarray:
    """cam_from_world rotation best mapping world rays onto camera rays (least squares)."""
    U, _, Vt = np.linalg.svd(cam_rays.T @ world)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _tracks_seen_twice(track: np.ndarray) -> np.ndarray:
    _, inv, counts = np.unique(track, return_inverse=True, return_counts=True)
    return counts[inv] >= 2


def _sparsity(cam_of_row, pt_of_row, first_var, n_var_cams, n_params, n_intr):
    """Which parameters each residual (x and y of every row) depends on."""
    n = len(cam_of_row)
    res = np.arange(2 * n).reshape(n, 2)
    cols, rows = [], []
    var = np.flatnonzero(cam_of_row >= first_var)
    for j in range(3):
        cols.append(np.repeat(3 * (cam_of_row[var] - first_var) + j, 2))
        rows.append(res[var].ravel())
    for j in range(2):
        cols.append(np.repeat(3 * n_var_cams + 2 * pt_of_row + j, 2))
        rows.append(res.ravel())
    for j in range(n_intr):
        cols.append(np.full(2 * n, n_params - n_intr + j))
        rows.append(res.ravel())
    r, c = np.concatenate(rows), np.concatenate(cols)
    return coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(2 * n, n_params)).tocsr()
