"""Closed holdout meshes for the real things that hide virtual objects: planes, fitted gallery objects and
unknown objects seen only as a point cluster.

Every mesh is watertight with outward normals, in world metres: a renderer's holdout needs a solid, and the same
meshes serve as passive rigid bodies. Planes become thin slabs behind their surface; an unknown object resting on a
support plane becomes a height field over its footprint, closed down to the plane (its far side is never seen, so
the column under the top surface is the honest guess); without a support plane it becomes the convex hull.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh
from scipy import ndimage, stats
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .polygon import signed_area


@dataclass
class OccluderMesh:
    name: str
    kind: str  # "gallery" | "plane" | "unknown"
    vertices: np.ndarray  # (V, 3) float64, world metres
    faces: np.ndarray  # (F, 3) int, counter-clockwise seen from outside
    source: dict = field(default_factory=dict)
    dilation_m: float = 0.0

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def is_closed(self) -> bool:
        """Watertight, consistently wound and enclosing a positive volume (normals point out)."""
        mesh = self.to_trimesh()
        return bool(len(self.faces) >= 4 and mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)

    def to_report(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "vertices": int(len(self.vertices)),
            "faces": int(len(self.faces)),
            "closed": self.is_closed(),
            "dilation_mm": float(self.dilation_m * 1000.0),
            "source": dict(self.source),
        }


# ------------------------------------------------------------------ planes

def plane_basis(normal: np.ndarray) -> np.ndarray:
    """(2, 3) rows u, v with u × v = normal, so counter-clockwise in (u, v) is counter-clockwise about the normal."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    seed = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(seed, n)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(n, u)])


