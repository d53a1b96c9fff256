"""Points not explained by planes, grouped into object clusters, each with the support plane it rests on.

Everything is scale-free (tolerances come from the planes' own inlier spread and the cloud's point spacing),
so the same code runs on metric clouds and on SfM clouds of unknown scale.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


#: Support residue (`is_support_residue`): the median and 95th-percentile heights above the plane in plane
#: tolerances, and the least width over that top height.
RESIDUE_MEDIAN, RESIDUE_TOP, RESIDUE_ASPECT = 2.0, 4.0, 10.0


@dataclass
class SupportPlane:
    normal: np.ndarray  # unit, pointing up (normal · up > 0)
    offset: float  # normal · x + offset = 0
    tolerance: float  # points closer than this belong to the plane (scene units)
    label: str = ""
    footprint: tuple[np.ndarray, np.ndarray] | None = None  # bounding box (lo, hi) of its inliers
    object_face: bool = False  # a flat face of an object (its points stay object points)

    def height(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset

    def world_from_plane(self, near: np.ndarray) -> np.ndarray:
        """Frame with z along the normal and its origin on the plane below `near`."""
        n = self.normal
        x = np.cross([0.0, 1.0, 0.0], n) if abs(n[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], n)
        x /= np.linalg.norm(x)
        tf = np.eye(4)
        tf[:3, 0], tf[:3, 1], tf[:3, 2] = x, np.cross(n, x), n
        tf[:3, 3] = near - self.height(near[None])[0] * n
        return tf


@dataclass
class Cluster:
    indices: np.ndarray  # into the caller's points
    support: SupportPlane | None


def box_corners(lo, hi) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box from `lo` to `hi`."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _plane_tolerance(points: np.ndarray, normal: np.ndarray, offset: float, inliers, footprint,
                     metric: bool, remeasure: bool) -> float:
    """Three robust sigmas of the distances of the points on the plane (clamped to 2 mm–1.5 cm on metric clouds).

    The plane's inliers give the band. With `remeasure` (support planes: densified points are added above
    them after detection, and are noisier than long sparse tracks) the points just below the plane within its
    footprint give it again, up to twice as wide, so that densified points on the surface count on it rather
    than forming a slab of object points. Only the side below a support measures it: nothing stands there,
    while the bottoms of the objects on it would widen the band from above."""
    idx = np.asarray(inliers if inliers is not None else [], dtype=np.int64)
    if len(idx) >= 10:
        tol = 3.0 * 1.4826 * float(np.median(np.abs(points[idx] @ normal + offset)))
        if remeasure and footprint is not None:
            lo, hi = footprint
            d = points @ normal + offset
            below = (d < 0) & (d >= -2.0 * tol) & np.all((points >= lo - tol) & (points <= hi + tol), axis=1)
            if below.sum() > len(idx) // 2:
                tol = float(np.clip(3.0 * 1.4826 * np.median(-d[below]), tol, 2.0 * tol))
    else:
        tol = 0.003 if metric else 0.0
    return float(np.clip(tol, 0.002, 0.015)) if metric else tol


def prepare_planes(points: np.ndarray, planes: list, up: np.ndarray, metric: bool, max_tilt_deg: float = 25.0):
    """(all planes as SupportPlane, the horizontal ones) with normals turned upwards."""
    all_planes, horizontal, is_horizontal = [], [], []
    for p in planes:
        n = np.asarray(p.normal, dtype=np.float64)
        norm = np.linalg.norm(n)
        n, d = n / norm, float(p.offset) / norm
        if n @ up < 0:
            n, d = -n, -d
        inliers = getattr(p, "inlier_indices", None)
        footprint = None
        if inliers is not None and len(inliers):
            footprint = (points[inliers].min(axis=0), points[inliers].max(axis=0))
        flat = bool(n @ up >= np.cos(np.radians(max_tilt_deg)))
        sp = SupportPlane(n, d, _plane_tolerance(points, n, d, inliers, footprint, metric, remeasure=flat),
                          str(getattr(p, "label", "")), footprint)
        all_planes.append(sp)
        is_horizontal.append(flat)
    faces = object_faces(all_planes, is_horizontal, up)
    for sp, flat, face in zip(all_planes, is_horizontal, faces):
        sp.object_face = face
        if flat and not face:
            horizontal.append(sp)
    return all_planes, horizontal


def object_faces(planes: list[SupportPlane], is_horizontal: list[bool], up: np.ndarray,
                 max_size: float = 0.35) -> list[bool]:
    """Which planes are a flat face of an object standing on a support (a box's top or side) rather than a
    surface of the room: the plane lies over a horizontal support's footprint, above it, and is object-sized —
    its width and its top's height above the support under `max_size` of the support's width; a horizontal
    face also stands higher above the support than it is wide (a table top over the floor is wider than it is
    high; a box top is not). Ratios only, so it holds before the scene has a metric scale."""
    up = np.asarray(up, float)
    horiz_axes = np.linalg.svd(np.eye(3) - np.outer(up, up))[0][:, :2]

    def width(sp) -> float:
        if sp.footprint is None:
            return float("nan")
        return float(np.ptp(box_corners(*sp.footprint) @ horiz_axes, axis=0).max())

    widths = [width(sp) for sp in planes]
    faces = []
    for j, p in enumerate(planes):
        face = False
        for k, s in enumerate(planes):
            if k == j or not is_horizontal[k] or p.footprint is None or s.footprint is None:
                continue
            w_s, w_p = widths[k], widths[j]
            margin = 0.05 * w_s
            inside = np.all(p.footprint[0][:2] >= s.footprint[0][:2] - margin) and \
                np.all(p.footprint[1][:2] <= s.footprint[1][:2] + margin)
            corners = np.array([p.footprint[0], p.footprint[1]])
            low, top = float(s.height(corners).min()), float(s.height(corners).max())
            if not inside or low < -3.0 * s.tolerance or w_p > max_size * w_s or top > max_size * w_s:
                continue
            if is_horizontal[j] and top <= w_p:
                continue
            face = True
            break
        faces.append(face)
    return faces


def object_candidates(points: np.ndarray, planes: list, all_planes: list[SupportPlane]) -> np.ndarray:
    """Indices of points that are no plane's inliers and not on any plane where the plane is (within its
    inliers' bounding box grown by its band: a small plane, such as a table's side, does not cut a slab
    through the objects beyond its edge)."""
    keep = np.ones(len(points), dtype=bool)
    for p, sp in zip(planes, all_planes):
        if sp.object_face:
            continue
        idx = np.asarray(getattr(p, "inlier_indices", None) if getattr(p, "inlier_indices", None) is not None else [],
                         dtype=np.int64)
        keep[idx] = False
        on = np.abs(sp.height(points)) <= sp.tolerance
        if sp.footprint is not None:
            lo, hi = sp.footprint
            on &= np.all((points >= lo - sp.tolerance) & (points <= hi + sp.tolerance), axis=1)
        keep &= ~on
    return np.flatnonzero(keep)


def cluster_radius(points: np.ndarray, metric: bool) -> float:
    """Linking distance: 3× the median distance to the 3rd neighbour (1–4 cm on metric clouds)."""
    if len(points) < 5:
        return 0.02 if metric else 1.0
    d, _ = cKDTree(points).query(points, k=4)
    r = 3.0 * float(np.median(d[:, 3]))
    return float(np.clip(r, 0.01, 0.04)) if metric else r


def euclidean_clusters(points: np.ndarray, radius: float, min_points: int) -> list[np.ndarray]:
    """Connected components of the radius graph, largest first (positions into `points`)."""
    if len(points) == 0:
        return []
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    big = np.flatnonzero(np.bincount(labels) >= min_points)  # stray points make many tiny components
    return sorted((np.flatnonzero(labels == k) for k in big), key=len, reverse=True)


def find_support(cluster_points: np.ndarray, horizontal: list[SupportPlane]) -> SupportPlane | None:
    """The horizontal plane the cluster rests on: its lowest points are just above it."""
    best, best_gap = None, np.inf
    for sp in horizontal:
        h = sp.height(cluster_points)
        low, mid = np.percentile(h, 3), np.median(h)
        if mid <= 0:
            continue
        gap = abs(low)
        # Resting means the bottom is within a fraction of the cluster's own height above the plane.
        if low > -3.0 * sp.tolerance and low < 0.25 * (np.percentile(h, 97) - low) + 3.0 * sp.tolerance and gap < best_gap:
            best, best_gap = sp, gap
    return best


def object_points(points: np.ndarray, planes: list, up: np.ndarray, metric: bool):
    """(indices of the points that may belong to objects, all planes, the horizontal ones)."""
    all_planes, horizontal = prepare_planes(points, planes, up, metric)
    cand = object_candidates(points, planes, all_planes)
    # Points under the lowest horizontal plane are noise (or the other side of the floor).
    if horizontal and len(cand):
        lowest = min(horizontal, key=lambda sp: -sp.offset)
        cand = cand[lowest.height(points[cand]) > 0]
    return cand, all_planes, horizontal


class ClusterList(list):
    """The clusters (a plain list of `Cluster`) plus what they were cut from: `candidates`, the indices of every
    point that may belong to an object (clustered or not), and `link`, the linking distance used."""

    def __init__(self, clusters=(), candidates=None, link: float = 0.0):
        super().__init__(clusters)
        self.candidates = np.zeros(0, np.int64) if candidates is None else candidates
        self.link = float(link)


def find_clusters(points: np.ndarray, planes: list, up: np.ndarray, metric: bool, min_points: int) -> ClusterList:
    cand, _, horizontal = object_points(points, planes, up, metric)
    if len(cand) == 0:
        return ClusterList(candidates=cand)
    sub = points[cand]
    radius = cluster_radius(sub, metric)
    clusters = ClusterList(candidates=cand, link=radius)
    for g in euclidean_clusters(sub, radius, min_points):
        support = find_support(sub[g], horizontal)
        parts = ([Cluster(cand[g], support)] if support is not None and not _cuts_through(sub[g], support, horizontal)
                 else _split_by_support(cand[g], points, horizontal, radius, min_points, support))
        clusters += [c for c in parts if c.support is None or not is_support_residue(points[c.indices], c.support)]
    return clusters


def is_support_residue(cluster_points: np.ndarray, support: SupportPlane) -> bool:
    """Whether a cluster is a patch of its support's own surface rather than an object: hugging the plane
    (half its points within RESIDUE_MEDIAN tolerances of it, nearly all within RESIDUE_TOP) and RESIDUE_ASPECT
    times as wide as it is high. A plane fitted a little tilted over a wide table leaves such a slab, a few
    millimetres up over much of the table (orbit_960: 455 points, 77 × 20 cm); made an unknown object, its
    holdout would cut the feet off virtual objects standing there. A real object that thin hides nothing."""
    height = support.height(cluster_points)
    top = float(np.percentile(height, 95))
    if np.median(height) > RESIDUE_MEDIAN * support.tolerance or top > RESIDUE_TOP * support.tolerance:
        return False
    axes = support.world_from_plane(cluster_points[0])[:3, :2]
    uv = cluster_points @ axes
    width = float(np.max(np.percentile(uv, 95, axis=0) - np.percentile(uv, 5, axis=0)))
    return width >= RESIDUE_ASPECT * max(top, 1e-12)


def cluster_boxes(points: np.ndarray, planes: list, up: np.ndarray, metric: bool, min_points: int,
                  max_boxes: int = 12) -> list[tuple[np.ndarray, np.ndarray]]:
    """Axis-aligned boxes (lo, hi) around the largest clusters that rest on a support, over their points above
    the support's band (1st–99th percentiles): where a second, finer densification pays."""
    boxes = []
    for c in find_clusters(points, planes, up, metric, min_points):
        if c.support is None:
            continue
        p = points[c.indices]
        p = p[c.support.height(p) > c.support.tolerance]
        if len(p) >= min_points:
            lo, hi = np.percentile(p, [1, 99], axis=0)
            boxes.append((lo, hi))
    return sorted(boxes, key=lambda b: -float(np.prod(b[1] - b[0])))[:max_boxes]


