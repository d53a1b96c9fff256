"""Rotation-only (tripod / nodal pan) solve: camera centres fixed at the origin, points as rays.

Used when the footage carries no usable parallax. Keyframe rotations start from homographies
(H = K R K^-1, chained between consecutive keyframes) and are refined jointly with the focal
length (and k1 when it clearly helps) by minimising the symmetric transfer error of the tracks
between keyframe pairs. That problem has only 3 parameters per keyframe plus the intrinsics (no
per-point unknowns), so a robust dense least-squares fit converges in a few iterations. Every
other frame then gets the rotation best aligning its rays with the keyframe rays (Kabsch).
Homographies are MAGSAC fits seeded with a fixed RNG state, so runs are reproducible.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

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


def rotation_between(cam: CameraModel, xy0: np.ndarray, xy1: np.ndarray) -> np.ndarray | None:
    """cam1_from_cam0 rotation nearest to the robust homography of two views (None if it fails)."""
    if len(xy0) < 12:
        return None
    H, _ = cv2.findHomography(cam.undistort(xy0), cam.undistort(xy1), cv2.USAC_MAGSAC, 1.5)
    if H is None:
        return None
    K = cam.K
    U, _, Vt = np.linalg.svd(np.linalg.inv(K) @ H @ K)
    R = U @ Vt
    return -R if np.linalg.det(R) < 0 else R


@dataclass
class _Pairs:
    """Observation pairs of one track in two keyframes: keyframe indices and pixels."""

    ka: np.ndarray
    kb: np.ndarray
    xa: np.ndarray
    xb: np.ndarray


def _track_pairs(obs: Observations, keyframes: list[int], max_pairs: int = 6000) -> _Pairs:
    """Each track's consecutive keyframe observations, plus its first with its last.

    At most max_pairs, an even stride over the tracks: with 3 unknowns per keyframe a few
    hundred pairs per keyframe fix the rotations, and the cost of each iteration is per pair.
    """
    rows = np.concatenate([obs.rows(k) for k in keyframes])
    index = {k: i for i, k in enumerate(keyframes)}
    kf = np.array([index[int(f)] for f in obs.frame[rows]], np.int64)
    order = np.lexsort((kf, obs.track[rows]))
    rows, kf, tr = rows[order], kf[order], obs.track[rows][order]
    same = tr[1:] == tr[:-1]
    a, b = np.flatnonzero(same), np.flatnonzero(same) + 1
    start = np.ones(len(tr), bool)
    start[1:] = ~same
    first = np.maximum.accumulate(np.where(start, np.arange(len(tr)), 0))
    end = np.ones(len(tr), bool)
    end[:-1] = ~same
    last = np.flatnonzero(end)
    long = last[last - first[last] >= 2]  # spans three or more keyframes
    a, b = np.concatenate([a, first[long]]), np.concatenate([b, long])
    if len(a) > max_pairs:
        keep = np.isin(tr[a], np.unique(tr)[:: int(np.ceil(len(a) / max_pairs))])
        a, b = a[keep], b[keep]
    return _Pairs(kf[a], kf[b], obs.xy[rows[a]], obs.xy[rows[b]])


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices of (N, 3) vectors."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], 1), np.stack([v[:, 2], z, -v[:, 0]], 1),
                     np.stack([-v[:, 1], v[:, 0], z], 1)], 1)


def _transfer(cam: CameraModel, R_a: np.ndarray, R_b: np.ndarray, xy_a: np.ndarray, jacobians: bool = False):
    """Pixels xy_a of cameras R_a as seen by cameras R_b (pure rotation, shared intrinsics).

    With jacobians, also d(pixels)/d(omega) for left perturbations exp([omega]x) R of R_a and R_b.
    """
    n = np.column_stack([(cam.undistort(xy_a) - [cam.cx, cam.cy]) / cam.f, np.ones(len(xy_a))])
    b_from_a = R_b @ np.transpose(R_a, (0, 2, 1))
    p = (b_from_a @ n[:, :, None])[:, :, 0]
    z = np.where(p[:, 2] > 1e-6, p[:, 2], np.nan)
    xn = p[:, :2] / z[:, None]
    r2 = (xn**2).sum(axis=1)
    uv = xn * (1.0 + cam.k1 * r2)[:, None] * cam.f + [cam.cx, cam.cy]
    uv = np.nan_to_num(uv, nan=1e4)
    if not jacobians:
        return uv
    # pixels <- normalised (radial distortion) <- p (perspective division)
    d_norm = cam.f * ((1.0 + cam.k1 * r2)[:, None, None] * np.eye(2) + 2.0 * cam.k1 * xn[:, :, None] * xn[:, None, :])
    zs = np.nan_to_num(z, nan=1.0)
    d_div = np.zeros((len(p), 2, 3))
    d_div[:, 0, 0] = d_div[:, 1, 1] = 1.0 / zs
    d_div[:, :, 2] = -xn / zs[:, None]
    d_p = d_norm @ d_div
    J_a = d_p @ b_from_a @ _skew(n)
    J_b = -d_p @ _skew(p)
    return uv, J_a, J_b


def _fit(cam: CameraModel, R0: np.ndarray, pairs: _Pairs, refine_focal: bool, refine_k1: bool,
         iterations: int = 15, loss_scale_px: float = 1.0):
    """Keyframe rotations (the first held) and intrinsics minimising the symmetric transfer error.

    Levenberg-Marquardt with Cauchy weights (IRLS) on the rotation manifold: analytic Jacobians
    for the rotations, central differences for log-focal and k1. Only 3 unknowns per keyframe,
    so the normal equations are tiny and a handful of iterations converge.
    """
    n = len(R0)
    n_intr = int(refine_focal) + int(refine_k1)
    ka, kb = pairs.ka, pairs.kb
    both_a = np.concatenate([ka, kb])  # forward then backward transfer
    both_b = np.concatenate([kb, ka])
    x_from = np.concatenate([pairs.xa, pairs.xb])
    x_to = np.concatenate([pairs.xb, pairs.xa])
    R = np.array(R0, float)

    def residuals(c, Rs, jac=False):
        out = _transfer(c, Rs[both_a], Rs[both_b], x_from, jac)
        return (out[0] - x_to, out[1], out[2]) if jac else out - x_to

    def with_intrinsics(c, step):
        i, f, k1 = 0, c.f, c.k1
        if refine_focal:
            f, i = f * np.exp(step[0]), 1
        if refine_k1:
            k1 = k1 + step[i]
        return replace(c, f=float(f), k1=float(k1))

    def robust_cost(r):
        return float(np.log1p((r**2).sum(axis=1) / loss_scale_px**2).sum())

    lam = 1e-3
    r, J_a, J_b = residuals(cam, R, True)
    cost = robust_cost(r)
    for _ in range(iterations):
        w = 1.0 / (1.0 + (r**2).sum(axis=1) / loss_scale_px**2)  # Cauchy IRLS weights per observation
        J_i = np.zeros((len(r), 2, n_intr))
        for j in range(n_intr):  # intrinsics by central differences
            h = np.zeros(n_intr)
            h[j] = 1e-5
            J_i[:, :, j] = (residuals(with_intrinsics(cam, h), R) - residuals(with_intrinsics(cam, -h), R)) / 2e-5
        H, g = _normal_equations(w, r, (both_a, both_b), (J_a, J_b), J_i, n)
        while True:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
            R_new = R.copy()
            R_new[1:] = [cv2.Rodrigues(omega)[0] @ Rk for omega, Rk in zip(step[: 3 * (n - 1)].reshape(-1, 3), R[1:])]
            cam_new = with_intrinsics(cam, step[3 * (n - 1):])
            r_new, Ja_new, Jb_new = residuals(cam_new, R_new, True)
            cost_new = robust_cost(r_new)
            if cost_new <= cost:
                break
            lam *= 10.0
            if lam > 1e6:
                break
        if cost_new > cost:
            break
        converged = cost - cost_new < 1e-7 * cost
        R, cam, r, J_a, J_b, cost = R_new, cam_new, r_new, Ja_new, Jb_new, cost_new
        lam = max(lam / 10.0, 1e-7)
        if converged:
            break
    err = np.linalg.norm(r, axis=1).reshape(2, -1).max(axis=0) / np.sqrt(2.0)  # per pair, per view
    return cam, R, err, cost


def _normal_equations(w, r, keys, jacobians, J_i, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted normal equations (H, g) of the transfer residuals r (N, 2) over the 3·(n − 1) rotation
    parameters (keyframe 0 held) and the intrinsics. keys/jacobians: each residual's two keyframes and
    its (N, 2, 3) Jacobians for them; J_i (N, 2, n_intr). Blocks are summed with bincount (np.add.at
    is ~10x slower)."""
    n_rot = 3 * (n - 1)
    size = n_rot + J_i.shape[2]
    views = [(k > 0, 3 * (k[:, None] - 1) + np.arange(3), Jk * w[:, None, None]) for k, Jk in zip(keys, jacobians)]
    H = np.zeros(size * size)
    g = np.zeros(size)
    for var, cols, Jw in views:
        Jt = Jw[var].transpose(0, 2, 1)  # batched matmul: ~4x faster than einsum on these shapes
        g += np.bincount(cols[var].ravel(), (Jt @ r[var][:, :, None]).ravel(), size)
        for (var_b, cols_b, _), Jb in zip(views, jacobians):
            both = var & var_b
            block = Jw[both].transpose(0, 2, 1) @ Jb[both]
            H += np.bincount((cols[both][:, :, None] * size + cols_b[both][:, None, :]).ravel(), block.ravel(),
                             size * size)
        if J_i.shape[2]:
            block = Jt @ J_i[var]
            H += np.bincount((cols[var][:, :, None] * size + n_rot + np.arange(J_i.shape[2])).ravel(),
                             block.ravel(), size * size)
    H = H.reshape(size, size)
    if J_i.shape[2]:
        H[n_rot:, :n_rot] = H[:n_rot, n_rot:].T
        H[n_rot:, n_rot:] = np.einsum("n,nri,nrj->ij", w, J_i, J_i)
        g[n_rot:] = np.einsum("n,nrj,nr->j", w, J_i, r)
    return H, g


