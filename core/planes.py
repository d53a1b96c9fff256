"""Plane detection in sparse (SfM) or dense (depth-camera) point clouds.

Hypotheses come from region growing on a k-NN graph (local-PCA normals, edges kept
only between points whose normals and tangent planes agree), each fitted by MSAC and
least squares, then grown over the whole cloud (distance band + normal agreement +
graph connectivity). When that explains less than half of the cloud, as on a camera
tracker's sparse cloud (noise about as large as the spacing, so local normals are
useless), the points left are searched globally: sequential MSAC over
the points left, each plane measuring its own noise (Gaussian + uniform background) and
kept only if it is a coherent, planar density peak (`_msac_planes`). Final fits are
robust (Tukey IRLS). Coplanar pieces that touch are merged; near-parallel planes
(a table top 1 cm over the floor) stay apart because the distance band is derived
from the cloud's own noise, not from a fixed size. The cloud may be in arbitrary
units: every threshold comes from the measured noise and spacing unless the caller
says how many metres a unit is.

`detect_planes` returns a `PlaneDetection` (a list of `Plane`) whose `warnings`
say why fewer planes were found than one might expect (thin input, no plane).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .polygon import signed_area
from .progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress

LABELS = ("floor", "table", "wall", "other")


@dataclass
class Plane:
    """One planar surface: `normal · x + offset = 0`, its supporting points and its outline."""

    normal: np.ndarray
    offset: float
    inlier_indices: np.ndarray
    polygon: np.ndarray
    area_m2: float
    label: str = "other"

    def to_report(self) -> dict:
        return {
            "normal": [float(v) for v in self.normal],
            "offset": float(self.offset),
            "inliers": int(len(self.inlier_indices)),
            "area_m2": float(self.area_m2),
            "label": self.label,
            "polygon": [[float(v) for v in p] for p in self.polygon],
        }


@dataclass
class PlaneOptions:
    """Detection settings. Distances are in the cloud's units unless named `_m`."""

    min_support: int = 30
    #: Inlier band half-width; None derives it from the cloud's noise (3 sigma) and spacing.
    distance_threshold: float | None = None
    #: Metres per cloud unit when known; with `distance_threshold_m` it fixes the band in metres.
    m_per_unit: float | None = None
    distance_threshold_m: float | None = None
    k_neighbors: int = 12
    #: Largest angle between a point's local normal and its plane's normal.
    normal_angle_deg: float = 20.0
    #: Largest normal change between neighbours inside one grown region.
    edge_angle_deg: float = 12.0
    #: Planes closer than this in angle (and touching, and within the band) are one surface.
    merge_angle_deg: float = 3.0
    #: Clouds larger than this are subsampled for detection; every point is still assigned.
    max_detect_points: int = 50_000
    max_planes: int = 40
    seed: int = 0
    #: With the points' directions of sight given: a plane whose points the cameras saw (median) more than this
    #: far from its normal is dropped. A surface seen that edge-on is foreshortened to a sixth of its size in
    #: every view and carries almost no tracks; points that line up in such a plane are the depth noise of a
    #: far surface smeared along the lines of sight (walk_960's far floor: a 76-point plane seen at 84°, while
    #: the tracked clips' real planes are seen at 73° or less).
    max_view_angle_deg: float = 82.0


class PlaneDetection(list):
    """The detected planes (a plain list of `Plane`) plus why it holds no more.

    warnings: human-readable reasons (thin input, no plane found, labels guessed).
    distance_threshold / spacing: the band and point spacing used, in cloud units.
    up: the up vector the labels were computed with (None when unknown).
    """

    def __init__(self, planes=(), warnings=(), distance_threshold=0.0, spacing=0.0, up=None):
        super().__init__(planes)
        self.warnings = list(warnings)
        self.distance_threshold = float(distance_threshold)
        self.spacing = float(spacing)
        self.up = None if up is None else np.asarray(up, dtype=np.float64)


# --- geometry helpers -------------------------------------------------------------------------

def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through points (smallest principal direction): (unit normal, offset)."""
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[2]
    return normal, float(-normal @ centroid)


def _trimmed_fit(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least squares, then again without points beyond 3 robust sigmas (crease points of a
    neighbouring plane that fell inside the band)."""
    normal, offset = fit_plane(points)
    resid = np.abs(points @ normal + offset)
    keep = resid <= 3.0 * 1.4826 * np.median(resid) + 1e-12 * float(np.ptp(points))
    return fit_plane(points[keep]) if keep.sum() >= 3 else (normal, offset)


def robust_fit_plane(points: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, float]:
    """Plane by iteratively reweighted least squares with Tukey's biweight (scale: the residuals' MAD).

    Unlike one trimming pass, points of a neighbouring surface or object that sit inside
    the band (the bottom of a can on a table) lose their pull smoothly as the fit moves
    off them; on clean Gaussian noise it is 95 % as efficient as least squares.
    """
    normal, offset = _trimmed_fit(points)
    for _ in range(iterations):
        resid = points @ normal + offset
        scale = 1.4826 * float(np.median(np.abs(resid)))
        if scale <= 1e-12 * max(float(np.ptp(points)), 1e-300):
            break
        w = np.clip(1.0 - (resid / (4.685 * scale)) ** 2, 0.0, None) ** 2
        if np.count_nonzero(w) < 3:
            break
        centroid = (w[:, None] * points).sum(axis=0) / w.sum()
        centred = points - centroid
        _, evecs = np.linalg.eigh((w[:, None] * centred).T @ centred)
        new_normal = evecs[:, 0] * (1.0 if evecs[:, 0] @ normal >= 0 else -1.0)
        converged = new_normal @ normal > 1.0 - 1e-12
        normal, offset = new_normal, float(-new_normal @ centroid)
        if converged:
            break
    return normal, offset