def _cross2(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def clean_polygon(xy: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the vertices left after dropping repeats and corners that deviate less than `tolerance`
    from the line through their neighbours (they would make zero-area ears)."""
    keep = list(range(len(xy)))
    changed = True
    while changed and len(keep) > 3:
        changed = False
        for k in range(len(keep)):
            a, b, c = xy[keep[k - 1]], xy[keep[k]], xy[keep[(k + 1) % len(keep)]]
            base = np.linalg.norm(c - a)
            if np.linalg.norm(b - a) <= tolerance or abs(_cross2(a, b, c)) <= tolerance * max(base, tolerance):
                del keep[k]
                changed = True
                break
    return np.array(keep, dtype=np.int64)


def triangulate_polygon(xy: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon (concave allowed), (P-2, 3) indices, counter-clockwise.

    Uses every vertex exactly once, so a slab built from it is closed even when the outline touches itself
    (then the least-bad corner is clipped when no clean ear is left).
    """
    xy = np.asarray(xy, dtype=np.float64)
    order = list(range(len(xy)))
    if signed_area(xy) < 0:
        order.reverse()
    triangles = []
    while len(order) > 3:
        m = len(order)
        best, best_cross = None, -np.inf
        for k in range(m):
            i, j, l = order[k - 1], order[k], order[(k + 1) % m]
            cross = _cross2(xy[i], xy[j], xy[l])
            if cross <= 0.0:
                continue
            if cross > best_cross:
                best, best_cross = k, cross
            tri = xy[[i, j, l]]
            others = [o for o in order if o not in (i, j, l)]
            if not others or not _points_in_triangle(xy[others], tri).any():
                best = k
                break
        if best is None:  # no convex corner (degenerate outline): clip anywhere to keep the topology
            best = 0
        triangles.append([order[best - 1], order[best], order[(best + 1) % m]])
        del order[best]
    triangles.append(order)
    return np.array(triangles, dtype=np.int64)


def _points_in_triangle(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Points inside or on a counter-clockwise triangle (on the boundary counts, so touching outlines stay valid
    only when the ear really is empty)."""
    a, b, c = tri
    d1 = (b[0] - a[0]) * (points[:, 1] - a[1]) - (b[1] - a[1]) * (points[:, 0] - a[0])
    d2 = (c[0] - b[0]) * (points[:, 1] - b[1]) - (c[1] - b[1]) * (points[:, 0] - b[0])
    d3 = (a[0] - c[0]) * (points[:, 1] - c[1]) - (a[1] - c[1]) * (points[:, 0] - c[0])
    return (d1 >= 0) & (d2 >= 0) & (d3 >= 0)


def _prism(xy: np.ndarray, top: np.ndarray, bottom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed prism over a counter-clockwise outline: `top` and `bottom` (P, 3) are the outline's two copies."""
    p = len(xy)
    tris = triangulate_polygon(xy)
    ring = np.arange(p)
    nxt = np.roll(ring, -1)
    sides = np.concatenate([np.stack([ring + p, nxt + p, nxt], 1), np.stack([ring + p, nxt, ring], 1)])
    faces = np.concatenate([tris, tris[:, ::-1] + p, sides])
    return np.concatenate([top, bottom]), faces


def plane_occluder(polygon: np.ndarray, normal: np.ndarray, thickness_m: float = 0.02,
                   name: str = "plane") -> OccluderMesh:
    """Closed slab whose front face is the plane's outline and which extends `thickness_m` behind it.

    `normal` points to the free side (up for floors and tables, into the room for walls), so virtual objects
    resting on or leaning against the plane touch the slab's front face and never sink into a gap.
    """
    polygon = np.asarray(polygon, dtype=np.float64)
    normal = np.asarray(normal, dtype=np.float64)
    normal = normal / np.linalg.norm(normal)
    if len(polygon) < 3 or thickness_m <= 0:
        raise ValueError("a plane occluder needs an outline of at least 3 points and a positive thickness")
    basis = plane_basis(normal)
    height = float(np.mean(polygon @ normal))
    xy = polygon @ basis.T
    extent = float(np.ptp(xy, axis=0).max())
    xy = xy[clean_polygon(xy, 1e-6 * max(extent, 1e-9))]
    if len(xy) < 3 or abs(signed_area(xy)) <= 1e-12 * max(extent, 1e-9) ** 2:
        raise ValueError("the plane outline encloses no area")
    if signed_area(xy) < 0:
        xy = xy[::-1]
    front = xy @ basis + height * normal
    vertices, faces = _prism(xy, front, front - thickness_m * normal)
    source = {"points": int(len(polygon)), "thickness_m": float(thickness_m)}
    return OccluderMesh(name, "plane", vertices, faces, source)


def under_outline(points: np.ndarray, polygon: np.ndarray, normal: np.ndarray, depth_m: float,
                  margin_m: float) -> np.ndarray:
    """Mask of the points inside the slab from a plane's outline down to `depth_m` below it (the outline
    grown by `margin_m`, and `margin_m` above the plane too): where its holdout slab already is."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    normal = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    height = points @ normal - float(np.mean(np.asarray(polygon) @ normal))
    mask = (height <= margin_m) & (height >= -depth_m - margin_m)
    if not mask.any():
        return mask
    basis = plane_basis(normal)
    contour = (np.asarray(polygon, dtype=np.float64) @ basis.T).astype(np.float32).reshape(-1, 1, 2)
    for i in np.flatnonzero(mask):
        x, y = points[i] @ basis.T
        mask[i] = cv2.pointPolygonTest(contour, (float(x), float(y)), True) >= -margin_m
    return mask


def convex_hull_mesh(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of the points' convex hull, wound outward; raises QhullError when they are flat.

    Built from scipy's hull directly: trimesh's own winding repair needs networkx, which is not shipped.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    tri = points[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normals, hull.equations[:, :3]) < 0
    faces[flip] = faces[flip][:, ::-1]
    used, inverse = np.unique(faces, return_inverse=True)
    return points[used], inverse.reshape(-1, 3)


# ------------------------------------------------------------------ dilation

def offset_vertices(vertices: np.ndarray, faces: np.ndarray, face_offsets: np.ndarray) -> np.ndarray:
    """Move each vertex so that its faces move out along their normals by `face_offsets` (metres).

    Per vertex, the least-squares displacement d with n_f · d = offset_f over its faces (angle-weighted),
    ignoring directions the faces do not constrain: flat and smooth regions move along the vertex normal, box
    edges and corners move diagonally so that each face really grows by its offset.
    """
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    normals = mesh.face_normals
    weights = mesh.face_angles  # (F, 3)
    outer = np.einsum("fi,fj->fij", normals, normals)
    a = np.zeros((len(vertices), 3, 3))
    b = np.zeros((len(vertices), 3))
    for corner in range(3):
        w = weights[:, corner]
        np.add.at(a, faces[:, corner], w[:, None, None] * outer)
        np.add.at(b, faces[:, corner], (w * face_offsets)[:, None] * normals)
    lam, q = np.linalg.eigh(a)
    keep = lam > 0.05 * lam[:, -1:]
    coef = np.einsum("vij,vi->vj", q, b) / np.where(keep, lam, 1.0)
    coef[~keep] = 0.0
    disp = np.einsum("vij,vj->vi", q, coef)
    limit = 3.0 * float(np.max(np.abs(face_offsets))) if len(face_offsets) else 0.0
    length = np.linalg.norm(disp, axis=1, keepdims=True)
    disp *= np.minimum(1.0, limit / np.maximum(length, 1e-300))
    return vertices + disp


def dilate(mesh: OccluderMesh, dilation_m: float) -> OccluderMesh:
    """The mesh grown outward by `dilation_m` everywhere (same topology, so it stays closed)."""
    if dilation_m == 0.0:
        return mesh
    offsets = np.full(len(mesh.faces), float(dilation_m))
    vertices = offset_vertices(mesh.vertices, mesh.faces, offsets)
    return OccluderMesh(mesh.name, mesh.kind, vertices, mesh.faces, mesh.source, mesh.dilation_m + dilation_m)


# ------------------------------------------------------------------ gallery objects

def gallery_occluder(occluder_vertices: np.ndarray, occluder_faces: np.ndarray, world_from_object: np.ndarray,
                     dilation_m: float = 0.0, name: str = "gallery", gallery_id: str | None = None) -> OccluderMesh:
    """The gallery entry's closed occluder (object frame) posed in the world, optionally grown by `dilation_m`."""
    world_from_object = np.asarray(world_from_object, dtype=np.float64)
    vertices = np.asarray(occluder_vertices, dtype=np.float64) @ world_from_object[:3, :3].T + world_from_object[:3, 3]
    faces = np.asarray(occluder_faces, dtype=np.int64)
    if np.linalg.det(world_from_object[:3, :3]) < 0:  # a mirroring pose turns the winding inside out
        faces = faces[:, ::-1]
    source = {"gallery_id": gallery_id} if gallery_id is not None else {}
    mesh = OccluderMesh(name, "gallery", vertices, faces, source)
    if not mesh.is_closed():  # a damaged entry: its hull still hides what is behind it
        mesh = OccluderMesh(name, "gallery", *convex_hull_mesh(vertices), {**source, "fallback": "convex_hull"})
    return dilate(mesh, dilation_m)


# ------------------------------------------------------------------ unknown objects

def remove_outliers(points: np.ndarray, k: int = 8, n_sigma: float = 3.0) -> np.ndarray:
    """Indices of the points kept by statistical outlier removal, followed by dropping small islands.

    A point goes when its mean distance to its k nearest neighbours exceeds the median by `n_sigma` robust
    standard deviations (MAD), so a fifth of stray points does not inflate the threshold as a plain std would.
    Survivors that are still isolated (a few strays near each other) are dropped as small connected islands.
    """
    n = len(points)
    if n <= k:
        return np.arange(n)
    tree = cKDTree(points)
    dist, _ = tree.query(points, k=k + 1)
    mean = dist[:, 1:].mean(axis=1)
    med = float(np.median(mean))
    mad = 1.4826 * float(np.median(np.abs(mean - med)))
    kept = np.flatnonzero(mean <= med + n_sigma * max(mad, 0.05 * med))
    if len(kept) < 3:
        return kept
    radius = 2.5 * float(np.median(mean[kept]))
    pairs = cKDTree(points[kept]).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(kept), len(kept)))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    return kept[sizes[labels] >= max(3, 0.05 * sizes.max())]


def surface_noise(points: np.ndarray, k: int = 20) -> float:
    """Typical distance of points from their local surface: median RMS off the k-neighbour plane (metres).

    It underestimates noise that approaches the point spacing, which only makes the compensation milder.
    """
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    smallest = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb) / k)[:, 0]
    return float(np.sqrt(max(float(np.median(smallest)), 0.0)))


