"""Pose search of one gallery model against one cluster resting on a support plane.

The AR prior does most of the work: an object lying on a plane rests in one of its few stable poses, so the
unknowns are the yaw about the plane normal, the position on the plane and (when the scene's scale is not
known) one scale factor. Each stable pose × yaw × scale start is scored in one batched nearest-neighbour query;
the best starts are refined by a robust point-to-plane ICP restricted to those 3 (or 4) parameters.

Inside this module the pose is p_plane = s·Rz(yaw)·q_rest + (tx, ty, 0), with q_rest = rest_from_mesh · q_mesh
and s in scene units per metre. Distances are measured in the mesh frame, so they are metres at any scene scale.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .fitting_cluster import euclidean_clusters
from .gallery import GalleryModel
from .gallery_symmetry import fold_about


@dataclass
class PlaneFit:
    stable_index: int
    yaw: float
    t_xy: np.ndarray
    scale: float  # scene units per metre
    score: float
    inlier_ratio: float
    residual_m: float
    coverage: float  # of the exposed model surface the cameras saw, the fraction with inliers nearby
    concentration: float  # point density within τ/2 of the surface over the density τ/2–2τ from it
    above_ratio: float  # fraction of the cluster standing clearly above the model's top (a taller real object)
    outside_ratio: float  # fraction of the cluster outside the model in groups, beyond its stray points
    dist_m: np.ndarray  # per cluster point, distance to the model surface (metres at the reference scale)
    dist_units: np.ndarray  # the same distances in scene units (comparable across scale hypotheses)
    plane_from_object: np.ndarray  # 4×4 (with scale)
    noise_tau_m: float  # acceptance tolerance τ scaled to the cloud's measured noise (coverage, concentration)


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def plane_from_object(rest_from_mesh: np.ndarray, yaw: float, t_xy: np.ndarray, scale: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = scale * _rz(yaw)
    m[:2, 3] = t_xy
    return m @ rest_from_mesh


def truncated_score(dist_m: np.ndarray, tau_m: float) -> float:
    """Mean of max(0, 1 − (d/τ)²): 1 for points on the surface, 0 beyond τ."""
    return float(np.mean(np.clip(1.0 - (dist_m / tau_m) ** 2, 0.0, None)))


def noise_tolerance(dist_m: np.ndarray, tau_m: float, k_sigma: float = 2.4, max_factor: float = 2.0) -> float:
    """τ for the acceptance tests, from the spread of the points near the fitted surface.

    The nominal τ assumes SfM-grade noise (σ ≈ τ / 2.4); denser, noisier clouds (dense matching at ~1 px) spread
    their surface points wider, and fixed shells would call the right model's points 'not concentrated'. The
    robust σ (1.4826 × median |d| of the points within 2τ) widens τ up to `max_factor` × nominal, never
    below it, so a wrong model cannot buy an arbitrarily loose tolerance with its larger residuals.
    """
    near = dist_m[dist_m < 2.0 * tau_m]
    if len(near) < 5:
        return tau_m
    sigma = 1.4826 * float(np.median(near))
    return float(np.clip(k_sigma * sigma, tau_m, max_factor * tau_m))


def surface_noise_sigma(dist_m: np.ndarray, window_m: float, iterations: int = 30) -> float:
    """The spread σ of the points on a fitted surface, not counting stray points: a half-normal (the surface's
    points, |d| with spread σ) plus a uniform (strays, evenly spread over distances) fitted by EM to the distances
    within `window_m`. The median-based `noise_tolerance` reads the strays near the surface as noise: on the
    simulated thin clouds (σ = 2.5 mm, 30–60 % strays in each object's box) it measured σ ≈ 3.3 mm (median over
    the fits), this 2.9 mm."""
    d = np.asarray(dist_m, dtype=np.float64)
    d = d[d < window_m]
    if len(d) < 10:
        return float("nan")
    sigma, share = window_m / 4.0, 0.5
    for _ in range(iterations):
        surface = share * np.sqrt(2.0 / np.pi) / sigma * np.exp(-0.5 * (d / sigma) ** 2)
        resp = surface / (surface + (1.0 - share) / window_m)
        share = float(np.clip(resp.mean(), 1e-3, 1.0 - 1e-3))
        sigma = float(np.sqrt(np.sum(resp * d ** 2) / max(resp.sum(), 1e-12)))
        sigma = max(sigma, 1e-3 * window_m)
    return sigma


def seen_by_cameras(samples_plane: np.ndarray, normals_plane: np.ndarray, cams_plane: list,
                    max_view_angle_deg: float = 70.0) -> np.ndarray:
    """Per surface sample (plane frame, unit outward normals): does a camera face it and hold it in view?

    Facing means within `max_view_angle_deg` of the normal: surfaces seen at grazing angles cover a pixel or
    less in every frame and carry almost no triangulated points.
    """
    seen = np.zeros(len(samples_plane), dtype=bool)
    min_cos = np.cos(np.radians(max_view_angle_deg))
    for cam_from_plane, intr in cams_plane:
        centre = -cam_from_plane[:3, :3].T @ cam_from_plane[:3, 3]
        sight = centre - samples_plane
        facing = np.einsum("ij,ij->i", normals_plane, sight) > min_cos * np.linalg.norm(sight, axis=1)
        x = samples_plane @ cam_from_plane[:3, :3].T + cam_from_plane[:3, 3]
        z = np.maximum(x[:, 2], 1e-12)
        u = intr.fx * x[:, 0] / z + intr.cx
        v = intr.fy * x[:, 1] / z + intr.cy
        seen |= facing & (x[:, 2] > 0) & (u >= -0.5) & (u <= intr.width - 0.5) & (v >= -0.5) & (v <= intr.height - 0.5)
    return seen


def surface_coverage(model: GalleryModel, rest_from_mesh: np.ndarray, inliers_mesh: np.ndarray,
                     p_from_o: np.ndarray | None = None, cams_plane: list | None = None, clearance_m: float = 0.01,
                     n_samples: int = 1500, min_radius_m: float = 0.008) -> float:
    """Fraction of the model's exposed surface the cameras saw (all but what touches the plane) with an inlier nearby.

    With `cams_plane` ((cam_from_plane 4×4, Intrinsics) per camera, plane frame) and the pose `p_from_o`, only the
    samples some camera faces and frames count: sides no camera saw cannot carry points. The search radius adapts
    to how densely the inliers could cover that surface, so sparse clouds are not penalised (up to 4.5 cm: a
    cereal box seen by 30 tracks), and never drops below `min_radius_m` (pass the noise tolerance: points scattered
    by σ leave gaps of about σ on the surface); a wrong model explains only the patches where its surface happens
    to cross the real one.
    """
    if len(inliers_mesh) < 3:
        return 0.0
    step = max(1, len(model.points) // n_samples)
    pts = model.points[::step]
    height = pts @ rest_from_mesh[2, :3] + rest_from_mesh[2, 3]
    exposed = height > clearance_m
    if cams_plane and p_from_o is not None:
        normals = model.normals[::step]
        normals = normals * np.sign(np.einsum("ij,ij->i", normals, pts - model.center) + 1e-12)[:, None]  # outward
        lin = p_from_o[:3, :3]
        normals_plane = normals @ lin.T
        normals_plane /= np.maximum(np.linalg.norm(normals_plane, axis=1), 1e-12)[:, None]
        exposed &= seen_by_cameras(pts @ lin.T + p_from_o[:3, 3], normals_plane, cams_plane)
    if exposed.sum() < 10:
        return 0.0
    area = model.area_m2 * exposed.sum() / len(pts)
    radius = float(np.clip(np.sqrt(area / len(inliers_mesh)), min_radius_m, max(0.045, min_radius_m)))
    d, _ = cKDTree(inliers_mesh).query(pts[exposed], distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


def to_mesh_frames(rests: np.ndarray, yaw: np.ndarray, t_xy: np.ndarray, scale: np.ndarray,
                   points_plane: np.ndarray) -> np.ndarray:
    """The inverse of `plane_from_object` applied to plane-frame points under many poses at once: (S, N, 3) for S
    poses (rest 4×4, yaw, t_xy, scale) of N points. Built one pose at a time, the matrices took a fifth of a
    free-scale fit."""
    rel = points_plane[None, :, :].repeat(len(yaw), axis=0)
    rel[:, :, :2] -= t_xy[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x, y = rel[:, :, 0].copy(), rel[:, :, 1]
    rel[:, :, 0] = c * x + s * y  # Rz(yaw)ᵀ (p − t)
    rel[:, :, 1] = c * y - s * x
    rel /= scale[:, None, None]
    rel -= rests[:, None, :3, 3]
    return np.matmul(rel, rests[:, :3, :3])  # R_restᵀ (q − t_rest), as rows


def icp_on_plane(model: GalleryModel, data: np.ndarray, rest: np.ndarray, yaw: float, t_xy: np.ndarray, scale: float,
                 free_scale: bool, tau_m: float, iterations: int) -> tuple[float, np.ndarray, float]:
    """`icp_on_plane_batch` of one start."""
    yaws, ts, scales = icp_on_plane_batch(model, data, rest[None], np.array([yaw], dtype=np.float64),
                                          np.asarray(t_xy, dtype=np.float64)[None], np.array([scale], dtype=np.float64),
                                          free_scale, tau_m, iterations)
    return float(yaws[0]), ts[0], float(scales[0])


def icp_on_plane_batch(model: GalleryModel, data: np.ndarray, rests: np.ndarray, yaw: np.ndarray, t_xy: np.ndarray,
                       scale: np.ndarray, free_scale: bool, tau_m: float,
                       iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust point-to-plane Gauss–Newton over (yaw, tx, ty[, log scale]) with shrinking Tukey weights, for B
    starts at once (rests (B, 4, 4), yaw (B,), t_xy (B, 2), scale (B,)): one nearest-point query per iteration
    for all of them, as the per-start loop spent half its time in small numpy calls.

    Weights use distances at the starting scale, so a growing model does not loosen its own tolerance.
    """
    yaw, t_xy, scale = yaw.astype(np.float64), t_xy.astype(np.float64), scale.astype(np.float64)
    ref_scale = scale.copy()
    r_rest, t_rest = rests[:, :3, :3], rests[:, :3, 3]
    n_model = len(model.coarse_points)
    active = np.ones(len(yaw), dtype=bool)
    n_params = 4 if free_scale else 3
    for it in range(iterations):
        a_idx = np.flatnonzero(active)
        if not len(a_idx):
            break
        mesh = to_mesh_frames(rests[a_idx], yaw[a_idx], t_xy[a_idx], scale[a_idx], data)
        dist, idx = model.coarse_tree.query(mesh.reshape(-1, 3), distance_upper_bound=8.0 * tau_m)
        dist = dist.reshape(len(a_idx), -1) * (scale[a_idx] / ref_scale[a_idx])[:, None]
        idx = np.minimum(idx.reshape(len(a_idx), -1), n_model - 1)  # misses get weight 0 below
        cutoff = tau_m * (5.0 - 3.0 * it / max(iterations - 1, 1))  # 5τ → 2τ
        w = np.where(np.isfinite(dist) & (dist < cutoff), (1.0 - (np.minimum(dist, cutoff) / cutoff) ** 2) ** 2, 0.0)
        enough = w.sum(axis=1) >= 4
        active[a_idx[~enough]] = False
        a_idx, w, idx = a_idx[enough], w[enough], idx[enough]
        if not len(a_idx):
            break
        c, s = np.cos(yaw[a_idx]), np.sin(yaw[a_idx])
        rz = np.zeros((len(a_idx), 3, 3))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
        rot = np.matmul(rz, r_rest[a_idx])  # mesh → plane, without the scale
        q = model.coarse_points[idx]  # (A, N, 3), mesh frame
        n = np.matmul(model.coarse_normals[idx], rot.transpose(0, 2, 1))
        rel = scale[a_idx, None, None] * (np.matmul(q, rot.transpose(0, 2, 1))
                                          + np.matmul(rz, t_rest[a_idx, :, None]).transpose(0, 2, 1))  # p − t
        p = rel.copy()
        p[:, :, :2] += t_xy[a_idx, None, :]
        e = np.einsum("anj,anj->an", n, p - data[None])
        j = np.empty(e.shape + (n_params,))
        j[..., 0] = n[..., 1] * rel[..., 0] - n[..., 0] * rel[..., 1]  # n · (ẑ × (p − t))
        j[..., 1], j[..., 2] = n[..., 0], n[..., 1]
        if free_scale:
            j[..., 3] = np.einsum("anj,anj->an", n, rel)
        jw = j * w[..., None]
        a = np.matmul(j.transpose(0, 2, 1), jw)
        b = -np.einsum("anj,an->aj", jw, e)
        a += np.eye(n_params)[None] * (1e-6 * np.trace(a, axis1=1, axis2=2) / n_params + 1e-12)[:, None, None]
        step = np.linalg.solve(a, b[..., None])[..., 0]
        yaw[a_idx] += step[:, 0]
        t_xy[a_idx] += step[:, 1:3]
        if free_scale:
            scale[a_idx] *= np.exp(np.clip(step[:, 3], -0.2, 0.2))
        done = (np.abs(step[:, 0]) < 1e-5) & (np.abs(step[:, 1:3]).max(axis=1) < 1e-5 * scale[a_idx])
        active[a_idx[done]] = False
    return yaw, t_xy, scale