def solve_tripod(obs: Observations, cam: CameraModel, keyframes: list[int], refine_focal: bool,
                 refine_k1: bool, progress, should_cancel, max_error_px: float = 1.0,
                 k1_gain: float = 0.1) -> TripodSolution | None:
    """Rotation-only solve of every frame; None when a rotation model does not fit the tracks."""
    cv2.setRNGSeed(0)
    R0 = [np.eye(3)]
    for a, b in zip(keyframes[:-1], keyframes[1:]):
        check_cancel(should_cancel)
        ra, rb = obs.common(a, b)
        rel = rotation_between(cam, obs.xy[ra], obs.xy[rb])
        if rel is None:
            return None
        R0.append(rel @ R0[-1])
    progress(0.3, "fitting rotations")
    pairs = _track_pairs(obs, keyframes)
    cam, R_key, err, cost = _fit(cam, np.array(R0), pairs, refine_focal, False)
    if refine_k1 and refine_focal:
        cam_k, R_k, err_k, cost_k = _fit(cam, R_key, pairs, True, True)
        if cost_k < (1.0 - k1_gain) * cost:
            cam, R_key, err = cam_k, R_k, err_k
    inl = err < 3 * max_error_px
    if inl.mean() < 0.7 or err[inl].mean() > max_error_px:
        return None
    check_cancel(should_cancel)
    progress(0.6, "solving every frame")
    rotations = {k: R_key[i] for i, k in enumerate(keyframes)}
    dirs = _mean_rays(obs, cam, rotations)
    for f in obs.frames.tolist():  # every other frame: Kabsch against the keyframe rays
        if f in rotations:
            continue
        r = obs.rows(f)
        d = dirs[obs.track[r]]
        ok = np.isfinite(d[:, 0])
        if ok.sum() >= 12:
            rotations[f] = _kabsch(d[ok], _rays(cam, obs.xy[r[ok]]))
    known = np.isfinite(dirs[:, 0])
    extra = _mean_rays(obs, cam, rotations)  # rays of tracks no keyframe saw, from every solved frame
    dirs[~known] = extra[~known]
    tracks = np.flatnonzero(np.isfinite(dirs[:, 0]))
    return TripodSolution(cam, rotations, tracks, dirs[tracks], float(err[inl].mean()))


def _mean_rays(obs: Observations, cam: CameraModel, rotations: dict) -> np.ndarray:
    """(n_tracks, 3) world ray of each track averaged over the given frames (NaN if unseen)."""
    rows = np.concatenate([obs.rows(f) for f in rotations])
    R = np.stack([rotations[int(f)] for f in obs.frame[rows]])
    world = np.einsum("nji,nj->ni", R, _rays(cam, obs.xy[rows]))
    acc = np.column_stack([np.bincount(obs.track[rows], world[:, i], obs.n_tracks) for i in range(3)])
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(norm > 0, acc / norm, np.nan)


def _kabsch(world: np.ndarray, cam_rays: np.ndarray) -> np.ndarray:
    """cam_from_world rotation best mapping world rays onto camera rays (least squares)."""
    U, _, Vt = np.linalg.svd(cam_rays.T @ world)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