def _clear_diagonal_contacts(mask: np.ndarray) -> np.ndarray:
    """Fill cells where two footprint cells touch only at a corner (the closed surface would be non-manifold)."""
    mask = mask.copy()
    for _ in range(50):
        p, q, r, t = mask[:-1, :-1], mask[1:, 1:], mask[1:, :-1], mask[:-1, 1:]
        diag = p & q & ~r & ~t
        anti = r & t & ~p & ~q
        if not (diag.any() or anti.any()):
            break
        mask[1:, :-1] |= diag
        mask[:-1, :-1] |= anti
    return mask


def carve_seen_through(cells: np.ndarray, cell_height: np.ndarray, origin_xy: np.ndarray, cell_m: float,
                       basis: np.ndarray, normal: np.ndarray, offset: float, origins: np.ndarray,
                       targets: np.ndarray, margin_m: float, min_lines: int = 2) -> np.ndarray:
    """Footprint cell heights lowered under the sight lines that pass through their columns.

    A camera that saw a point saw the space in front of it empty. The points of a sparse cloud stand where
    something is, but the column under a stray point (or the table's edge, or the gap bridged between two
    objects) and the height of a top guessed from the highest nearby point are guesses that a line of
    sight can refute: each cell's column is cut `margin_m` below the `min_lines`-th lowest line crossing
    it (lines stop `margin_m` short of their targets: noise, and the object's own points). Returns the new
    heights; a cell cut to under `margin_m` is gone (0).
    """
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    rows, cols = cells.shape
    lo = np.array([origin_xy[0], origin_xy[1]])
    hi = lo + cell_m * np.array([cols, rows])
    top = float(cell_height.max())
    o_xy, t_xy = origins @ basis.T, targets @ basis.T
    o_h, t_h = origins @ normal + offset, targets @ normal + offset
    seg = t_xy - o_xy
    length = np.linalg.norm(np.column_stack([seg, t_h - o_h]), axis=1)
    # clip each line to the grid's box (slab method over x, y and height), then sample it every half cell
    t0, t1 = np.zeros(len(seg)), np.maximum(1.0 - margin_m / np.maximum(length, 1e-12), 0.0)
    for start, delta, a, b in ((o_xy[:, 0], seg[:, 0], lo[0], hi[0]), (o_xy[:, 1], seg[:, 1], lo[1], hi[1]),
                               (o_h, t_h - o_h, 0.0, top)):
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (a - start) / delta, (b - start) / delta
        flat = np.abs(delta) < 1e-12
        enter = np.where(flat, np.where((start >= a) & (start <= b), -np.inf, np.inf), np.minimum(ta, tb))
        leave = np.where(flat, np.where((start >= a) & (start <= b), np.inf, -np.inf), np.maximum(ta, tb))
        t0, t1 = np.maximum(t0, enter), np.minimum(t1, leave)
    height = np.where(cells, cell_height, 0.0)
    crossing = np.flatnonzero(t1 > t0)
    if not len(crossing):
        return height
    span = (t1 - t0)[crossing] * length[crossing]
    steps = np.maximum(2, np.ceil(span / (0.5 * cell_m)).astype(np.int64) + 1)
    line = np.repeat(crossing, steps)
    frac = (np.arange(steps.sum()) - np.repeat(np.cumsum(steps) - steps, steps)) / np.repeat(steps - 1, steps)
    t = t0[line] + frac * (t1 - t0)[line]
    xy = o_xy[line] + t[:, None] * seg[line]
    h = o_h[line] + t * (t_h - o_h)[line]
    ij = np.floor((xy - lo) / cell_m).astype(np.int64)[:, ::-1]
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < rows) & (ij[:, 1] >= 0) & (ij[:, 1] < cols)
    line, ij, h = line[ok], ij[ok], h[ok]
    cell_id = ij[:, 0] * cols + ij[:, 1]
    inside = cells.reshape(-1)[cell_id] & (h < height.reshape(-1)[cell_id])
    line, cell_id, h = line[inside], cell_id[inside], h[inside]
    if not len(h):
        return height
    # each line's lowest height over each cell, then per cell the min_lines-th lowest line
    order = np.lexsort((h, line, cell_id))
    line, cell_id, h = line[order], cell_id[order], h[order]
    first = np.ones(len(h), bool)
    first[1:] = (line[1:] != line[:-1]) | (cell_id[1:] != cell_id[:-1])
    line, cell_id, h = line[first], cell_id[first], h[first]
    order = np.lexsort((h, cell_id))
    cell_id, h = cell_id[order], h[order]
    rank = np.arange(len(h)) - np.searchsorted(cell_id, cell_id)
    pick = rank == min_lines - 1
    flat_height = height.reshape(-1).copy()
    flat_height[cell_id[pick]] = np.minimum(flat_height[cell_id[pick]], h[pick] - margin_m)
    flat_height[flat_height < margin_m] = 0.0
    return flat_height.reshape(height.shape)