def _cuts_through(cluster_points: np.ndarray, support: SupportPlane, horizontal: list[SupportPlane]) -> bool:
    """Whether another horizontal plane lies inside the cluster, above its support and below its top, within
    the plane's footprint: a table standing on the floor with objects on its top is one cluster until the
    table top separates them."""
    top = float(np.percentile(support.height(cluster_points), 97))
    for sp in horizontal:
        if sp is support or sp.footprint is None:
            continue
        lift = support.offset - sp.offset  # height of sp above the support (normals up)
        if not 0.0 < lift < top:
            continue
        lo, hi = sp.footprint
        inside = np.all((cluster_points[:, :2] >= lo[:2]) & (cluster_points[:, :2] <= hi[:2]), axis=1)
        if np.sum(inside & (sp.height(cluster_points) > sp.tolerance)) >= 10:
            return True
    return False


def _split_by_support(indices: np.ndarray, points: np.ndarray, horizontal: list[SupportPlane], radius: float,
                      min_points: int, rest_support: SupportPlane | None = None) -> list[Cluster]:
    """A cluster may be objects on a table joined to the table's own edge and legs below its top: the points
    above each plane's footprint are clustered again on their own, highest plane first; what is left stays one
    cluster (on `rest_support`, the plane the whole cluster rested on, if any)."""
    out, left = [], indices
    for sp in sorted(horizontal, key=lambda p: p.offset):  # highest first (normal up: offset = −height)
        if sp.footprint is None or not len(left):
            continue
        lo, hi = sp.footprint
        p = points[left]
        inside = np.all((p[:, :2] >= lo[:2] - radius) & (p[:, :2] <= hi[:2] + radius), axis=1)
        above = np.flatnonzero((sp.height(p) > sp.tolerance) & inside)
        taken = np.zeros(len(left), bool)
        for g in euclidean_clusters(p[above], radius, min_points):
            members = above[g]
            if find_support(p[members], [sp]) is sp:
                out.append(Cluster(left[members], sp))
                taken[members] = True
        left = left[~taken]
    if len(left) >= min_points:
        out.append(Cluster(left, rest_support))
    return out