def _plane_basis(normal: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes u, v with u × v = normal."""
    helper = np.eye(3)[np.argmin(np.abs(normal))]
    u = np.cross(helper, normal)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(normal, u)])


def plane_outline(points: np.ndarray, normal: np.ndarray, offset: float) -> tuple[np.ndarray, float]:
    """Tight outline of inliers in their plane: (polygon (P, 3) counter-clockwise about normal, area).

    The points are rasterised at their own spacing, small gaps closed, and the outer
    contour of the largest blob traced, simplified and pushed out by half a cell (the
    contour runs through cell centres, the surface reaches the cells' outer edges).
    """
    basis = _plane_basis(normal)
    centre = points.mean(axis=0)
    centre = centre - (normal @ centre + offset) * normal
    uv = (points - centre) @ basis.T
    sample = uv if len(uv) <= 20_000 else uv[np.random.default_rng(0).choice(len(uv), 20_000, replace=False)]
    nn, _ = cKDTree(sample).query(sample, k=min(3, len(sample)))
    spacing = float(np.median(nn[:, -1])) * np.sqrt(len(sample) / len(uv))
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    cell = max(spacing, float((hi - lo).max()) / 1500.0, 1e-12)
    pad = 4
    cols_rows = np.floor((uv - lo) / cell).astype(np.int64) + pad
    shape = cols_rows.max(axis=0) + pad + 1
    mask = np.zeros((int(shape[1]), int(shape[0])), dtype=np.uint8)
    mask[cols_rows[:, 1], cols_rows[:, 0]] = 255
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    contour = max(contours, key=cv2.contourArea)
    contour = cv2.approxPolyDP(contour, 0.75, True).reshape(-1, 2).astype(np.float64)
    poly_uv = (contour - pad + 0.5) * cell + lo
    if len(poly_uv) >= 3:
        if signed_area(poly_uv) < 0:
            poly_uv = poly_uv[::-1]
        poly_uv = _offset_outward(poly_uv, 0.5 * cell)
    area = abs(signed_area(poly_uv)) if len(poly_uv) >= 3 else 0.0
    return centre + poly_uv @ basis, float(area)


def interior_point(polygon: np.ndarray, normal: np.ndarray, cells: int = 64) -> np.ndarray:
    """The point of a planar polygon (P, 3) farthest from its edges, to within 1/cells of its size.

    Where a dropped object should land: an outline's vertex mean can lie near an edge (or outside
    it) when the outline is concave or unevenly simplified.
    """
    basis = _plane_basis(np.asarray(normal, float))
    origin = polygon[0]
    uv = ((polygon - origin) @ basis.T).astype(np.float32)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    grid = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], cells), np.linspace(lo[1], hi[1], cells)), -1).reshape(-1, 2)
    depth = [cv2.pointPolygonTest(uv, (float(x), float(y)), True) for x, y in grid]
    return origin + grid[int(np.argmax(depth))] @ basis


def _offset_outward(poly: np.ndarray, distance: float) -> np.ndarray:
    """Move each vertex of a counter-clockwise polygon `distance` out along its corner bisector."""
    edges = np.roll(poly, -1, axis=0) - poly
    edges /= np.maximum(np.linalg.norm(edges, axis=1, keepdims=True), 1e-300)
    out_normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    prev_n = np.roll(out_normals, 1, axis=0)
    bisector = out_normals + prev_n
    denom = 1.0 + np.sum(out_normals * prev_n, axis=1, keepdims=True)
    shift = bisector / np.maximum(denom, 0.5)  # capped at 2x the distance on sharp spikes
    return poly + distance * shift


def _local_pca(points: np.ndarray, k: int):
    """Per-point k-NN: (neighbour indices (M, k+1), normals (M, 3), rms off the local plane (M,), spacing)."""
    k = min(k, len(points) - 1)
    tree = cKDTree(points)
    dist, idx = tree.query(points, k=k + 1, workers=-1)
    nb = points[idx]
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / (k + 1)
    evals, evecs = np.linalg.eigh(cov)
    normals = evecs[:, :, 0]
    # Unbiased rms: a fitted plane soaks up 3 of the k+1 degrees of freedom.
    rms = np.sqrt(np.maximum(evals[:, 0], 0.0) * (k + 1) / max(k - 2, 1))
    spacing = float(np.median(dist[:, min(4, k)]))
    return tree, idx, normals, rms, spacing


def _msac_plane(points: np.ndarray, threshold: float, rng: np.random.Generator, hypotheses: int = 96):
    """Best 3-point plane under a truncated-quadratic cost, refined by least squares on its inliers."""
    if len(points) > 3000:
        points = points[rng.choice(len(points), 3000, replace=False)]
    samples = rng.integers(0, len(points), size=(hypotheses, 3))
    a, b, c = points[samples[:, 0]], points[samples[:, 1]], points[samples[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12 * max(float(np.ptp(points)), 1e-300) ** 2
    if not ok.any():
        return fit_plane(points)
    normals = normals[ok] / norm[ok, None]
    offsets = -np.sum(normals * a[ok], axis=1)
    resid = np.abs(points @ normals.T + offsets)
    cost = np.minimum(resid, threshold) ** 2
    best = int(np.argmin(cost.sum(axis=0)))
    inliers = resid[:, best] < threshold
    if inliers.sum() < 3:
        return normals[best], float(offsets[best])
    return fit_plane(points[inliers])


# --- detection --------------------------------------------------------------------------------

def detect_planes(points_xyz, options: PlaneOptions | None = None, up=None,
                  progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel,
                  view_dirs: np.ndarray | None = None) -> PlaneDetection:
    """Find the real planes of a cloud; never invents one (an empty result carries the reason).

    up: world up vector if known (labels floor/table/wall from it); None estimates it
    from the planes themselves (`up_from_planes`). view_dirs: (N, 3) each point's direction of sight from
    the cameras (`Reconstruction.view_directions`), NaN where unknown; with it, planes the cameras saw only
    edge-on are dropped (`PlaneOptions.max_view_angle_deg`).
    """
    opts = options or PlaneOptions()
    points = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(points).all(axis=1)
    points = points[finite]
    if view_dirs is not None:
        view_dirs = np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3)
        if len(view_dirs) != len(finite):
            raise ValueError(f"view_dirs has {len(view_dirs)} rows for {len(finite)} points: one direction per point")
        view_dirs = view_dirs[finite]
    n_all = len(points)
    if n_all < max(opts.min_support, 4):
        return PlaneDetection(warnings=[f"only {n_all} points: a plane needs at least {opts.min_support}"])
    rng = np.random.default_rng(opts.seed)
    if n_all > opts.max_detect_points:
        sub_index = np.sort(rng.choice(n_all, opts.max_detect_points, replace=False))
    else:
        sub_index = np.arange(n_all)
    sub = points[sub_index]
    progress(0.05, "estimating normals")
    tree, knn, normals, rms, spacing = _local_pca(sub, opts.k_neighbors)
    check_cancel(should_cancel)
    extent = float(np.linalg.norm(np.ptp(sub, axis=0)))
    if spacing <= 1e-12 * max(extent, 1e-300):
        return PlaneDetection(warnings=["the points are (nearly) all at the same place"])
    threshold = _band(opts, rms, spacing, extent)
    # Minimum support scales with subsampling so a 30-point plane of the full cloud is still seen.
    sub_support = max(6, int(np.ceil(opts.min_support * len(sub) / n_all)))

    progress(0.15, "growing planar regions")
    k = knn.shape[1] - 1
    src = np.repeat(np.arange(len(sub)), k)
    dst = knn[:, 1:].ravel()
    planar = rms < max(2.0 * threshold / 3.0, 1e-12)
    delta = sub[dst] - sub[src]
    keep = (
        planar[src] & planar[dst]
        & (np.abs(np.sum(normals[src] * normals[dst], axis=1)) > np.cos(np.radians(opts.edge_angle_deg)))
        & (np.abs(np.sum(normals[src] * delta, axis=1)) < threshold)
        & (np.abs(np.sum(normals[dst] * delta, axis=1)) < threshold)
    )
    n_regions, region_of = _components(len(sub), src[keep], dst[keep])
    region_sizes = np.bincount(region_of, minlength=n_regions)
    min_seed = max(10, sub_support // 2)
    seeds = [int(r) for r in np.argsort(-region_sizes) if region_sizes[r] >= min_seed]

    owner = np.full(len(sub), -1)
    graph = _Neighbours(len(sub), src, dst)
    found: list[tuple[np.ndarray, float, np.ndarray, float]] = []
    # A region may hold several planes (a 1 cm step can blur into a smooth chain of
    # normals): after each plane taken from it, it is tried again.
    queue = list(seeds)
    while queue and len(found) < opts.max_planes:
        region = queue.pop(0)
        check_cancel(should_cancel)
        progress(0.15 + 0.5 * (1.0 - len(queue) / max(len(seeds), 1)), "testing planar regions")
        members = np.flatnonzero((region_of == region) & (owner < 0))
        if len(members) < min_seed:
            continue
        plane = _grow_plane(sub, normals, owner, members, threshold, graph, rng, opts, sub_support)
        if plane is not None:
            owner[plane[2]] = len(found)
            found.append(plane)
            queue.insert(0, region)

    if np.mean(owner >= 0) < 0.5 or len(sub) < 20_000:
        # Region growing failed on most of the cloud (a sparse, noisy one), or the cloud is sparse
        # enough that a smaller surface (a table top among the floor's and walls' points) has normals
        # too noisy to grow: search what no plane owns.
        progress(0.6, "searching the remaining points")
        found += _msac_planes(sub, owner, knn, normals, found, threshold / 3.0, rng, opts, sub_support,
                              should_cancel)
    progress(0.7, "merging planes")
    found = _merge(sub, found, spacing, opts)
    if found:  # slabs grown by merging past what the search accepted, and pieces of noise
        big = max(range(len(found)), key=lambda i: len(found[i][2]))
        reference = _agreement(normals[found[big][2]], found[big][0])
        found = [f for i, f in enumerate(found) if i == big or not (
            _tilted_slab(normals[f[2]], f[0], [g[0] for j, g in enumerate(found) if j != i], found[big][0])
            or _agreement(normals[f[2]], f[0]) < MIN_RELATIVE_AGREEMENT * reference)]
    check_cancel(should_cancel)
    progress(0.8, "assigning points")
    planes = _assign_all(points, sub_index, found, spacing, opts.min_support)
    warnings = []
    if view_dirs is not None:
        planes, edge_on = _faced_planes(planes, view_dirs, opts.max_view_angle_deg)
        warnings += edge_on
    if not planes:
        warnings.append(f"no plane with at least {opts.min_support} supporting points "
                        f"(band {threshold:.3g} units, {n_all} points)")
    progress(0.95, "labelling planes")
    if up is None:
        up, up_warnings = up_from_planes(planes, points)
        warnings += up_warnings
    if up is not None:
        planes = label_planes(planes, up, threshold)
    else:
        planes = [_orient_towards(p, points.mean(axis=0)) for p in planes]
    progress(1.0, f"{len(planes)} planes")
    return PlaneDetection(planes, warnings, threshold, spacing, up)


def _faced_planes(planes: list, view_dirs: np.ndarray, max_view_angle_deg: float) -> tuple[list, list[str]]:
    """The planes the cameras faced (median angle between their points' sight lines and the normal within
    max_view_angle_deg), and a warning for each one dropped; planes with too few known directions stay."""
    kept, warnings = [], []
    for p in planes:
        cos = np.abs(view_dirs[p.inlier_indices] @ p.normal)
        cos = cos[np.isfinite(cos)]
        angle = float(np.degrees(np.arccos(np.median(cos)))) if len(cos) >= 0.5 * len(p.inlier_indices) else 0.0
        if angle > max_view_angle_deg:
            warnings.append(f"dropped a plane of {len(p.inlier_indices)} points that the cameras saw only edge-on "
                            f"({angle:.0f}° from its normal): depth noise of a far surface along the lines of sight")
        else:
            kept.append(p)
    return kept, warnings


def _band(opts: PlaneOptions, rms: np.ndarray, spacing: float, extent: float) -> float:
    """Inlier band half-width in cloud units: given, given in metres, or 3x the measured noise."""
    if opts.distance_threshold is not None:
        return float(opts.distance_threshold)
    if opts.m_per_unit and opts.distance_threshold_m:
        return float(opts.distance_threshold_m) / float(opts.m_per_unit)
    # On planar patches the local rms is the noise; the lower quartile ignores edges and clutter.
    # For Gaussian noise the quartile of the 9-dof rms sits at ~0.8 sigma.
    sigma = float(np.percentile(rms, 25)) / 0.8
    return max(3.0 * sigma, 0.05 * spacing, 1e-9 * extent)


def _grow_plane(sub, normals, owner, members, threshold, graph: "_Neighbours", rng, opts: PlaneOptions,
                min_points: int):
    """Fit a region, grow it over free connected points of the band, and accept it only if
    it is a plane at that band: (normal, offset, inliers, band) or None.

    A slab cut out of a noisier surface (the far, noisy end of a depth camera's floor)
    has as many connected points just outside the band as inside; then the band is
    doubled (twice at most) so that surface is taken whole, with its own noise.
    """
    cos_normal = np.cos(np.radians(opts.normal_angle_deg))
    free = owner < 0
    band = threshold
    for _ in range(3):
        normal, offset = _msac_plane(sub[members], band, rng)
        inliers = members
        for _ in range(3):
            resid = np.abs(sub @ normal + offset)
            facing = np.abs(normals @ normal) > cos_normal
            grown = graph.connected_to(free & (resid < band) & facing, inliers)
            if len(grown) < 3:
                break
            converged = len(grown) == len(inliers) and np.array_equal(grown, inliers)
            inliers = grown
            normal, offset = fit_plane(sub[inliers])
            if converged:
                break
        if len(inliers) < min_points:
            return None
        resid = np.abs(sub @ normal + offset)
        shell = len(graph.connected_to(free & (resid < 2.0 * band), inliers)) - len(inliers)
        if shell <= 0.25 * len(inliers):
            return (normal, offset, inliers, band) if _is_planar(sub[inliers], normal, offset, band) else None
        band *= 2.0
    return None


def _msac_planes(sub, owner, knn, normals, found, sigma0, rng, opts: PlaneOptions, min_points: int,
                 should_cancel: CancelFn) -> list[tuple[np.ndarray, float, np.ndarray, float]]:
    """Planes the region growing cannot see: sequential MSAC over the points no plane owns.

    Sparse SfM clouds have about as much noise as spacing, so local normals are too
    noisy to grow regions; a global search still finds their planes. Hypotheses are
    triples of k-NN neighbours, plus planes parallel and perpendicular to the planes
    already found (a table top parallel to the floor, walls upright on it). Each plane
    measures its own noise (`_adapt_scale`) and is kept only if it is a peak in point
    density (`_accept`); a plane tilted to every family found so far must also agree with
    its points' own normals (`_tilted_slab`); one that is a slice of a parallel found plane's noise joins that
    plane (`_noise_of`); a few rejected searches in a row end the search. `owner` and `found` are updated in
    place.
    """
    out: list[tuple[np.ndarray, float, np.ndarray, float]] = []
    seedable = owner < 0
    failures = slabs = 0
    while len(found) + len(out) < opts.max_planes and failures < 3:
        check_cancel(should_cancel)
        free = np.flatnonzero(owner < 0)
        seeds = free[seedable[free]]
        if len(free) < min_points or len(seeds) < 3:
            break
        families = [f[0] for f in found + out]
        normal, offset = _msac_hypotheses(sub, free, seeds, knn, families, 3.0 * sigma0, rng)
        normal, offset, inliers, sigma = _adapt_scale(sub, free, normal, offset, sigma0)
        inliers = _accept(sub, free, inliers, normal, offset, sigma, min_points)
        parent = None if inliers is None else _noise_of(sub, owner, found + out, inliers, normal, offset, sigma)
        if parent is not None:  # not a surface of its own, nor a failed search: the points are that plane's
            planes = found if parent < len(found) else out
            k = parent if parent < len(found) else parent - len(found)
            planes[k] = _joined(sub, planes[k], inliers, 3.0 * sigma)
            owner[inliers] = parent
            continue
        largest = max(found + out, key=lambda f: len(f[2]))[0] if families else None
        slab = inliers is not None and _tilted_slab(normals[inliers], normal, families, largest)
        if slab:  # clutter cut at a slant: not a failed search, the surfaces beside it are still there
            inliers, slabs = None, slabs + 1
        if inliers is None:
            failures += 0 if slab and slabs <= 10 else 1
            resid = np.abs(sub[seeds] @ normal + offset)
            seedable[seeds[resid < 3.0 * sigma]] = False  # do not seed that slab again
            continue
        failures = 0
        owner[inliers] = len(found) + len(out)
        out.append((normal, offset, inliers, 3.0 * sigma))
    return out


#: A plane whose points agree with its normal less than this fraction as often as the largest plane's points agree
#: with its own is a piece of noise: real planes of the tracked benchmark clips score 0.8-1.1, spurious ones
#: 0.43-0.56 (a 320 px orbit's 'walls' of points that lie on no surface).
MIN_RELATIVE_AGREEMENT = 0.7


def _agreement(point_normals: np.ndarray, normal: np.ndarray, agree_deg: float = 30.0) -> float:
    """Fraction of points whose own k-NN normal lies within agree_deg of the plane's."""
    return float(np.mean(np.abs(point_normals @ normal) > np.cos(np.radians(agree_deg))))


def _tilted_slab(point_normals: np.ndarray, normal: np.ndarray, families: list[np.ndarray], largest: np.ndarray,
                 family_deg: float = 10.0, agree_deg: float = 30.0, min_agree: float = 0.75) -> bool:
    """A plane parallel to no plane found and not perpendicular to the largest one (the floor or the main
    wall), whose points' own k-NN normals mostly disagree with it: a slab cut through clutter (an object's
    foot and the table round it), not a sloping surface. On the benchmark clips 0.83-0.99 of a real plane's
    points agree with it within agree_deg, 0.06-0.63 of such a slab's."""
    if not families:
        return False
    if np.any(np.abs(np.asarray(families) @ normal) > np.cos(np.radians(family_deg))):
        return False
    if abs(float(largest @ normal)) < np.sin(np.radians(family_deg)):
        return False
    return _agreement(point_normals, normal, agree_deg) < min_agree


def _msac_hypotheses(sub, free, seeds, knn, families, threshold, rng, count=600, max_score_points=4000):
    """Best plane over the free points under a truncated-quadratic cost (MSAC)."""
    k = knn.shape[1] - 1
    a = rng.choice(seeds, count)
    pick = np.stack([rng.choice(np.arange(1, k + 1), 2, replace=False) for _ in range(count)])
    b, c = knn[a, pick[:, 0]], knn[a, pick[:, 1]]
    normals = [np.cross(sub[b] - sub[a], sub[c] - sub[a])]
    points = [sub[a]]
    for fam in families:  # parallel (1 point) and perpendicular (2 points) to a found plane
        m = max(count // (4 * max(len(families), 1)), 16)
        p, q = rng.choice(seeds, m), rng.choice(seeds, m)
        normals += [np.repeat(fam[None], m, axis=0), np.cross(fam, sub[q] - sub[p])]
        points += [sub[p], sub[p]]
    normals, points = np.concatenate(normals), np.concatenate(points)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12 * max(float(np.abs(sub).max()), 1e-300) ** 2
    normals, points = normals[ok] / norm[ok, None], points[ok]
    offsets = -np.sum(normals * points, axis=1)
    score_on = free if len(free) <= max_score_points else rng.choice(free, max_score_points, replace=False)
    resid = np.abs(sub[score_on] @ normals.T + offsets)
    best = int(np.argmin(np.minimum(resid, threshold).__pow__(2).sum(axis=0)))
    return normals[best], float(offsets[best])


def _adapt_scale(sub, free, normal, offset, sigma0, iterations=12):
    """Refit a plane and measure its own noise: (normal, offset, inliers within 3 sigma, sigma).

    The residuals within a window of 10 sigma0 are modelled as the plane's Gaussian plus a
    uniform background (clutter, objects, other surfaces crossing it) and fitted by EM,
    so the background does not inflate sigma the way a median of the band would; the
    plane is refitted (robustly) to the points within 3 sigma. Sigma stays within
    [sigma0 / 2, 3 sigma0].
    """
    sigma, window = sigma0, 10.0 * sigma0
    for _ in range(iterations):
        resid = sub[free] @ normal + offset
        near = np.abs(resid) < window
        r = resid[near]
        if len(r) < 3:
            break
        inlier_frac = 0.5
        for _ in range(20):  # EM for the Gaussian + uniform mixture
            gauss = inlier_frac * np.exp(-0.5 * (r / sigma) ** 2) / (np.sqrt(2 * np.pi) * sigma)
            resp = gauss / (gauss + (1.0 - inlier_frac) / (2.0 * window))
            inlier_frac = float(np.clip(resp.mean(), 1e-3, 1.0 - 1e-3))
            sigma = float(np.clip(np.sqrt((resp * r**2).sum() / max(resp.sum(), 1e-12)), 0.5 * sigma0, 3.0 * sigma0))
        inliers = free[np.abs(resid) < 3.0 * sigma]
        if len(inliers) < 3:
            break
        new_normal, new_offset = robust_fit_plane(sub[inliers])
        moved = abs(new_normal @ normal) < 1.0 - 1e-9 or abs(new_offset - offset) > 0.01 * sigma
        normal, offset = new_normal, new_offset
        if not moved:
            break
    resid = sub[free] @ normal + offset
    return normal, offset, free[np.abs(resid) < 3.0 * sigma], sigma


def _accept(sub, free, inliers, normal, offset, sigma, min_points):
    """The spatially coherent part of an MSAC plane's inliers if it is a real surface, else None.

    Coherent: connected in the plane at a few times the inliers' own spacing (strays of
    other surfaces that cross the band fall away, and they must not be the bulk), each piece
    wider than the band. Real: enough points, a density
    peak (few free points in the shell 3-6 sigma off the plane next to the inliers:
    a slab cut through clutter or a curved surface has as many), and planar.
    """
    if len(inliers) < min_points:
        return None
    pts = sub[inliers]
    uv = pts @ _plane_basis(normal).T
    tree = cKDTree(uv)
    nn, _ = tree.query(uv, k=min(5, len(uv)))
    link = 3.0 * float(np.median(nn[:, -1]))
    pairs = tree.query_pairs(link, output_type="ndarray")
    n_comp, comp = _components(len(uv), pairs[:, 0], pairs[:, 1])
    sizes = np.bincount(comp, minlength=n_comp)
    # A piece narrower than the band is a line (a table leg, an edge) that happens to lie in the plane.
    wide = np.array([sizes[c] >= 3 and np.sqrt(max(0.0, np.linalg.eigvalsh(np.cov(uv[comp == c].T))[0])) >= 3.0 * sigma
                     for c in range(n_comp)])
    sizes = np.where(wide, sizes, 0)
    if sizes.max() < min_points:
        return None
    keep = sizes[comp] >= max(min_points, 0.2 * sizes.max())
    if keep.sum() < 0.6 * len(inliers):
        return None  # mostly strays: a slab through clutter, not a surface
    inliers, pts = inliers[keep], pts[keep]
    if _crowded_shell(sub, free, pts, normal, offset, sigma, link) > 0.5 * len(inliers):
        return None
    return inliers if _is_planar(pts, normal, offset, 3.0 * sigma) else None


def _crowded_shell(sub, candidates, pts, normal, offset, sigma, link) -> int:
    """How many of `candidates` lie in the shell 3-6 sigma off the plane next to its points `pts` (within link):
    more than half as many as `pts`, and the plane is no peak in point density."""
    resid = np.abs(sub[candidates] @ normal + offset)
    shell = candidates[(resid >= 3.0 * sigma) & (resid < 6.0 * sigma)]
    if not len(shell):
        return 0
    gap, _ = cKDTree(pts).query(sub[shell], k=1, distance_upper_bound=link)
    return int(np.isfinite(gap).sum())


#: Planes within this angle of each other count as parallel for `_noise_of`.
PARALLEL_DEG = 10.0


def _noise_of(sub, owner, planes, inliers, normal, offset, sigma) -> int | None:
    """The found plane (index into `planes`) whose noise an accepted plane is a slice of, or None: a parallel
    plane whose own points crowd its shell. A noisy wall's points 3-5 cm in front of it made a second 'wall',
    and a table's under- and overshoots two tilted 'tables' (demo_640d's image-only cloud in the phone's
    world: 7 planes for 4); a real surface near a parallel one (a mat 1 cm over a floor seen at 1 mm noise)
    has an empty shell."""
    pts = sub[inliers]
    uv = pts @ _plane_basis(normal).T
    link = 3.0 * float(np.median(cKDTree(uv).query(uv, k=min(5, len(uv)))[0][:, -1]))
    best, most = None, 0.5 * len(inliers)
    for i, plane in enumerate(planes):
        if abs(float(plane[0] @ normal)) > np.cos(np.radians(PARALLEL_DEG)):
            crowd = _crowded_shell(sub, np.flatnonzero(owner == i), pts, normal, offset, sigma, link)
            if crowd > most:
                best, most = i, crowd
    return best


def _joined(sub, plane, inliers, band):
    """`plane` with a slice of its own noise joined: refitted on both, its band wide enough for both, as `_merge`
    joins two pieces of one surface."""
    _, _, own, own_band = plane
    both = np.concatenate([own, inliers])
    normal, offset = fit_plane(sub[both])
    return normal, offset, both, max(own_band, band)


def _components(n: int, src: np.ndarray, dst: np.ndarray) -> tuple[int, np.ndarray]:
    graph = coo_matrix((np.ones(len(src), dtype=np.int8), (src, dst)), shape=(n, n)).tocsr()
    return connected_components(graph, directed=False)


class _Neighbours:
    """The k-NN graph's edges both ways (CSR), for breadth-first growth from a core.

    Growing walks only the region it reaches; labelling the components of the whole band instead cost
    a pass over every edge per call, most of the detection time on a 300k-point depth cloud.
    """

    def __init__(self, n: int, src: np.ndarray, dst: np.ndarray):
        a, b = np.concatenate([src, dst]), np.concatenate([dst, src])
        order = np.argsort(a, kind="stable")
        self.indptr = np.searchsorted(a[order], np.arange(n + 1))
        self.indices = b[order]

    def connected_to(self, band: np.ndarray, core: np.ndarray) -> np.ndarray:
        """Points of `band` linked through k-NN edges inside the band to any point of `core` (sorted)."""
        reached = np.zeros(len(band), dtype=bool)
        slot = np.empty(len(band), dtype=np.int64)
        frontier = np.unique(core[band[core]])
        reached[frontier] = True
        while len(frontier):
            starts = self.indptr[frontier]
            counts = self.indptr[frontier + 1] - starts
            ends = np.cumsum(counts)
            nb = self.indices[np.repeat(starts - ends + counts, counts) + np.arange(ends[-1])]
            nb = nb[band[nb] & ~reached[nb]]
            order = np.arange(len(nb))
            slot[nb] = order  # one copy of each point reached twice in this step: the one whose slot stuck
            frontier = nb[slot[nb] == order]
            reached[frontier] = True
        return np.flatnonzero(reached)


MAX_BULGE = 0.7  # of the band, at the 90th percentile of the quadratic part of a plane's residuals


def _is_planar(points: np.ndarray, normal: np.ndarray, offset: float, threshold: float) -> bool:
    """Reject caps of curved surfaces and thin strips along edges.

    Curved caps: their residuals fill the band instead of crowding at 0.
    Residuals of a real plane are noise (rms about a third of the band); a cap of a
    sphere or cylinder bulges by up to the whole band, so its rms is ~0.5 of it or more.
    A quadratic fit in the plane's frame tells the bulge from noise. A tracked plane may
    bend a little itself (walk_960's table: 0.6 of the band), so the bulge may reach
    MAX_BULGE of the band, still well short of a cap's.
    """
    basis = _plane_basis(normal)
    uv = (points - points.mean(axis=0)) @ basis.T
    r = points @ normal + offset
    scale = max(float(np.abs(uv).max()), 1e-300)
    x, y = uv[:, 0] / scale, uv[:, 1] / scale
    design = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)
    coef, *_ = np.linalg.lstsq(design, r, rcond=None)
    bulge = np.abs(design[:, 3:] @ coef[3:])
    # A strip narrower than a few bands is an edge (a crease or a rim), not a surface.
    width = float(np.sqrt(np.linalg.eigvalsh(np.cov(uv.T))[0]))
    return (float(np.sqrt(np.mean(r**2))) < 0.5 * threshold and float(np.percentile(bulge, 90)) < MAX_BULGE * threshold
            and width >= threshold)


def _merge(sub, found, spacing, opts: PlaneOptions):
    """Join planes that are one surface: parallel, touching, and either both inside the band of the plane fitted
    to the two, or less than 1.5 bands apart (a tracked floor bends by about a band, and the points just beyond
    one piece's band form a second, parallel 'plane' next to it; a mat a few bands over the floor stays a plane
    of its own)."""
    cos_merge = np.cos(np.radians(opts.merge_angle_deg))
    found = list(found)
    merged = True
    while merged:
        merged = False
        for a in range(len(found)):
            for b in range(a + 1, len(found)):
                na, oa, ia, band_a = found[a]
                nb, ob, ib, band_b = found[b]
                if abs(na @ nb) < cos_merge:
                    continue
                band = max(band_a, band_b)
                normal, offset = fit_plane(sub[np.concatenate([ia, ib])])
                separation = max(abs(np.median(sub[ib] @ na + oa)), abs(np.median(sub[ia] @ nb + ob)))
                # pieces further apart must each lie in the joint band (a mat 1 cm over the floor does not)
                if separation > 1.5 * band and min(np.mean(np.abs(sub[ia] @ normal + offset) < band),
                                                   np.mean(np.abs(sub[ib] @ normal + offset) < band)) < 0.9:
                    continue
                gap, _ = cKDTree(sub[ia]).query(sub[ib], k=1, distance_upper_bound=4.0 * spacing)
                if not np.isfinite(gap).any():
                    continue
                found[a] = (normal, offset, np.concatenate([ia, ib]), band)
                del found[b]
                merged = True
                break
            if merged:
                break
    return found


def _assign_all(points, sub_index, found, spacing, min_support) -> list[Plane]:
    """Give every point of the full cloud to the closest plane whose band and neighbourhood it is in."""
    n = len(points)
    best_resid = np.full(n, np.inf)
    owner = np.full(n, -1)
    for pid, (normal, offset, inliers, band) in enumerate(found):
        resid = np.abs(points @ normal + offset) / band  # in bands, so noisier planes compete fairly
        cand = np.flatnonzero(resid < 1.0)
        core_tree = cKDTree(points[sub_index[inliers]])
        near, _ = core_tree.query(points[cand], k=1, distance_upper_bound=2.0 * spacing, workers=-1)
        cand = cand[np.isfinite(near)]
        better = resid[cand] < best_resid[cand]
        owner[cand[better]] = pid
        best_resid[cand[better]] = resid[cand[better]]
    planes = []
    for pid, (_, _, _, band) in enumerate(found):
        idx = np.flatnonzero(owner == pid)
        if len(idx) < min_support:
            continue
        normal, offset = robust_fit_plane(points[idx])
        if not _is_planar(points[idx], normal, offset, band):
            continue
        polygon, area = plane_outline(points[idx], normal, offset)
        planes.append(Plane(normal, offset, idx, polygon, area))
    planes.sort(key=lambda p: -len(p.inlier_indices))
    return planes


# --- orientation of normals and labels --------------------------------------------------------

def flip_plane(plane: Plane) -> Plane:
    """The same plane with its normal reversed (outline order reversed to stay counter-clockwise)."""
    return replace(plane, normal=-plane.normal, offset=-plane.offset, polygon=plane.polygon[::-1].copy())


def _orient_towards(plane: Plane, point: np.ndarray) -> Plane:
    return flip_plane(plane) if plane.normal @ point + plane.offset < 0 else plane


def plane_height(plane: Plane, up: np.ndarray) -> float:
    """Height along `up` of the plane's outline centre."""
    return float(np.mean(plane.polygon @ up)) if len(plane.polygon) else float(-plane.offset * (plane.normal @ up))


def label_planes(planes, up, threshold: float = 0.0, angle_deg: float = 10.0) -> list[Plane]:
    """Label planes from an up vector: floor = lowest large horizontal, table = horizontal above it,
    wall = vertical, other = the rest. Horizontal normals are turned to point up; the others
    towards the middle of the horizontal planes (into the room).

    Large means a fifth of the biggest horizontal plane's area and of its inlier count: a few stray
    points under the floor, spread wide, span a big outline but are no floor.
    """
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    sin_tol = np.sin(np.radians(angle_deg))
    horizontal = [i for i, p in enumerate(planes) if np.linalg.norm(np.cross(p.normal, up)) < sin_tol]
    out = [flip_plane(p) if i in horizontal and p.normal @ up < 0 else p for i, p in enumerate(planes)]
    labels = ["wall" if abs(p.normal @ up) < sin_tol else "other" for p in out]
    if horizontal:
        biggest = max(out[i].area_m2 for i in horizontal)
        most = max(len(out[i].inlier_indices) for i in horizontal)
        large = [i for i in horizontal if out[i].area_m2 >= 0.2 * biggest
                 and len(out[i].inlier_indices) >= 0.2 * most] or horizontal
        floor = min(large, key=lambda i: plane_height(out[i], up))
        floor_h = plane_height(out[floor], up)
        for i in horizontal:
            if i == floor:
                labels[i] = "floor"
            elif plane_height(out[i], up) > floor_h + max(threshold, 1e-12):
                labels[i] = "table"
        inside = np.mean([out[i].polygon.mean(axis=0) for i in horizontal], axis=0)
    else:
        inside = np.mean([p.polygon.mean(axis=0) for p in out], axis=0) if out else np.zeros(3)
    return [replace(p if i in horizontal else _orient_towards(p, inside), label=labels[i])
            for i, p in enumerate(out)]


def up_from_planes(planes, points_xyz) -> tuple[np.ndarray | None, list[str]]:
    """Guess up with nothing but the planes: the normal of the plane family (parallel planes) with
    the most inliers, signed so that the bulk of the cloud lies above that family's lowest plane.

    Inliers, not outline areas: a sparse tracked plane's outline grows with its stray points, and the floor
    with the table tops on it carries the most measured surface in a room.
    """
    if not planes:
        return None, []
    cos_family = np.cos(np.radians(10.0))
    families: list[list[int]] = []
    for i in np.argsort([-p.area_m2 for p in planes]):
        for fam in families:
            if abs(planes[fam[0]].normal @ planes[i].normal) > cos_family:
                fam.append(int(i))
                break
        else:
            families.append([int(i)])
    best = max(families, key=lambda fam: (sum(len(planes[i].inlier_indices) for i in fam), len(fam)))
    ref = planes[best[0]].normal
    weights = np.array([planes[i].area_m2 for i in best])
    signed = np.array([planes[i].normal * np.sign(planes[i].normal @ ref) for i in best])
    up = (weights[:, None] * signed).sum(axis=0)
    up /= np.linalg.norm(up)
    heights = np.asarray(points_xyz) @ up
    plane_h = [plane_height(planes[i], up) for i in best]
    above = np.mean(heights >= min(plane_h) - 1e-9 * np.ptp(heights))
    below = np.mean(heights <= max(plane_h) + 1e-9 * np.ptp(heights))
    if below > above:
        up = -up
    warnings = ["up guessed from the planes alone (largest family of parallel planes)"]
    return up, warnings


def planes_to_json(points_path) -> dict:
    """`ar-scene planes POINTS`: detect planes in a .ply/.pcd file and report them."""
    from .pointio import read_points

    points, _ = read_points(points_path)
    result = detect_planes(points)
    return {
        "planes": [p.to_report() for p in result],
        "up": None if result.up is None else [float(v) for v in result.up],
        "warnings": result.warnings,
    }