#: Fewest points in a band of a footprint that is kept uneroded (fewer are strays; a face seen by a sparse
#: cloud of a small object holds 10-50).
MIN_BAND_POINTS = 6


#: Each footprint cell's reach (metres) when its footprint is filled to a hull: cells up to twice this apart
#: are one object's. A group is filled when its cells cover less than HOLLOW_SHARE of its hull.
HULL_LINK_M = 0.03
HOLLOW_SHARE = 0.5


def _hull_filled(cells: np.ndarray, link: int) -> np.ndarray:
    """Each hollow group of footprint cells (cells whose discs of `link` cells touch) filled to its convex hull.

    A sparse cloud puts an object's points on its silhouettes and texture edges, so its footprint can come
    out as arcs around an empty middle (orbit_960d's capsule: 7 % of its volume), which closing cannot join
    without merging neighbours: an occluder with holes leaks, and a virtual object dropped on it falls
    through. Objects standing on a table are mostly convex in plan; a concave one gets a conservative
    footprint, which the cameras' sight lines then carve (`carve_seen_through`). Solid footprints (a dense
    cloud) are kept as they are."""
    disk = np.hypot(*np.mgrid[-link:link + 1, -link:link + 1]) <= link
    labels, parts = ndimage.label(ndimage.binary_dilation(cells, structure=disk))
    filled = cells.copy()
    canvas = np.zeros(cells.shape, np.uint8)
    for part in range(1, parts + 1):
        rc = np.argwhere(cells & (labels == part))
        if len(rc) < 3:
            continue
        canvas[:] = 0
        cv2.fillConvexPoly(canvas, cv2.convexHull(rc[:, ::-1].astype(np.int32)), 1)
        if len(rc) < HOLLOW_SHARE * canvas.sum():
            filled |= canvas.astype(bool)
    return filled


