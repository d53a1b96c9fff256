"""Fit scan-gallery objects to the sparse cloud: which gallery object each cluster is, and where it stands.

Pipeline: points off the planes → Euclidean clusters above their support plane → for every gallery entry a
search over its stable rest poses × yaw (× scale) with robust ICP on the plane (`fitting_search`) → the best entry
is accepted only if it explains enough of the cluster, leaves no part of the real surface outside it, clearly
beats the other entries, and does not block sight lines the cameras had (`fitting_verify`). Anything else stays
an *unknown* object with a bounding box, unless it is a piece of a sparsely seen object: unfitted neighbours and
nearby leftover points are fitted as one (`fitting_regroup`).

Scale: with `scale_known=False` each cluster is first fitted with a free scale; every cluster's plausible
entries vote for the scale they imply and the scene's scale is the one most clusters agree on (wrong entries
imply scattered scales). Clusters are then fitted again at that scale (so similar shapes of different sizes are
told apart, though never by a scale only their own votes support), and each accepted fit finally frees its scale
to report the scale it implies (`scale_m_per_unit`).
Symmetry: declared symmetries shrink the yaw search and are reported as undetermined angles; near-symmetries
found in the mesh and turned poses that fit about as well are reported as ambiguities in `warnings`.

Moving objects: the tracker reports the 2D tracks that no static point explains (`core.tracking.moving`); an
object whose image footprint holds a group of them in several frames is marked `moving`. Not done: fitting objects
that rest on no detected plane (they are reported as unknown, with a warning).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .camera import invert_rigid
from .depth_fit_check import depth_free_space, top_gap
from .depth_views import DepthViews
from .errors import GalleryError, PointCloudError
from .fitting_cluster import Cluster, box_corners, find_clusters
from .fitting_regroup import Regrouping
from .fitting_search import (SCALE_WINDOW, PlaneFit, evaluate_fit, fit_on_plane, icp_on_plane, surface_noise_sigma,
                             truncated_score, turned_alternatives)
from .fitting_verify import free_space_violations, moving_frames
from .gallery import Gallery, GalleryModel
from .gallery_symmetry import continuous_axes
from .progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress, sub_progress


@dataclass
class FitOptions:
    inlier_m: float = 0.006  # a point within this of the surface is an inlier (≈ 2σ of SfM noise)
    min_cluster_points: int = 20  # smaller clusters are noise, not objects
    min_inliers: int = 20  # the simulated thin clouds (30–90 points) fit with 24 or more; a 19-point phantom must not
    min_score: float = 0.3  # truncated-quadratic score of the whole cluster
    min_inlier_ratio: float = 0.35
    min_coverage: float = 0.7  # of the model's exposed surface the cameras saw, the fraction with inliers nearby
    min_concentration: float = 4.0  # points must pile up on the surface, in shells scaled to the measured noise
    max_above_ratio: float = 0.05  # of the cluster, at most this fraction may stand 1.5 cm above the model's top
    max_outside_ratio: float = 0.1  # ... and this fraction outside it beyond the noise, in groups
    ambiguity_margin: float = 0.04  # the best entry must beat the runner-up by this score
    # ... unless its points pile up on its surface this many times as sharply (`surface_concentration`): a few
    # hundred points measure the ratio to about ±15 %, so 1.3 is twice that apart
    concentration_tie_ratio: float = 1.3
    turn_margin: float = 0.02  # a turned pose scoring within this of the best makes the yaw ambiguous
    # ... and one within this is put to the camera views (`free_space_z`): the surface score can prefer a wrong
    # turn by more than a tie when the rest is a few degrees off (demo_480's mustard bottle on its side, its
    # end-to-end flip at 0.457 against 0.398 at the rest next to the true one; 28 sight lines went through the
    # flip, none through the true pose)
    turn_check_margin: float = 0.08
    # of the tracked sight lines passing the object, at most this many may cross it a voxel deep (`_free_space`):
    # right fits 4-5 % (the demo clip's cracker box), look-alikes 6-10 % (orbit_960d: a potted meat can for the
    # master chef can 6.2 %, a foam brick on the capsule 9.6 %)
    max_blocked_ratio: float = 0.05
    # ... of a capture's depth sight lines, which end at measured surfaces (3 mm noise) rather than at
    # triangulated points (`depth_fit_check.depth_free_space`): the right entries had 0–0.4 % through them
    # (the sidecar captures, exact synthetic maps), look-alikes 1.5–4.6 % (a soup can where a foam brick
    # stands, 1.7 %; over a box 0.8 or 1.7 cm lower than it, 1.5 and 4.6 %)
    max_blocked_ratio_depth: float = 0.01
    min_blocked: int = 3
    free_space_z: float = 3.0  # a tied turn seen through this many standard errors less often settles the yaw
    # With depth maps (`core.depth_fit_check`): a fit whose top stands this far above the measured top is
    # refuted (the check's own bias is 2–5 mm: the solid's voxels, depth noise, the fit's few-mm pose error),
    # judged on at least top_check_points depth points measured by cameras looking down on the object
    max_top_gap_m: float = 0.01
    top_check_points: int = 50
    top_view_elevation_deg: float = 15.0
    yaw_step_deg: float = 15.0
    n_refine: int = 3
    max_cluster_points: int = 500  # larger clusters are subsampled for speed
    entries: list[str] | None = None  # restrict to these gallery ids
    # with a free scale, the scene units per metre a fit may imply: (lo, hi), None for any. An oriented scene is
    # in metres up to its scale guess; without the bound one wrong fit of a look-alike at another size (a gelatin
    # box for a cracker box, 2.7x) rescaled the whole scene. Free-scale residuals are then read at the range's
    # geometric centre (the scene's nominal units per metre): at its own scale a wrong entry grown larger would see
    # the same noise as smaller distances, and win for that reason
    scale_range: tuple[float, float] | None = None
    seed: int = 0


@dataclass
class FittedObject:
    gallery_id: str | None  # None: an unknown object (no gallery entry fits)
    world_from_object: np.ndarray  # 4×4: mesh.ply coordinates (metres) → world; carries the scale if not known
    score: float
    inlier_ratio: float
    residual_m: float | None
    point_indices: np.ndarray  # fits: the cluster points on the fitted surface; unknowns: the whole cluster
    bbox_world: tuple[np.ndarray, np.ndarray] | None = None  # (min, max) for unknown objects
    scale_m_per_unit: float | None = None  # what this fit implies for the scene (unknown scale only)
    moving: bool = False
    warnings: list[str] = field(default_factory=list)
    support_plane: str | None = None
    stable_pose: int | None = None

    def to_report(self) -> dict:
        d = {
            "gallery_id": self.gallery_id,
            "world_from_object": np.asarray(self.world_from_object, dtype=float).tolist(),
            "score": float(self.score),
            "inlier_ratio": float(self.inlier_ratio),
            "residual_m": None if self.residual_m is None or not np.isfinite(self.residual_m) else float(self.residual_m),
            "points": [int(i) for i in self.point_indices],
            "bbox": None if self.bbox_world is None else {"min": [float(v) for v in self.bbox_world[0]],
                                                          "max": [float(v) for v in self.bbox_world[1]]},
            "moving": bool(self.moving),
            "warnings": list(self.warnings),
        }
        if self.scale_m_per_unit is not None:
            d["scale_m_per_unit"] = float(self.scale_m_per_unit)
        return d


def scale_setting_fits(objects: list[FittedObject]) -> list[FittedObject]:
    """The accepted fits that imply a scale for the scene (those fitted with a free scale)."""
    return [o for o in objects if o.gallery_id is not None and o.scale_m_per_unit]


def scene_scale_m_per_unit(objects: list[FittedObject]) -> float | None:
    """Score-weighted median of the scales the accepted fits imply (None if no fit carries one)."""
    fits = scale_setting_fits(objects)
    if not fits:
        return None
    return _weighted_median(np.array([o.scale_m_per_unit for o in fits]), np.array([o.score for o in fits]))


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


@dataclass
class _View:
    """A cluster as the search sees it: (subsampled) point indices, their plane-frame coordinates, the frame,
    and the cameras in that frame ((cam_from_plane, Intrinsics), or None when no cameras are given)."""

    idx: np.ndarray
    data: np.ndarray
    world_from_plane: np.ndarray
    cams_plane: list | None = None


@dataclass
class _Candidate:
    entry_id: str
    fit: PlaneFit

    @property
    def rank(self) -> float:
        """Entries compete on points explained × surface covered: a wrong model loses on one or the other."""
        return self.fit.score * self.fit.coverage


def _unknown(points: np.ndarray, idx: np.ndarray, cluster: Cluster, warnings: list[str]) -> FittedObject:
    lo, hi = np.percentile(points[idx], [2, 98], axis=0)
    world = np.eye(4)
    world[:3, 3] = (lo + hi) / 2.0
    return FittedObject(None, world, 0.0, 0.0, None, idx, (lo, hi), warnings=warnings,
                        support_plane=cluster.support.label if cluster.support else None)


def _symmetry_warnings(model: GalleryModel, fit: PlaneFit) -> list[str]:
    """Say which parts of the rotation the cloud cannot fix, instead of reporting spurious precision."""
    out = []
    e = model.entry
    rest = model.stable_transforms[fit.stable_index][:3, :3]
    for axis in continuous_axes(e.symmetry):
        up = abs(float((rest @ axis)[2]))
        what = "yaw" if up > 0.95 else "rotation about its symmetry axis"
        out.append(f"{what} not determined: {e.id} is rotationally symmetric ({e.symmetry}); the reported angle is arbitrary")
    extra = [t for t in e.detected_symmetry.split(",") if t != "none" and t not in e.symmetry.split(",")]
    if extra:
        out.append(f"{e.id} looks nearly the same under {', '.join(extra)} (within the cloud's noise): "
                   "the rotation may be one of those turns away")
    return out


class _ClusterFitter:
    def __init__(self, points, gallery: Gallery, ids: list[str], options: FitOptions, cameras, observations,
                 depth_views: DepthViews | None = None):
        self.points = points
        self.models = {i: gallery.load_model(i) for i in ids}
        self.opts = options
        self.cameras = cameras
        self.observations = observations
        self.depth_views = depth_views
        self.rng = np.random.default_rng(options.seed)

    def candidates(self, cluster: Cluster, scale: float | None, should_cancel) -> tuple[_View, list[_Candidate]]:
        idx = cluster.indices
        if len(idx) > self.opts.max_cluster_points:
            idx = np.sort(self.rng.choice(idx, self.opts.max_cluster_points, replace=False))
        pts = self.points[idx]
        world_from_plane = cluster.support.world_from_plane(np.median(pts, axis=0))
        plane_from_world = invert_rigid(world_from_plane)
        cams_plane = None
        if self.cameras is not None:
            cams_plane = [(invert_rigid(np.asarray(c[0], dtype=np.float64)) @ world_from_plane, c[1])
                          for c in self.cameras if c is not None] or None
        view = _View(idx, pts @ plane_from_world[:3, :3].T + plane_from_world[:3, 3], world_from_plane, cams_plane)
        found = []
        for entry_id, model in self.models.items():
            check_cancel(should_cancel)
            fit = fit_on_plane(model, view.data, scale, self.opts.inlier_m, self.opts.yaw_step_deg,
                               self.opts.n_refine, rng=self.rng, cams_plane=view.cams_plane,
                               scale_range=None if scale is not None else self.opts.scale_range,
                               ref_scale=None if scale is not None or self.opts.scale_range is None
                               else float(np.sqrt(np.prod(self.opts.scale_range))))
            if fit is not None:
                found.append(_Candidate(entry_id, fit))
        found.sort(key=lambda c: -c.rank)
        return view, found

    def plausible(self, units_per_m: float) -> bool:
        """Whether a free-scale fit's size is one the scene allows (`FitOptions.scale_range`; fit_on_plane keeps
        to it, the turned alternatives are refitted here)."""
        r = self.opts.scale_range
        return r is None or r[0] <= units_per_m <= r[1]

    def decide(self, cluster: Cluster, view: _View, found: list[_Candidate], free_scale: bool) -> FittedObject:
        o = self.opts
        if not found:
            return _unknown(self.points, cluster.indices, cluster, ["no gallery entry is the size of this cluster"])
        best = found[0]
        f = best.fit
        why = None
        if f.score < o.min_score or f.inlier_ratio < o.min_inlier_ratio or np.sum(f.dist_m < o.inlier_m) < o.min_inliers:
            why = (f"best match {best.entry_id} explains too little (score {f.score:.2f}, "
                   f"{f.inlier_ratio:.0%} of {len(view.idx)} points within {o.inlier_m * 1000:.0f} mm)")
        elif f.coverage < o.min_coverage:
            why = (f"best match {best.entry_id} leaves {1 - f.coverage:.0%} of its surface without points "
                   f"(coverage {f.coverage:.2f} < {o.min_coverage:.2f})")
        elif f.concentration < o.min_concentration:
            why = (f"best match {best.entry_id} does not follow the points' surface (concentration "
                   f"{f.concentration:.1f} < {o.min_concentration:.1f})")
        elif f.above_ratio > o.max_above_ratio:
            why = (f"best match {best.entry_id} is too short: {f.above_ratio:.0%} of the points stand more than "
                   "1.5 cm above its top")
        elif f.outside_ratio > o.max_outside_ratio:
            why = (f"best match {best.entry_id} is too small or the wrong shape: {f.outside_ratio:.0%} of the points "
                   "stand outside it in groups")
        tie = len(found) > 1 and best.rank - found[1].rank < o.ambiguity_margin
        if why is None and tie and not _piles_up_sharper(best, found[1], o):
            why = (f"ambiguous: {best.entry_id} (rank {best.rank:.2f}) and {found[1].entry_id} "
                   f"({found[1].rank:.2f}) fit equally well")
        if why is not None:
            return _unknown(self.points, cluster.indices, cluster, [why])
        warnings = []
        if tie:
            warnings.append(f"{best.entry_id} and {found[1].entry_id} explain the points about equally well; "
                            f"they lie on {best.entry_id}'s surface {f.concentration / found[1].fit.concentration:.1f}x "
                            "as sharply")
        model = self.models[best.entry_id]
        # Near-symmetric objects: try the pose turned about the vertical; keep the best, report the ties.
        turned = turned_alternatives(model, view.data, f, o.inlier_m, free_scale, cams_plane=view.cams_plane)
        poses = [(0.0, f)] + [(deg, alt) for deg, alt in turned if not free_scale or self.plausible(alt.scale)]
        turn, f = max(poses, key=lambda p: p[1].score)
        tied = [(deg, alt) for deg, alt in poses if alt.score >= f.score - o.turn_margin]
        checks = {}  # turn → (sight lines passing the object, of which seen through it)
        free_space, seen, max_ratio = self._free_space(model, cluster)
        if free_space is not None:
            near = [(deg, alt) for deg, alt in poses if alt.score >= f.score - o.turn_check_margin]
            for deg, alt in near:
                checks[deg] = free_space(view.world_from_plane @ alt.plane_from_object)
            # Turns the surface cannot tell apart, the camera views can: a pose the cameras saw through
            # significantly more often than a near one is refuted by it.
            z, settled = max((_fewer_blocked_z(checks[deg], checks[turn]), (deg, alt)) for deg, alt in near)
            if z > o.free_space_z:
                p, b = checks[turn]
                warnings.append(f"yaw settled by the camera views: turned by {round((turn - settled[0]) % 360)}° it "
                                f"fits the points about as well (score {f.score:.2f} against {settled[1].score:.2f}), "
                                f"but {b} of {p} sight lines went through it")
                turn, f = settled
            tied = [(deg, alt) for deg, alt in near if alt.score >= f.score - o.turn_margin
                    and _fewer_blocked_z(checks[turn], checks[deg]) <= o.free_space_z]
        elif self.cameras is not None:
            warnings.append("no observations given: free-space check skipped")
        ties = sorted({round((deg - turn) % 360.0) for deg, alt in tied if alt is not f})
        world_from_object = view.world_from_plane @ f.plane_from_object
        warnings = _symmetry_warnings(model, f) + warnings
        if ties:
            warnings.append(f"yaw ambiguous: {model.entry.id} turned by {', '.join(f'{d}°' for d in ties)} about "
                            "the vertical fits the points almost as well")
        if turn in checks:
            passing, blocked = free_space(view.world_from_plane @ f.plane_from_object, deep=True)
            if blocked >= max(o.min_blocked, max_ratio * passing):
                return _unknown(self.points, cluster.indices, cluster, [
                    f"best match {best.entry_id} would hide {blocked} of {passing} {seen} behind it "
                    "(free-space violation)"])
        if self.depth_views is not None:
            top = top_gap(model, world_from_object, cluster.support.normal, cluster.support.offset,
                          self.depth_views, o.top_view_elevation_deg)
            if top.points >= o.top_check_points and top.gap_m > o.max_top_gap_m:
                return _unknown(self.points, cluster.indices, cluster, [
                    f"best match {best.entry_id} stands {top.gap_m * 1000:.0f} mm taller than the top the depth "
                    f"maps measured ({top.points} points seen from above): the cameras saw through it"])
        return FittedObject(best.entry_id, world_from_object, f.score, f.inlier_ratio, f.residual_m,
                            view.idx[f.dist_m < 2.0 * f.noise_tau_m], warnings=warnings,
                            support_plane=cluster.support.label, stable_pose=f.stable_index)

    def _free_space(self, model: GalleryModel, cluster: Cluster):
        """(pose → (sight lines passing the object, of which seen through it), what they saw, the share of them
        a fit may block), or (None, None, None) without camera views. A capture's depth pixels are the sight
        lines when there are any: thousands, each to a surface the phone measured; those to tracked points
        number hundreds and end at triangulated points a centimetre or more off (demo_640d's mustard bottle,
        6 mm from the truth: 15 % of the tracked sight lines through it, none of the depth ones).

        With `deep`, a tracked sight line counts only where it crosses the solid a voxel deep: the share that
        refutes a fit outright is read so, since the fit's surface is good to about a voxel and so are the points
        the lines end at (the demo clip: 11 % of the tracked sight lines passing the cracker box clipped its
        right pose, 4–5 % crossed it a voxel deep). Turns of one fit are compared on every line: there a thin
        difference in volume is evidence (the depth check always reads its solid a voxel deep)."""
        o = self.opts
        if self.depth_views is not None:
            return (lambda pose, deep=False: depth_free_space(model, pose, self.depth_views, 2.0 * o.inlier_m,
                                                              rng=np.random.default_rng(o.seed))), \
                "depth pixels the phone measured", o.max_blocked_ratio_depth
        if self.cameras is not None and self.observations is not None:
            return (lambda pose, deep=False: free_space_violations(
                model, pose, self.points, cluster.indices, self.cameras, self.observations, 2.0 * o.inlier_m,
                rng=np.random.default_rng(o.seed), solid=model.solid.interior(model.solid.pitch) if deep else None)), \
                "points the cameras saw", o.max_blocked_ratio
        return None, None, None


def _piles_up_sharper(best: _Candidate, other: _Candidate, o: FitOptions) -> bool:
    """Whether `best`'s points gather on its surface clearly more sharply than `other`'s: entries that explain
    as many points and cover as much surface (a box and a can, each at its own size, on a noisy cloud of the box)
    still differ in how their residuals pile up at zero, a wrong shape only cuts through the real surface."""
    return best.fit.concentration >= o.concentration_tie_ratio * other.fit.concentration


def _fewer_blocked_z(candidate: tuple[int, int], reference: tuple[int, int]) -> float:
    """How many standard errors fewer of its passing sight lines `candidate` blocks than `reference`
    ((passing, blocked) each; two-proportion z statistic, 0 when there is no evidence either way)."""
    (n1, b1), (n2, b2) = candidate, reference
    if n1 == 0 or n2 == 0 or b1 + b2 == 0:
        return 0.0
    pooled = (b1 + b2) / (n1 + n2)
    se = np.sqrt(pooled * (1 - pooled) * (1 / n1 + 1 / n2))
    return float((b2 / n2 - b1 / n1) / se) if se > 0 else 0.0


def fit_gallery(points_xyz, planes: list, gallery: Gallery, cameras: list | None = None, observations=None,
                scale_known: bool = True, up=(0.0, 0.0, 1.0), options: FitOptions | None = None,
                progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel,
                moving_observations=None, depth_views: DepthViews | None = None) -> list[FittedObject]:
    """Gallery fits and unknown objects for the clusters of `points_xyz` that rest on `planes`.

    cameras: per frame (1-based frame f → cameras[f − 1]) a (world_from_cv_cam 4×4, Intrinsics) or None;
    observations: (M, 4) rows [point index, frame, x, y]. Both enable the free-space check.
    moving_observations: (K, 4) rows [track, frame, x, y] of tracks that moved by themselves
    (`Reconstruction.moving_observations`): objects they cover in some frames are marked `moving`.
    depth_views: a LiDAR capture's depth maps in this world: the free-space check runs on their sight lines
    (instead of the observations'), and fits standing taller than the top they measured are refuted.
    """
    opts = options or FitOptions()
    points = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(points)):
        raise PointCloudError("the point cloud holds non-finite coordinates (NaN or inf): clean or re-export it")
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    ids = opts.entries if opts.entries is not None else [e.id for e in gallery.entries]
    for i in ids:
        gallery.get(i)
    if not ids:
        raise GalleryError(f"gallery {gallery.root} has no entries to fit")
    obs = None if observations is None else np.asarray(observations)
    progress(0.0, "clustering points off the planes")
    clusters = find_clusters(points, planes, up, scale_known, opts.min_cluster_points)
    fitter = _ClusterFitter(points, gallery, ids, opts, cameras, obs, depth_views)
    supported = [c for c in clusters if c.support is not None]
    results: dict[int, FittedObject] = {
        i: _unknown(points, c.indices, c, ["rests on no detected plane: fitted only as an unknown object"])
        for i, c in enumerate(clusters) if c.support is None}

    def run(scale, prog, skip=(), regroup: bool = True) -> dict[int, tuple]:
        """(view, candidates, FittedObject) per cluster (except `skip`) fitted at `scale`; with `regroup`,
        failures that are pieces of one object are then merged (editing `clusters`)."""
        def fit(cluster: Cluster):
            view, found = fitter.candidates(cluster, scale, should_cancel)
            return view, found, fitter.decide(cluster, view, found, scale is None)

        out = {}
        todo = [(i, c) for i, c in enumerate(clusters) if c is not None and c.support is not None and i not in skip]
        for n, (i, c) in enumerate(todo):
            prog(n / max(len(todo), 1), f"fitting cluster {n + 1} of {len(todo)}")
            out[i] = fit(c)
        if regroup:
            regrouping = Regrouping(points, clusters, scale_known, opts.min_cluster_points)
            regrouping.merge_fragments(out, fit, should_cancel)
            regrouping.split_chained(out, fit, should_cancel)
        return out

    if scale_known or not supported:
        for i, (_, _, obj) in run(1.0, sub_progress(progress, 0.05, 1.0)).items():
            results[i] = obj
    else:
        first = run(None, sub_progress(progress, 0.05, 0.5))
        first_found = [found for _, found, _ in first.values()]
        scales = _consensus_scales(first_found, opts)
        if not scales:
            for i, (_, _, obj) in first.items():
                results[i] = obj
        else:
            # Each leading scale is tried: clusters are searched again at it (fits already at that scale
            # stand), and the scale whose accepted fits explain the scene best wins. Distractors and
            # look-alikes of other sizes can out-vote the true scale by a little, and a larger scale makes
            # the same noise look smaller in metres, so the fits are compared with their residuals in scene
            # units, converted to metres by one common scale.
            best_total, best_scale, best_second = -1.0, None, None
            share = 0.45 / len(scales)
            votes = _votes(first_found, opts)
            for n, scale in enumerate(scales):
                prog = sub_progress(progress, 0.5 + n * share, 0.5 + (n + 1) * share)
                # No regrouping here: a union must already fit with its own free scale (at a scale imposed by
                # other objects, a stray-grown cluster of a look-alike can pass).
                second = _fits_at_scale(first, scale, votes, lambda skip: run(scale, prog, skip=skip, regroup=False),
                                        lambda i, view, found: fitter.decide(clusters[i], view, found, True))
                total = sum(_rank_at(found[0].fit, scales[0], opts.inlier_m)
                            for _, found, obj in second.values() if obj.gallery_id is not None)
                if total > best_total:
                    best_total, best_scale, best_second = total, scale, second
            for i, (view, _, obj) in best_second.items():
                results[i] = _refine_scale(fitter, view, obj, best_scale) if obj.gallery_id is not None else obj
            # Every object is then posed at the one scale the scene will take: its own free scale only votes
            # for it (demo_480: a mustard bottle kept its 5 % oversize through the rescale, 7 mm longer).
            scene = scene_scale_m_per_unit(list(results.values()))
            for i, (view, _, obj) in best_second.items():
                if obj.gallery_id is not None:
                    _pose_at_scale(fitter, view, obj, 1.0 / scene)
    if cameras is not None and moving_observations is not None and len(moving_observations):
        for obj in results.values():
            _flag_moving(obj, fitter, cameras, moving_observations)
    progress(1.0, f"{sum(o.gallery_id is not None for o in results.values())} gallery objects, "
                  f"{sum(o.gallery_id is None for o in results.values())} unknown")
    return [results[i] for i in sorted(results)]


def refit_object(points_xyz, planes: list, gallery: Gallery, point_indices: np.ndarray,
                 entry_id: str) -> FittedObject | None:
    """One gallery entry fitted, at the scene's scale, to one object's points (`point_indices` into
    `points_xyz`): for an artist's "this is that entry", or to size a fit again after the scene's scale changed.

    The fit sees the object's points and every plane's inliers, so it finds the object's support as a whole-scene
    fit does. Returns the best fit of that entry, its `point_indices` into `points_xyz`, or None where the entry
    does not fit these points."""
    point_indices = np.asarray(point_indices, dtype=np.int64)
    points = np.asarray(points_xyz, dtype=np.float64)
    chunks, own_planes, start = [points[point_indices]], [], len(point_indices)
    for plane in planes:
        inliers = np.asarray(plane.inlier_indices, dtype=np.int64)
        chunks.append(points[inliers])
        own_planes.append(replace(plane, inlier_indices=np.arange(start, start + len(inliers))))
        start += len(inliers)
    fits = [f for f in fit_gallery(np.concatenate(chunks), own_planes, gallery, scale_known=True,
                                   options=FitOptions(entries=[entry_id])) if f.gallery_id == entry_id]
    if not fits:
        return None
    best = max(fits, key=lambda f: f.score)
    best.point_indices = point_indices[best.point_indices[best.point_indices < len(point_indices)]]
    return best


def _fits_at_scale(first: dict, scale: float, votes: np.ndarray, run_at, decide_sized) -> dict:
    """Each cluster's (view, candidates, FittedObject) at the consensus `scale`, from the free-scale `first`
    ones: clusters whose accepted fit is at that scale keep it, the others are fitted again by
    `run_at(skip)` (it fits every cluster not in `skip` at `scale`). `decide_sized(i, view, candidates)`
    decides cluster i among some of its free-scale candidates.
    """
    keys = list(first)
    agreed = {i for i, (_, found, obj) in first.items()
              if obj.gallery_id is not None and abs(np.log(found[0].fit.scale / scale)) < 0.01}
    # A scale only one cluster votes for cannot settle that cluster's own ambiguity: at the size its
    # runner-up implies, the runner-up wins by construction (orbit_960d: a capsule that was a tomato
    # can or a mustard bottle became the bottle, and the scene 15 % off). It keeps its first answer...
    voters = _voters(votes, scale)
    lone = {keys[k] for k in voters} if len(voters) == 1 else set()
    second = run_at(agreed | lone)
    second.update({i: first[i] for i in agreed | lone})
    # ...unless another cluster fits at that size by itself: two objects agreeing on a scale is the consensus
    # the rule waits for. The lone cluster then decides among its own free-scale candidates of that size
    # (orbit_960d: the foam brick fits at the size the master-chef can's runner-up vote implies; with its
    # soup-can look-alike refuted by the camera views, the can is the can).
    if lone and any(obj.gallery_id is not None for i, (_, _, obj) in second.items() if i not in agreed | lone):
        for i in lone:
            view, found, _ = first[i]
            sized = [c for c in found if abs(np.log(c.fit.scale / scale)) < SCALE_WINDOW]
            if sized:
                second[i] = (view, sized, decide_sized(i, view, sized))
    return second


def _consensus_scales(per_cluster: list[list[_Candidate]], opts: FitOptions, max_scales: int = 3,
                      min_share: float = 0.6) -> list[float]:
    """Scene scales (units per metre) that many clusters agree on, best supported first.

    Every cluster votes with its top entries that pass the acceptance tests; a scale's support is the sum over
    clusters of their best vote within ±5 %. Wrong entries imply scattered scales, right ones agree. Peaks more
    than SCALE_WINDOW apart with at least `min_share` of the best support are all returned: a sparsely seen box can
    vote 8 % off the true scale, and keeping peaks two windows apart dropped the true one beside it (orbit_960d's
    master-chef can).
    """
    v = _votes(per_cluster, opts)
    if not len(v):
        return []

    def support(centre: float) -> tuple[float, np.ndarray]:
        near = np.abs(v[:, 1] - centre) < SCALE_WINDOW
        total, members = 0.0, []
        for k in np.unique(v[near, 0]):
            mine = np.flatnonzero(near & (v[:, 0] == k))
            j = mine[np.argmax(v[mine, 2])]
            total += v[j, 2]
            members.append(j)
        return total, np.array(members)

    peaks = sorted((support(c) for c in v[:, 1]), key=lambda t: -t[0])
    out: list[tuple[float, float]] = []  # (support, log scale)
    for total, members in peaks:
        chosen = v[members]
        centre = _weighted_median(chosen[:, 1], chosen[:, 2])
        if total < min_share * peaks[0][0] or len(out) == max_scales:
            break
        if all(abs(centre - c) > SCALE_WINDOW for _, c in out):
            out.append((total, centre))
    return [float(np.exp(c)) for _, c in out]


def _votes(per_cluster: list[list[_Candidate]], opts: FitOptions) -> np.ndarray:
    """(cluster, log scale, rank) rows: each cluster's top three entries that pass the acceptance tests."""
    votes = []
    for k, found in enumerate(per_cluster):
        for c in found[:3]:
            f = c.fit
            if (f.score >= opts.min_score and f.coverage >= opts.min_coverage
                    and f.concentration >= opts.min_concentration and f.above_ratio <= opts.max_above_ratio
                    and f.outside_ratio <= opts.max_outside_ratio):
                votes.append((k, np.log(f.scale), c.rank))
    return np.array(votes).reshape(-1, 3)


def _voters(votes: np.ndarray, scale: float) -> set[int]:
    """The clusters (their `_votes` numbers) with a vote within ±5 % of `scale`."""
    return {int(k) for k in votes[np.abs(votes[:, 1] - np.log(scale)) < SCALE_WINDOW, 0]}


def _flag_moving(obj: FittedObject, fitter: _ClusterFitter, cameras: list, moving_observations,
                 min_frames: int = 3) -> None:
    if obj.gallery_id is not None:
        pts = fitter.models[obj.gallery_id].points
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        m = obj.world_from_object
    else:
        (lo, hi), m = obj.bbox_world, np.eye(4)
    corners = box_corners(lo, hi)
    frames = moving_frames(corners @ m[:3, :3].T + m[:3, 3], cameras, moving_observations)
    if len(frames) >= min_frames:
        obj.moving = True
        obj.warnings.append(f"features on it moved by themselves in {len(frames)} frames ({frames[0]}–{frames[-1]}): "
                            "it, or something in front of it, moved during the clip; the fit is of where it stood")


def _rank_at(fit: PlaneFit, units_per_m: float, tau_m: float) -> float:
    """A fit's rank (score × coverage) with its residuals read at a common scale, not its own."""
    return truncated_score(fit.dist_units / units_per_m, tau_m) * fit.coverage


def _plane_parameters(fitter: _ClusterFitter, view: _View, obj: FittedObject) -> tuple[float, np.ndarray, float]:
    """(yaw, t_xy, scale) of a fit on its support plane, read back from its transform (rest frame → plane)."""
    rest = fitter.models[obj.gallery_id].stable_transforms[obj.stable_pose]
    plane_from_object = invert_rigid(view.world_from_plane) @ obj.world_from_object
    scale = float(np.cbrt(np.linalg.det(plane_from_object[:3, :3])))
    turn = plane_from_object[:3, :3] @ rest[:3, :3].T / scale
    yaw = float(np.arctan2(turn[1, 0], turn[0, 0]))
    return yaw, plane_from_object[:2, 3] - scale * (turn @ rest[:3, 3])[:2], scale


def _set_fit(view: _View, obj: FittedObject, f: PlaneFit) -> None:
    obj.world_from_object = view.world_from_plane @ f.plane_from_object
    obj.score, obj.inlier_ratio, obj.residual_m = f.score, f.inlier_ratio, f.residual_m
    obj.point_indices = view.idx[f.dist_m < 2.0 * f.noise_tau_m]


def _refine_scale(fitter: _ClusterFitter, view: _View, obj: FittedObject, scene_scale: float) -> FittedObject:
    """Free the scale of a fit made at the scene's consensus scale, to report the scale this object implies."""
    model = fitter.models[obj.gallery_id]
    tau = fitter.opts.inlier_m
    rest = model.stable_transforms[obj.stable_pose]
    yaw0, t0, scale = _plane_parameters(fitter, view, obj)
    fixed = evaluate_fit(model, view.data, obj.stable_pose, yaw0, t0, scale, tau, scene_scale, view.cams_plane)
    yaw, t_xy, s = icp_on_plane(model, view.data, rest, yaw0, t0, scale, True, tau, 10)
    free = evaluate_fit(model, view.data, obj.stable_pose, yaw, t_xy, s, tau, scene_scale, view.cams_plane)
    f = free if free.score > fixed.score else fixed  # both measured at the scene's scale
    _set_fit(view, obj, f)
    obj.scale_m_per_unit = 1.0 / f.scale
    return obj


#: Rest poses whose up directions (in the mesh) lie within this of the fitted one are chosen between again at the
#: end (`_pose_at_scale`): the gallery keeps rests a few degrees apart separate (`gallery_stable`: a domed side
#: holds a bottle in two ways 5.7° apart), and the search, at the nominal tolerance, picks between such twins on
#: a difference of a few points. Rests farther apart differ in height or footprint, which the search decided.
NEIGHBOUR_REST_DEG = 15.0


def _neighbour_rests(model: GalleryModel, k: int, max_deg: float = NEIGHBOUR_REST_DEG) -> list[int]:
    """The rests of `model` (k first) whose up direction in the mesh frame is within `max_deg` of rest k's."""
    up = model.stable_transforms[:, 2, :3]
    up = up / np.linalg.norm(up, axis=1, keepdims=True)
    near = np.flatnonzero(up @ up[k] >= np.cos(np.radians(max_deg)))
    return [k] + [int(j) for j in near if j != k]


def _pose_at_scale(fitter: _ClusterFitter, view: _View, obj: FittedObject, units_per_m: float) -> None:
    """Refit an object's yaw and position with its scale held at the scene's `units_per_m`, from its pose, after
    choosing its rest again among the fitted one's near twins (`_rest_at_noise`)."""
    model = fitter.models[obj.gallery_id]
    tau = fitter.opts.inlier_m
    yaw0, t0, _ = _plane_parameters(fitter, view, obj)
    k, yaw0, t0 = _rest_at_noise(model, view.data, obj.stable_pose, yaw0, t0, units_per_m, tau)
    yaw, t_xy, s = icp_on_plane(model, view.data, model.stable_transforms[k], yaw0, t0, units_per_m, False, tau, 10)
    f = evaluate_fit(model, view.data, k, yaw, t_xy, s, tau, units_per_m, view.cams_plane)
    obj.stable_pose = k
    _set_fit(view, obj, f)


def _rest_at_noise(model: GalleryModel, data_plane: np.ndarray, k: int, yaw: float, t_xy: np.ndarray,
                   units_per_m: float, tau_m: float) -> tuple[int, float, np.ndarray]:
    """(rest, yaw, t_xy): of rest k and its near twins (`_neighbour_rests`), each refitted from the pose
    (yaw, t_xy) at the cloud's own noise tolerance, the one that scores best there.

    Why the cloud's tolerance: the nominal τ (6 mm) is 2.4σ of SfM-grade noise, but densified tracker clouds
    scatter by σ = 5–7 mm (`surface_noise_sigma`), and a τ under the noise scores only the core of the spread,
    where a few biased points decide between twins. demo_480's mustard bottle lies on its side in one of two
    rests 5.7° apart: at τ the wrong one scored 0.393 against 0.385, wholly thanks to the 80 of its 471 points
    that lie on the bottle's outline in one of their own views (KLT windows straddling the outline, triangulated
    ~4 mm outside it; the other 391 points preferred the true rest); at the noise tolerance (σ = 6.6 mm, so the
    2τ cap of 12 mm) the true rest scores best (0.665 against 0.663), the outline points weighing less. Still a
    near tie, and the cloud's verdict: with RANSAC seed 2 the wrong rest stays ahead by as little.
    The pose itself is then refined at τ again: on clouds with stray points a wider tolerance lets them pull
    (the simulated clouds, 30–60 % strays: rotation p95 1.6° → 2.4° when refined at 2.4σ)."""
    sigma = surface_noise_sigma(evaluate_fit(model, data_plane, k, yaw, t_xy, units_per_m, tau_m, units_per_m).dist_m,
                                4.0 * tau_m)
    noise_tau = float(np.clip(2.4 * sigma, tau_m, 2.0 * tau_m)) if np.isfinite(sigma) else tau_m
    best, best_score = (k, yaw, t_xy), -1.0
    for j in _neighbour_rests(model, k):
        y, t, s = icp_on_plane(model, data_plane, model.stable_transforms[j], yaw, t_xy, units_per_m, False,
                               noise_tau, 10)
        score = truncated_score(evaluate_fit(model, data_plane, j, y, t, s, tau_m, units_per_m).dist_m, noise_tau)
        if score > best_score:
            best, best_score = (j, y, t), score
    return best