#: Scales within ±5 % (in log scale) of each other are one size: one vote, one consensus peak, one start.
SCALE_WINDOW = 0.05


def _distinct_starts(order: np.ndarray, k: np.ndarray, yaw: np.ndarray, scale: np.ndarray, n: int,
                     yaw_tol: float) -> np.ndarray:
    """The n best starts (`order`: best first) that are not within a yaw step of a quarter turn of a better one
    on the same rest and scale. The winner's quarter turns are refitted anyway (`turned_alternatives`); as
    separate starts they filled the refinement with one hypothesis (a box's yaws 105° and 285°), and the demo
    clip's cracker box was fitted on 2 of 6 random streams."""
    chosen: list[int] = []
    for i in order.tolist():
        turn = np.abs((yaw[i] - yaw[chosen] + np.pi / 4.0) % (np.pi / 2.0) - np.pi / 4.0)
        same_size = np.abs(np.log(scale[i] / scale[chosen])) < SCALE_WINDOW
        same = (k[chosen] == k[i]) & same_size & (turn <= yaw_tol * 1.001)  # 1.001: a step's rounding
        if not same.any():
            chosen.append(i)
            if len(chosen) == n:
                break
    return np.array(chosen, dtype=np.int64)


def fit_on_plane(model: GalleryModel, data_plane: np.ndarray, scale: float | None, tau_m: float,
                 yaw_step_deg: float = 15.0, n_refine: int = 4, icp_iterations: int = 12,
                 max_coarse_points: int = 100, max_icp_points: int = 250, min_coarse_score: float = 0.12,
                 rng: np.random.Generator | None = None, cams_plane: list | None = None,
                 scale_range: tuple[float, float] | None = None, ref_scale: float | None = None) -> PlaneFit | None:
    """Best resting pose of `model` for the cluster `data_plane` (plane frame); `scale=None` also fits the scale,
    within `scale_range` (scene units per metre; None: any).

    cams_plane: (cam_from_plane 4×4, Intrinsics) per camera, to measure coverage on the surface they saw.
    """
    rng = rng or np.random.default_rng(0)
    coarse = data_plane
    if len(coarse) > max_coarse_points:
        coarse = coarse[rng.choice(len(coarse), max_coarse_points, replace=False)]
    lo, hi = np.percentile(data_plane, [5, 95], axis=0)
    centre_xy = (lo[:2] + hi[:2]) / 2.0
    top = float(np.percentile(data_plane[:, 2], 97))
    sub = model.points[:: max(1, len(model.points) // 2000)]
    starts = []  # (stable index, yaw, t_xy, scale)
    for k, rest in enumerate(model.stable_transforms):
        q = sub @ rest[:3, :3].T + rest[:3, 3]
        height = float(q[:, 2].max())
        if scale is None:
            # Stray points above an object lift the cluster's top more often than a hidden top lowers it.
            scales = [top / height * f for f in (0.65, 0.75, 0.85, 0.95, 1.05)]
            if scale_range is not None:
                scales = [x for x in scales if scale_range[0] <= x <= scale_range[1]]
        else:
            if abs(top - scale * height) > 0.35 * scale * height + scale * 0.015:
                continue  # the cluster is not as tall as the object lying this way
            scales = [scale]
        up_in_mesh = rest[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        fold = fold_about(model.entry.symmetry, up_in_mesh)
        span = 0.0 if fold == 0 else 2.0 * np.pi / fold
        yaws = [0.0] if fold == 0 else np.arange(0.0, span - 1e-9, np.radians(yaw_step_deg))
        # the footprint's centre under every yaw at once (one by one, these min/max took a tenth of a fit)
        yaws = np.asarray(yaws, dtype=np.float64)
        c, s_ = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
        x, y = c * q[None, :, 0] - s_ * q[None, :, 1], s_ * q[None, :, 0] + c * q[None, :, 1]
        mids = np.stack([x.min(axis=1) + x.max(axis=1), y.min(axis=1) + y.max(axis=1)], axis=1) / 2.0
        for yaw, mid in zip(yaws, mids):
            for s in scales:
                starts.append((k, float(yaw), centre_xy - s * mid, s))
    if not starts:
        return None
    k_start, yaw_start, t_start, scale_start = (np.array(v) for v in zip(*starts))
    mesh_pts = to_mesh_frames(model.stable_transforms[k_start], yaw_start, t_start, scale_start,
                              coarse).reshape(-1, 3)
    # every start's points in one query, on both cores: this query was a third of a free-scale fit's time
    # (the ICP's batched query and the scoring's, of a thousand points or fewer, gain nothing from a second thread)
    d, _ = model.coarse_tree.query(mesh_pts, distance_upper_bound=2.0 * tau_m, workers=2)
    d = np.minimum(d, 2.0 * tau_m).reshape(len(starts), len(coarse))
    coarse_scores = np.clip(1.0 - (d / (2.0 * tau_m)) ** 2, 0.0, None).mean(axis=1)
    if coarse_scores.max() < min_coarse_score:
        return None  # nowhere near: not worth refining
    icp_data = data_plane
    if len(icp_data) > max_icp_points:
        icp_data = icp_data[rng.choice(len(icp_data), max_icp_points, replace=False)]
    best: PlaneFit | None = None
    order = np.argsort(-coarse_scores)
    ref_scale = ref_scale or float(scale_start[order[0]])
    chosen = _distinct_starts(order, k_start, yaw_start, scale_start, n_refine, np.radians(yaw_step_deg))
    yaws, t_xys, scales = icp_on_plane_batch(model, icp_data, model.stable_transforms[k_start[chosen]],
                                             yaw_start[chosen], t_start[chosen], scale_start[chosen], scale is None,
                                             tau_m, icp_iterations)
    for k, yaw, t_xy, s in zip(k_start[chosen], yaws, t_xys, scales):
        k, yaw, s = int(k), float(yaw), float(s)
        if scale_range is not None and not scale_range[0] <= s <= scale_range[1]:
            continue  # the free scale wandered off the plausible sizes
        fit = evaluate_fit(model, data_plane, k, yaw, t_xy, s, tau_m, ref_scale, cams_plane)
        if best is None or fit.score > best.score:
            best = fit
    return best


def evaluate_fit(model: GalleryModel, data_plane: np.ndarray, k: int, yaw: float, t_xy: np.ndarray, scale: float,
                 tau_m: float, ref_scale: float | None = None, cams_plane: list | None = None) -> PlaneFit:
    """Scores of one pose. Distances are metres at `ref_scale` (default: the pose's own scale).

    Fits of different scales must be compared at one reference scale: measured in the mesh frame, a larger
    model would see the same scene residuals as smaller distances and win for that reason alone.
    Coverage and concentration use τ widened to the measured noise (`noise_tolerance`); `cams_plane` restricts
    coverage to the surface the cameras saw.
    """
    rest = model.stable_transforms[k]
    p_from_o = plane_from_object(rest, yaw, t_xy, scale)
    data_mesh = to_mesh_frames(rest[None], np.array([yaw]), np.asarray(t_xy, dtype=np.float64)[None],
                               np.array([scale]), data_plane)[0]
    dist_mesh, _ = model.tree.query(data_mesh)
    dist = dist_mesh * (scale / (ref_scale or scale))
    inl = dist < tau_m
    noise_tau = noise_tolerance(dist, tau_m)
    near = dist < noise_tau
    return PlaneFit(k, yaw, np.asarray(t_xy), scale, truncated_score(dist, tau_m), float(inl.mean()),
                    float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("nan"),
                    surface_coverage(model, rest, data_mesh[near], p_from_o, cams_plane, min_radius_m=max(0.008, noise_tau)),
                    surface_concentration(dist, noise_tau), above_top_ratio(model, rest, data_plane, scale),
                    grouped_outside_ratio(model, data_mesh, dist_mesh, noise_tau), dist, dist_mesh * scale, p_from_o,
                    noise_tau)


def above_top_ratio(model: GalleryModel, rest_from_mesh: np.ndarray, data_plane: np.ndarray, scale: float,
                    clearance_m: float = 0.015) -> float:
    """Fraction of points more than `clearance_m` above the model's top: stray points rarely stand that high,
    the top of a taller look-alike (a longer cylinder on a can) does."""
    top = float(np.max(model.coarse_points @ rest_from_mesh[2, :3]) + rest_from_mesh[2, 3])
    return float(np.mean(data_plane[:, 2] > scale * (top + clearance_m)))


def grouped_outside_ratio(model: GalleryModel, data_mesh: np.ndarray, dist_mesh: np.ndarray, tau_m: float,
                          radius_m: float = 0.015, min_neighbours: int = 3, far_m: float = 0.04) -> float:
    """Fraction of the cluster standing outside the model in groups (mesh frame, metres) that stray points do
    not explain: part of a real surface the model does not reach, as a can fitted to a capsule leaves at the
    capsule's rounded ends. The larger of two measures:

    - near (beyond `tau_m`): the points with `min_neighbours` such points within `radius_m`, less the stray
      points. Strays fill the cluster's box evenly, inside the model as well: their density is the lower of the
      densities deep inside the model and outside it (real surface raises the one it lies in: outside for a
      model too small, inside for one too big). A model too thin to have an inside deeper than the noise gives
      no near measure (0).
    - far: the points more than `far_m` outside (beyond the noise tails of the model's own surface: 3× the
      widest noise tolerance) in connected groups (links of `radius_m`) that each hold 3 % of the cluster. A
      real surface there is a sheet; strays, however dense, fall in small separate groups (simulated clusters
      with 60 % strays: ≤ 7 % of the cluster; a can inside orbit_960d's capsule: 16–19 %; a potted-meat can on
      orbit_960's, whose two ends stand out: 14 %). It catches what the near measure cannot: a model too small
      one way and too big another (a can inside a thinner, longer capsule) raises both densities, and the near
      measure then discounts every outside point.
    """
    outside = ~model.solid.contains(data_mesh)
    sheets = euclidean_clusters(data_mesh[outside & (dist_mesh > far_m)], radius_m, max(8, 0.03 * len(data_mesh)))
    far = sum(len(g) for g in sheets) / len(data_mesh)
    interior = model.solid.interior(tau_m)
    inner_volume = interior.volume_m3
    out = outside & (dist_mesh > tau_m)
    if inner_volume < 0.1 * model.solid.volume_m3 or out.sum() <= min_neighbours:
        return float(far)
    xo = data_mesh[out]
    grouped = np.sum(cKDTree(xo).query_ball_point(xo, radius_m, return_length=True) - 1 >= min_neighbours)
    outside_volume = max(float(np.prod(np.ptp(data_mesh, axis=0))) - model.solid.volume_m3, 0.0)
    density = min(np.sum(interior.contains(data_mesh)) / inner_volume, len(xo) / max(outside_volume, 1e-12))
    stray = density * outside_volume
    return float(max((grouped - stray) / len(data_mesh), far))


def surface_concentration(dist_m: np.ndarray, tau_m: float) -> float:
    """How sharply the points gather on the surface: density in the shell |d| < τ/2 over the shell τ/2…2τ.

    Points of the right object pile up on its surface (ratio ≫ 1); a wrong model only cuts through the real
    surface, and stray points fill both shells evenly (ratio ≈ 1). Independent of how many stray points there are.
    """
    inner = np.sum(dist_m < 0.5 * tau_m)
    outer = np.sum((dist_m >= 0.5 * tau_m) & (dist_m < 2.0 * tau_m))
    return float((inner + 1.0) / (outer / 3.0 + 1.0))


def turned_alternatives(model: GalleryModel, data_plane: np.ndarray, fit: PlaneFit, tau_m: float, free_scale: bool,
                        icp_iterations: int = 12, cams_plane: list | None = None) -> list[tuple[float, PlaneFit]]:
    """Refits after turning the object by 90°, 180° and 270° about the plane normal (through its centre).

    Turns the declared symmetry already makes equivalent are skipped. Near-symmetric objects (boxes, bottles)
    often fit a turned pose about as well: the caller reports that instead of a spurious precise yaw.
    """
    rest = model.stable_transforms[fit.stable_index]
    fold = fold_about(model.entry.symmetry, rest[:3, :3].T @ np.array([0.0, 0.0, 1.0]))
    if fold == 0:
        return []
    centre_rest = rest[:3, :3] @ model.center + rest[:3, 3]
    centre_xy = fit.scale * (_rz(fit.yaw) @ centre_rest)[:2] + fit.t_xy
    # turns by a multiple of 360°/fold are the same pose by symmetry
    turns = np.array([q * np.pi / 2.0 for q in (1, 2, 3) if (q * fold) % 4 != 0])
    if not len(turns):
        return []
    yaws = fit.yaw + turns
    t_xys = np.array([centre_xy - fit.scale * (_rz(yaw) @ centre_rest)[:2] for yaw in yaws])
    yaws, t_xys, scales = icp_on_plane_batch(model, data_plane, np.repeat(rest[None], len(turns), axis=0), yaws,
                                             t_xys, np.full(len(turns), fit.scale), free_scale, tau_m, icp_iterations)
    return [(float(np.degrees(turn)), evaluate_fit(model, data_plane, fit.stable_index, float(yaw), t_xy, float(s),
                                                   tau_m, fit.scale, cams_plane))
            for turn, yaw, t_xy, s in zip(turns, yaws, t_xys, scales)]