def _bands(cells: np.ndarray, depth_m: np.ndarray, count: np.ndarray, max_width_m: float, cell_m: float,
           min_points: int) -> np.ndarray:
    """The cells of a footprint that lie in a band: within max_width_m of its edge wherever they are, in a
    connected part holding at least min_points points, and the footprint cells joining it to the rest.

    A sparse cloud sees an object from one side, so its footprint is often the band of its visible faces
    (a can's front arc), which eroding for noise would cut into slivers (a can seen over ±60° then kept
    23 % of its silhouette, 92 % with the band whole). Parts of a few stray points are eroded as before.
    Where a band meets a thicker part, the cells between them are neither (too near the thick part to be
    band, too near the edge to survive its erosion): grown back from the band, they leave no gap.
    """
    half = int(np.ceil(max_width_m / cell_m))
    thin = cells & (ndimage.maximum_filter(depth_m, size=2 * half + 1, mode="constant") < max_width_m)
    labels, parts = ndimage.label(thin, structure=np.ones((3, 3)))
    points_in = ndimage.sum(count, labels, index=np.arange(1, parts + 1))
    bands = thin & np.isin(labels, 1 + np.flatnonzero(points_in >= min_points))
    return cells & ndimage.binary_dilation(bands, structure=np.ones((3, 3)), iterations=half + 1)


def _height_field_mesh(cells: np.ndarray, corner_height: np.ndarray, origin_xy: np.ndarray, cell_m: float,
                       basis: np.ndarray, normal: np.ndarray,
                       plane_point: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed surface over the footprint `cells` (ny, nx): top at `corner_height` (ny+1, nx+1), bottom on the plane.

    Returns (vertices, faces, side_face_mask); the first half of the vertices is the top.
    Cell (i, j) spans origin + cell·([j, j+1] u, [i, i+1] v).
    """
    ny, nx = cells.shape
    corners_used = np.zeros((ny + 1, nx + 1), bool)
    for di in (0, 1):
        for dj in (0, 1):
            corners_used[di:ny + di, dj:nx + dj] |= cells
    ci, cj = np.nonzero(corners_used)
    top_id = -np.ones((ny + 1, nx + 1), np.int64)
    top_id[ci, cj] = np.arange(len(ci))
    bot_id = top_id + len(ci)
    bot_id[top_id < 0] = -1
    xy = origin_xy + cell_m * np.stack([cj, ci], axis=1).astype(np.float64)
    base = plane_point + xy @ basis
    vertices = np.concatenate([base + corner_height[ci, cj, None] * normal, base])

    i, j = np.nonzero(cells)
    a, b, c, d = (i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j)  # counter-clockwise in (u, v)
    top = np.concatenate([np.stack([top_id[a], top_id[b], top_id[c]], 1),
                          np.stack([top_id[a], top_id[c], top_id[d]], 1)])
    bottom = np.concatenate([np.stack([bot_id[a], bot_id[c], bot_id[b]], 1),
                             np.stack([bot_id[a], bot_id[d], bot_id[c]], 1)])

    padded = np.pad(cells, 1)
    starts, ends = [], []
    # Edges along u on row line i (between cells (i-1, j) and (i, j)); interior must lie left of p0 -> p1.
    above, below = padded[1:, 1:-1], padded[:-1, 1:-1]  # (ny+1, nx)
    for mask, forward in ((above & ~below, True), (below & ~above, False)):
        ei, ej = np.nonzero(mask)
        p0, p1 = (ei, ej), (ei, ej + 1)
        starts.append(np.stack(p0 if forward else p1, 1))
        ends.append(np.stack(p1 if forward else p0, 1))
    # Edges along v on column line j (between cells (i, j-1) and (i, j)); left of +v is the -u side.
    left, right = padded[1:-1, :-1], padded[1:-1, 1:]  # (ny, nx+1)
    for mask, forward in ((left & ~right, True), (right & ~left, False)):
        ei, ej = np.nonzero(mask)
        p0, p1 = (ei, ej), (ei + 1, ej)
        starts.append(np.stack(p0 if forward else p1, 1))
        ends.append(np.stack(p1 if forward else p0, 1))
    s, e = np.concatenate(starts), np.concatenate(ends)
    s_top, e_top = top_id[s[:, 0], s[:, 1]], top_id[e[:, 0], e[:, 1]]
    s_bot, e_bot = bot_id[s[:, 0], s[:, 1]], bot_id[e[:, 0], e[:, 1]]
    sides = np.concatenate([np.stack([s_bot, e_bot, e_top], 1), np.stack([s_bot, e_top, s_top], 1)])
    faces = np.concatenate([top, bottom, sides])
    is_side = np.zeros(len(faces), bool)
    is_side[len(top) + len(bottom):] = True
    return vertices, faces, is_side


def _support(support_plane, up: np.ndarray) -> tuple[np.ndarray, float] | None:
    if support_plane is None:
        return None
    if hasattr(support_plane, "normal"):
        normal, offset = support_plane.normal, support_plane.offset
    else:
        normal, offset = support_plane
    normal = np.asarray(normal, dtype=np.float64)
    scale = float(np.linalg.norm(normal))
    normal, offset = normal / scale, float(offset) / scale
    if normal @ up < 0:
        normal, offset = -normal, -offset
    return normal, offset


def unknown_object_occluder(points_xyz: np.ndarray, support_plane, up: np.ndarray, dilation_m: float = 0.0,
                            name: str = "unknown", cell_m: float | None = None, min_points: int = 20,
                            reasons: list[str] | None = None,
                            sight_lines: tuple[np.ndarray, np.ndarray] | None = None) -> OccluderMesh | None:
    """Closed occluder for an object known only from its points, or None (the reason appended to `reasons`).

    `support_plane` is `(normal, offset)` (or anything with `.normal`/`.offset`) of the plane the object rests
    on, or None. With a support plane: points are binned over the plane at `cell_m` (default: their spacing),
    the footprint is the densely occupied cells with gaps closed, eroded by twice the measured surface noise;
    the top is the maximum height near each cell less the expected overshoot of a noisy maximum, median-smoothed
    against strays; the sides go straight down to the plane. `sight_lines` (camera centres, the points they
    saw: (M, 3) each) cut down the columns the cameras saw through (`carve_seen_through`). Without a
    support plane: the convex hull. `dilation_m` then grows sides and top (the bottom stays on the plane).
    """
    points = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    cluster = len(points)

    def fail(reason: str) -> None:
        if reasons is not None:
            reasons.append(f"{name}: {reason}")
        return None

    if cluster < min_points:
        return fail(f"only {cluster} points (need {min_points}) for an occluder")
    kept = points[remove_outliers(points)]
    source = {"cluster_points": int(cluster), "kept_points": int(len(kept))}
    if len(kept) < min_points:
        return fail(f"only {len(kept)} of {cluster} points left after removing outliers (need {min_points})")

    plane = _support(support_plane, up)
    if plane is None:
        try:
            hull_vertices, hull_faces = convex_hull_mesh(kept)
        except QhullError:
            return fail("the points are flat or collinear, so they enclose no volume")
        occ = OccluderMesh(name, "unknown", hull_vertices, hull_faces, {**source, "method": "convex_hull"})
        return dilate(occ, dilation_m)

    normal, offset = plane
    height = kept @ normal + offset
    spacing = float(np.median(cKDTree(kept).query(kept, k=2)[0][:, 1]))
    above = height > max(0.25 * spacing, 1e-4)
    if above.sum() < min_points:
        return fail(f"only {int(above.sum())} points stand above the support plane (need {min_points})")
    kept, height = kept[above], height[above]
    basis = plane_basis(normal)
    xy = kept @ basis.T
    extent = float(np.ptp(xy, axis=0).max())
    if cell_m is None:
        cell_m = float(np.clip(spacing, extent / 96.0, extent / 8.0))
    pad = 2
    # Centre the points' extent in whole cells: the footprint reaches at most half a cell beyond them.
    slack = np.ceil(np.ptp(xy, axis=0) / cell_m + 1e-9) * cell_m - np.ptp(xy, axis=0)
    origin_xy = xy.min(axis=0) - pad * cell_m - 0.5 * slack
    ij = np.floor((xy - origin_xy) / cell_m).astype(np.int64)[:, ::-1]  # (row along v, column along u)
    shape = tuple(ij.max(axis=0) + pad + 1)
    top = np.full(shape, -np.inf)
    np.maximum.at(top, (ij[:, 0], ij[:, 1]), height)
    occupied = np.isfinite(top)
    count = np.zeros(shape)
    np.add.at(count, (ij[:, 0], ij[:, 1]), 1.0)
    # Each cell's top is the highest point within about a point spacing (so cells on a steep side, holding
    # only low side points, still reach the rim), less the overshoot of a maximum over n noisy samples:
    # sigma times the expected maximum of n normal draws (Blom's approximation).
    noise_m = surface_noise(kept)
    reach = max(1, int(round(spacing / cell_m)))
    disk = np.hypot(*np.mgrid[-reach:reach + 1, -reach:reach + 1]) <= reach
    top = ndimage.maximum_filter(top, footprint=disk, mode="constant", cval=-np.inf)
    near = ndimage.convolve(count, disk.astype(np.float64), mode="constant")
    top[occupied] -= noise_m * stats.norm.ppf((near[occupied] - 0.375) / (near[occupied] + 0.25))
    # Footprint: where the points are dense, so the fringe of noisy points around the edges does not widen it.
    window = 2 * max(1, int(round(spacing / cell_m))) + 1
    density = ndimage.uniform_filter(count, size=window, mode="constant")
    dense = occupied & (density >= 0.25 * float(np.median(density[occupied])))
    gap = max(1, int(np.ceil(1.5 * spacing / cell_m)))
    disk = np.hypot(*np.mgrid[-gap:gap + 1, -gap:gap + 1]) <= gap
    cells = ndimage.binary_closing(np.pad(dense, gap), structure=disk)[gap:-gap, gap:-gap] | dense
    cells = ndimage.binary_fill_holes(cells)
    # The outermost of the many samples along a side lies about two sigma beyond it: erode the footprint by
    # that much, to the nearest whole cell and never by more than a quarter of its width; bands too thin to
    # erode (one visible face) stay whole.
    depth = ndimage.distance_transform_edt(np.pad(cells, 1))[1:-1, 1:-1] * cell_m  # to the outside cells' centres
    compensation = min(2.0 * noise_m, 0.5 * float(depth.max()))
    keep_depth = compensation + 0.5 * cell_m
    cells = cells & ((depth >= keep_depth) | _bands(cells, depth, count, 2.0 * keep_depth, cell_m, MIN_BAND_POINTS))
    cells = _clear_diagonal_contacts(_hull_filled(cells, max(1, int(np.ceil(HULL_LINK_M / cell_m)))))
    # Heights everywhere from the nearest occupied cell, then a median wide enough to remove the plateau a
    # single stray point leaves after the maximum filter.
    _, (ni, nj) = ndimage.distance_transform_edt(~occupied, return_indices=True)
    filled = top[ni, nj]
    size = 4 * reach + 1
    smooth = ndimage.median_filter(filled, size=size, mode="nearest")
    cell_height = np.where(cells, np.maximum(smooth, 1e-3), 0.0)
    carved = lowered = 0
    if sight_lines is not None:
        cut = carve_seen_through(cells, cell_height, origin_xy, cell_m, basis, normal, offset, *sight_lines,
                                 margin_m=max(2.0 * noise_m, cell_m))
        carved, lowered = int((cells & (cut <= 0)).sum()), int((cells & (cut > 0) & (cut < cell_height)).sum())
        cells = _clear_diagonal_contacts(cells & (cut > 0))
        cell_height = np.where(cells, cut, 0.0)
        if not cells.any():
            return fail("the cameras saw through every part of it")
    # Corner heights: mean over the footprint cells that share the corner.
    padded_h, padded_c = np.pad(cell_height, 1), np.pad(cells, 1).astype(np.float64)
    total = padded_h[:-1, :-1] + padded_h[1:, :-1] + padded_h[:-1, 1:] + padded_h[1:, 1:]
    count = padded_c[:-1, :-1] + padded_c[1:, :-1] + padded_c[:-1, 1:] + padded_c[1:, 1:]
    corner_height = total / np.maximum(count, 1.0)
    plane_point = -offset * normal
    vertices, faces, is_side = _height_field_mesh(cells, corner_height, origin_xy, cell_m, basis, normal, plane_point)
    if dilation_m:
        # Sideways, the vertical sides alone decide how the outline moves; the top rises; the bottom stays on
        # the plane the object stands on.
        vertices = offset_vertices(vertices, faces[is_side], np.full(int(is_side.sum()), float(dilation_m)))
        vertices[: len(vertices) // 2] += float(dilation_m) * normal
    source = {**source, "method": "height_field", "cell_m": float(cell_m), "noise_m": noise_m,
              "noise_compensation_m": float(compensation), "footprint_m2": float(cells.sum() * cell_m ** 2),
              "carved_cells": carved, "lowered_cells": lowered}
    return OccluderMesh(name, "unknown", vertices, faces, source, float(dilation_m))
