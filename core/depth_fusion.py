"""LiDAR depth fused into a closed mesh: a TSDF volume in a bounded box, then its zero level set.

Occluders must be closed, and the phone never sees an object's inside or its underside, so the
field is closed explicitly: voxels only ever seen hidden behind the measured surface count as inside,
the support plane (the table or floor the object stands on) cuts the solid, and the box's faces
are outside. A capture that orbits part way round never sees an object's back, and "hidden" would
then fill the box behind it; so, with a support plane, the object's depth is bounded: seen from any
view it reaches no farther back (horizontally, from its nearest point) than the widest it looked
across any view, as cans, bottles and most boxes do. Voxels a view sees hidden beyond that are
outside; where the object is centrally symmetric, its back is its measured skin reflected through the
centre the views place (core.depth_symmetry), a far tighter bound on a part-way orbit. The surface is
extracted with marching tetrahedra (each voxel cube split into six tetrahedra along its main diagonal),
which needs no lookup table and gives a watertight mesh whenever the field is outside on the box boundary.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import permutations
from typing import Callable

import numpy as np
from scipy import ndimage

from .camera import Intrinsics
from .depth_symmetry import MAX_IN_FREE, completed_sections, reflected_indices, share_in_free, symmetry_centre
from .errors import SidecarError
from .progress import check_cancel, no_progress

#: A view's depth pixels count as the object's when they lie in the box this far above the support plane
#: (at least TsdfVolume.plane_band_m: the plane's own noisy surface stays out), and bound its depth when
#: there are this many of them.
OBJECT_MIN_HEIGHT_M = 0.01
MIN_OBJECT_PIXELS = 20
#: How thick a table top may be: its slab below its plane is the table's, not an object's under it.
TABLE_TOP_M = 0.05
#: The symmetric completion reflects through an axis along the support's normal, layer by horizontal layer:
#: beyond this tilt from level (degrees) the layers no longer cut the object across that axis.
MAX_TILT_DEG = 10.0
#: Largest volume held at once (≈ 10 bytes per voxel); without bounds the voxel grows to fit.
MAX_VOXELS = 8_000_000
_CHUNK = 1_000_000


@dataclass
class TsdfVolume:
    """Voxel (i, j, k) has its centre at origin + voxel_m·(i, j, k). tsdf is the signed distance to the
    surface in units of trunc_m (positive in front) over the views that placed it within trunc_m of the surface,
    weight counts those views; free counts the views that saw it more than trunc_m in front of the surface (empty
    space), behind the views that saw it hidden more than trunc_m behind it; depth_m is the farthest
    behind the object's nearest point (horizontally, along the view) any such view placed it, and width_m
    the widest the object looked across a view. support: (unit normal toward the object, offset) of the
    plane the cropped object stands on, or None (no object: no depth bound). is_object: which measured
    world points (N, 3) belong to the object, when the box holds more than it (None: all above the plane).
    thin_planes: (unit normal, offset) of detected planes (tables, floors, walls): slabs with nothing inside,
    so what a view sees hidden behind them is not counted as hidden. midlines: per view that measured the
    object, (its across-direction (3,), unit and perpendicular to the support's normal, the world coordinate
    along it of the midpoint of the object's width there), for the symmetric completion of its back."""

    origin: np.ndarray
    voxel_m: float
    trunc_m: float
    tsdf: np.ndarray
    weight: np.ndarray
    free: np.ndarray
    behind: np.ndarray
    depth_m: np.ndarray
    support: tuple[np.ndarray, float] | None = None
    is_object: Callable[[np.ndarray], np.ndarray] | None = None
    thin_planes: tuple = ()
    width_m: float = 0.0
    midlines: list = field(default_factory=list)

    @classmethod
    def empty(cls, lo, hi, voxel_m: float, trunc_m: float, support_plane=None, is_object=None,
              thin_planes=()) -> "TsdfVolume":
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        shape = tuple(int(n) for n in np.maximum(np.ceil((hi - lo) / voxel_m), 1).astype(int) + 1)
        if int(np.prod(shape)) > MAX_VOXELS:
            raise SidecarError(f"depth fusion box {np.round(hi - lo, 3).tolist()} m at {voxel_m * 1000:.1f} mm "
                               f"voxels needs {int(np.prod(shape)):,} voxels (max {MAX_VOXELS:,}): crop it or "
                               f"use larger voxels")
        support = None if support_plane is None else _unit_plane(support_plane)
        thin = [_unit_plane(pl) for pl in thin_planes]
        if support is not None:  # the support is no thin plane here: its band would take the object's lowest
            # centimetres for plane pixels that hide nothing (orbit_960d: a 5 cm brick's bottom 5 mm lost)
            thin = [(n, d) for n, d in thin if not (abs(n @ support[0]) > 0.95
                                                    and abs(d * np.sign(n @ support[0]) - support[1]) < 2.0 * trunc_m)]
        return cls(lo, float(voxel_m), float(trunc_m), np.ones(shape, np.float32), np.zeros(shape, np.float32),
                   np.zeros(shape, np.uint16), np.zeros(shape, np.uint16), np.full(shape, -np.inf, np.float32), support,
                   is_object, tuple(thin))

    @property
    def plane_band_m(self) -> float:
        """How far from a plane its measured surface (and the noise the truncation admits) reaches."""
        return 2.0 * self.trunc_m

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.tsdf.shape

    def centres(self, flat_index: np.ndarray) -> np.ndarray:
        ijk = np.stack(np.unravel_index(flat_index, self.shape), axis=1)
        return self.origin + self.voxel_m * ijk

    def integrate(self, depth_m: np.ndarray, intr: Intrinsics, world_from_cv_cam: np.ndarray,
                  confidence: np.ndarray | None = None, min_confidence: int = 1) -> None:
        """Fuse one depth map (metres along the camera axis, NaN/0 = none) taken from `world_from_cv_cam`."""
        depth = np.asarray(depth_m, np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        if confidence is not None:
            valid &= np.asarray(confidence) >= min_confidence
        h, w = depth.shape
        cam_from_world = np.linalg.inv(np.asarray(world_from_cv_cam, float))
        rot, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        extent, hides = None, valid  # hides: pixels whose surface hides what lies behind it (not a thin plane)
        if self.support is not None or self.thin_planes:
            pixels = pixel_points(depth, valid, intr, world_from_cv_cam)
            extent = self._object_extent(pixels, intr, world_from_cv_cam)
            hides = valid.copy()
            v_px, u_px, pts = pixels
            for normal, offset in self.thin_planes:
                on_plane = np.abs(pts @ normal + offset) < self.plane_band_m
                hides[v_px[on_plane], u_px[on_plane]] = False
        tsdf, weight, behind = self.tsdf.reshape(-1), self.weight.reshape(-1), self.behind.reshape(-1)
        free = self.free.reshape(-1)
        depth_m = self.depth_m.reshape(-1)
        for start in range(0, tsdf.size, _CHUNK):
            idx = np.arange(start, min(start + _CHUNK, tsdf.size))
            pc = self.centres(idx) @ rot.T + t
            z = pc[:, 2]
            front = z > 1e-6
            u = np.full(len(z), -1, np.int64)
            v = np.full(len(z), -1, np.int64)
            u[front] = np.rint(intr.fx * pc[front, 0] / z[front] + intr.cx).astype(np.int64)
            v[front] = np.rint(intr.fy * pc[front, 1] / z[front] + intr.cy).astype(np.int64)
            seen = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            seen[seen] = valid[v[seen], u[seen]]
            sel = np.flatnonzero(seen)
            sdf = depth[v[sel], u[sel]] - z[sel]
            near = (sdf >= -self.trunc_m) & (sdf <= self.trunc_m)
            upd = idx[sel[near]]
            val = (sdf[near] / self.trunc_m).astype(np.float32)
            wt = weight[upd]
            tsdf[upd] = np.where(wt > 0, (tsdf[upd] * wt + val) / (wt + 1.0), val)
            weight[upd] = wt + 1.0
            empty = idx[sel[sdf > self.trunc_m]]
            free[empty] = np.minimum(free[empty].astype(np.int64) + 1, np.iinfo(np.uint16).max)
            far = sel[sdf < -self.trunc_m]
            hid = idx[far[hides[v[far], u[far]]]]
            behind[hid] = np.minimum(behind[hid].astype(np.int64) + 1, np.iinfo(np.uint16).max)
            if extent is not None:
                view_dir, nearest = extent
                depth_m[hid] = np.maximum(depth_m[hid], self.centres(hid) @ view_dir - nearest)

    def _object_extent(self, pixels, intr: Intrinsics, world_from_cv_cam: np.ndarray):
        """(horizontal direction from the camera to the object, the object's nearest coordinate along it) as this
        view measured it, widening width_m to the object's width across that direction. None without a support
        plane, when the view measures too little of the object, or looks at it nearly straight down."""
        if self.support is None:
            return None
        up, offset = self.support
        _, _, pts = pixels
        hi = self.origin + self.voxel_m * (np.array(self.shape) - 1)
        on_object = (np.all((pts >= self.origin) & (pts <= hi), axis=1)
                     & (pts @ up + offset > max(OBJECT_MIN_HEIGHT_M, self.plane_band_m)))
        if self.is_object is not None:
            on_object[on_object] = self.is_object(pts[on_object])
        if on_object.sum() < MIN_OBJECT_PIXELS:
            return None
        pts = pts[on_object]
        camera = np.asarray(world_from_cv_cam, float)
        to_object = np.median(pts, axis=0) - camera[:3, 3]
        view_dir = to_object - (to_object @ up) * up
        if np.linalg.norm(view_dir) < 0.3 * np.linalg.norm(to_object):
            return None
        view_dir /= np.linalg.norm(view_dir)
        along, across = pts @ view_dir, pts @ np.cross(up, view_dir)
        pixel_m = float(np.median((pts - camera[:3, 3]) @ camera[:3, 2])) / intr.fx  # a pixel's footprint on it
        left, right = np.percentile(across, [0.5, 99.5])
        self.width_m = max(self.width_m, float(right - left + pixel_m))
        self.midlines.append((np.cross(up, view_dir), 0.5 * float(left + right)))
        return view_dir, float(np.percentile(along, 2))

    def closed_field(self, skin: np.ndarray | None = None) -> np.ndarray:
        """Signed field (negative inside, trunc units) that is outside on the box faces.

        Voxels never observed in front of the surface but seen hidden behind it, by no view beyond the
        object's depth bound, and within the back that the object's `skin` (a voxel mask; default: the
        largest measured skin) completes by symmetry where it is symmetric (`symmetric_back`), are inside;
        with a support plane the solid is cut a fifth of a voxel above it (above the plane's own noisy
        surface), closing the unseen underside, and a table top above that plane is cut out with the slab
        under it (TABLE_TOP_M): its sides are the table's. Without one, the box holds structure (a table's
        legs and edges), and the thin planes' own measured slabs are cut out of it."""
        hidden = (self.behind > 0) & (self.depth_m <= self.width_m + self.voxel_m)
        back = self.symmetric_back(skin)
        if back is not None:
            hidden &= back
        f = self._measured(np.where(hidden, -1.0, 1.0))
        f = self._cut_at_support(f)
        cuts = self._plane_cuts()
        if cuts:
            centres = self.centres(np.arange(f.size))
            for normal, offset, below_m in cuts:
                h = centres @ normal + offset
                slab = ((h < self.plane_band_m) & (h > -self.plane_band_m - below_m)).reshape(f.shape)
                f[slab] = np.maximum(f[slab], 1e-3)
        f[ndimage.binary_fill_holes(f < 0) & (f >= 0)] = -1e-3  # no voids sealed inside a solid
        f = np.pad(f, 1, constant_values=1.0)
        f[f == 0.0] = 1e-6  # no surface exactly on a grid point: keeps every triangle non-degenerate
        return f

    def symmetric_back(self, skin: np.ndarray | None = None) -> np.ndarray | None:
        """Voxel mask of the skin's layers completed by central symmetry about the axis the views' width
        midpoints place (`symmetry_axis`, core.depth_symmetry), or None: views too alike to place the axis,
        or a shape the symmetry does not fit."""
        skin = self.largest_skin() if skin is None else np.asarray(skin, bool)
        axis_ij = self.symmetry_axis(skin)
        if axis_ij is None:
            return None
        seen_free = (self.free > 0) & (self.weight <= self.free)  # as _measured reads them
        if share_in_free(reflected_indices(skin, axis_ij), seen_free) > MAX_IN_FREE:
            return None
        return completed_sections(skin, axis_ij)

    def symmetry_axis(self, skin: np.ndarray) -> np.ndarray | None:
        """(nz, 2) voxel (i, j) where the skin's symmetry axis (along the support's normal) crosses each layer,
        or None: no support within MAX_TILT_DEG of level, an empty skin, or `symmetry_centre` refuses. Each
        midline n·x = mid holds for every point x of the axis (n is perpendicular to it): it is solved for the
        axis point at the skin's median height."""
        if self.support is None or not skin.any() or len(self.midlines) < 3:
            return None
        up = self.support[0]
        if abs(up[2]) < np.cos(np.radians(MAX_TILT_DEG)):
            return None
        across = np.array([n for n, _ in self.midlines])
        z_ref = float(np.median(self.centres(np.flatnonzero(skin.reshape(-1)))[:, 2]))
        # across = up × view: the views' mean direction (camera to object) is their mean across turned back
        away = np.sign(up[2]) * across[:, :2].mean(axis=0) @ np.array([[0.0, -1.0], [1.0, 0.0]])
        mids = np.array([m for _, m in self.midlines]) - across[:, 2] * z_ref
        centre = symmetry_centre(across[:, :2], mids, away)
        if centre is None:
            return None
        z = self.origin[2] + self.voxel_m * np.arange(self.shape[2])
        return (centre + np.outer(z - z_ref, up[:2] / up[2]) - self.origin[:2]) / self.voxel_m

    def _plane_cuts(self) -> list[tuple[np.ndarray, float, float]]:
        """(normal, offset, depth cut behind it) of the thin planes whose slabs are no object's: every
        one when the box stands on nothing (furniture), else the planes parallel to the support and clear
        above it (a table top over the floor), with TABLE_TOP_M under them."""
        if self.support is None:
            return [(normal, offset, 0.0) for normal, offset in self.thin_planes]
        up, support_offset = self.support
        cuts = []
        for normal, offset in self.thin_planes:
            sign = float(np.sign(normal @ up))
            if abs(float(normal @ up)) > 0.95 and -offset * sign > -support_offset + 2.0 * self.plane_band_m:
                cuts.append((normal * sign, offset * sign, TABLE_TOP_M))
        return cuts

    def height_above_support(self) -> np.ndarray:
        """Each voxel centre's height above the support plane (the volume's shape; needs a support)."""
        normal, offset = self.support
        axes = [self.origin[a] + self.voxel_m * np.arange(self.shape[a]) for a in range(3)]
        return (normal[0] * axes[0][:, None, None] + normal[1] * axes[1][None, :, None]
                + normal[2] * axes[2][None, None, :] + float(offset))

    def _cut_at_support(self, f: np.ndarray) -> np.ndarray:
        if self.support is None:
            return f
        height = self.height_above_support()
        return np.maximum(f, np.clip((0.2 * self.voxel_m - height) / self.trunc_m, -1.0, 1.0)).astype(np.float32)

    def measured_inside(self) -> np.ndarray:
        """Voxels measured just behind a surface (inside its truncation band) and above the support plane:
        the objects' visible skins, without the space hidden behind them."""
        return self._cut_at_support(self._measured(1.0)) < 0

    def largest_skin(self) -> np.ndarray:
        """The largest connected piece of `measured_inside` (specks of the support's noise are not the object)."""
        labels, n = ndimage.label(self.measured_inside(), structure=np.ones((3, 3, 3)))
        if not n:
            return labels > 0
        return labels == 1 + int(np.argmax(np.bincount(labels.reshape(-1))[1:]))

    def _measured(self, unmeasured) -> np.ndarray:
        """The near-surface field where more views placed the voxel near the surface than saw empty space
        through it, empty space (1) where fewer did, `unmeasured` where no view did either.

        Views whose nearest depth pixel lies just off an object's outline see through the voxels just inside
        it; averaged in as +1 (the truncated value of empty space), those few views pull the zero level in on
        every side (orbit_960d's foam brick, exact poses: voxel IoU 0.768 averaged, 0.806 counted)."""
        return np.where(self.weight > self.free, self.tsdf,
                        np.where(self.free > 0, 1.0, unmeasured)).astype(np.float32)

    def mesh(self, keep: np.ndarray | None = None, min_voxels: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Closed mesh of the field: its inside components of at least min_voxels voxels, and with `keep` (a voxel
        mask) only those that touch it."""
        sdf = self.closed_field(keep)
        if keep is not None or min_voxels > 1:
            inner = sdf[1:-1, 1:-1, 1:-1]
            labels, _ = ndimage.label(inner < 0)
            wanted = np.flatnonzero(np.bincount(labels.reshape(-1)) >= min_voxels)
            if keep is not None:
                wanted = np.intersect1d(wanted, labels[keep])
            inner[(labels > 0) & ~np.isin(labels, wanted[wanted > 0])] = 1.0
        return marching_tetrahedra(sdf, self.origin - self.voxel_m, self.voxel_m)


def _unit_plane(plane) -> tuple[np.ndarray, float]:
    normal = np.asarray(plane[0], float)
    scale = float(np.linalg.norm(normal))
    return normal / scale, float(plane[1]) / scale


def pixel_points(depth: np.ndarray, valid: np.ndarray, intr: Intrinsics, world_from_cv_cam: np.ndarray):
    """(rows, columns, world points (N, 3)) of a depth map's valid pixels."""
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(float)
    pts_cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], axis=1)
    camera = np.asarray(world_from_cv_cam, float)
    return v, u, pts_cam @ camera[:3, :3].T + camera[:3, 3]


def marching_tetrahedra(field: np.ndarray, origin, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), faces (F, 3)) of the zero level set of `field` (negative inside), outward normals.

    field[i, j, k] sits at origin + voxel_m·(i, j, k). Vertices on a grid edge are shared, so the mesh is
    watertight when the field is positive on the array's faces."""
    f = np.asarray(field, np.float64)
    nx, ny, nz = f.shape
    corner_offsets = np.array([[(b >> 0) & 1, (b >> 1) & 1, (b >> 2) & 1] for b in range(8)])
    cube_vals = np.stack([f[dx:nx - 1 + dx, dy:ny - 1 + dy, dz:nz - 1 + dz] for dx, dy, dz in corner_offsets], -1)
    crossing = (cube_vals < 0).any(-1) & (cube_vals >= 0).any(-1)
    cubes = np.argwhere(crossing)
    if not len(cubes):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    corner_ijk = cubes[:, None, :] + corner_offsets[None]  # (M, 8, 3)
    corner_id = np.ravel_multi_index(corner_ijk.reshape(-1, 3).T, f.shape).reshape(-1, 8)
    tets = np.array([[0, 1 << a, (1 << a) | (1 << b), 7] for a, b, _ in permutations(range(3))])
    tet_id = corner_id[:, tets].reshape(-1, 4)  # (M*6, 4) grid vertex ids
    tet_val = f.reshape(-1)[tet_id]
    inside = tet_val < 0
    count = inside.sum(1)

    tris_b, tet_of = [], []
    for n_in in (1, 3):
        sel = np.flatnonzero(count == n_in)
        key = ~inside[sel] if n_in == 1 else inside[sel]  # the lone vertex sorts first
        order = np.argsort(key, axis=1, kind="stable")
        lone = order[:, 0]
        edges = np.stack([np.stack([lone, order[:, j]], 1) for j in (1, 2, 3)], 1)  # (S, 3, 2)
        tris_b.append(edges)
        tet_of.append(sel)
    sel = np.flatnonzero(count == 2)
    order = np.argsort(~inside[sel], axis=1, kind="stable")  # inside pair first
    i0, i1, o0, o1 = order.T
    quad = [np.stack([i0, o0], 1), np.stack([i0, o1], 1), np.stack([i1, o1], 1), np.stack([i1, o0], 1)]
    tris_b += [np.stack([quad[0], quad[1], quad[2]], 1), np.stack([quad[0], quad[2], quad[3]], 1)]
    tet_of += [sel, sel]

    edges_local = np.concatenate(tris_b)  # (T, 3, 2) local vertex indices within each tet
    owner = np.concatenate(tet_of)
    a_id = np.take_along_axis(tet_id[owner], edges_local[..., 0], 1)
    b_id = np.take_along_axis(tet_id[owner], edges_local[..., 1], 1)
    lo_id, hi_id = np.minimum(a_id, b_id), np.maximum(a_id, b_id)
    edge_key = lo_id * np.int64(f.size) + hi_id
    unique_keys, faces = np.unique(edge_key.reshape(-1), return_inverse=True)
    faces = faces.reshape(-1, 3)
    lo_u, hi_u = unique_keys // f.size, unique_keys % f.size
    f_lo, f_hi = f.reshape(-1)[lo_u], f.reshape(-1)[hi_u]
    w = np.clip(f_lo / (f_lo - f_hi), 0.01, 0.99)[:, None]  # never two vertices on one grid point
    p_lo = np.stack(np.unravel_index(lo_u, f.shape), 1).astype(np.float64)
    p_hi = np.stack(np.unravel_index(hi_u, f.shape), 1).astype(np.float64)
    vertices = np.asarray(origin, float) + voxel_m * (p_lo + w * (p_hi - p_lo))

    # orient each triangle from its tet's inside vertices toward its outside ones
    grid_pos = np.stack(np.unravel_index(tet_id[owner], f.shape), -1).astype(np.float64)  # (T, 4, 3)
    ins = inside[owner][..., None]
    outward = (grid_pos * ~ins).sum(1) / np.maximum((~ins).sum(1), 1) - (grid_pos * ins).sum(1) / ins.sum(1)
    tri = 0.5 * (p_lo + p_hi)[faces]  # edge midpoints: never degenerate, same orientation as the surface
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = (normal * outward).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return vertices, faces.astype(np.int64)


def _auto_bounds(depths, intrinsics: Intrinsics, poses, confidences, min_confidence) -> tuple[np.ndarray, np.ndarray]:
    """Box around the measured points (1st to 99th percentile per axis, subsampled)."""
    pts = []
    for i, pose in enumerate(poses):
        if pose is None:
            continue
        d = np.asarray(depths[i], np.float32)
        ok = np.zeros(d.shape, bool)
        ok[::4, ::4] = np.isfinite(d[::4, ::4]) & (d[::4, ::4] > 0)
        if confidences is not None and confidences[i] is not None:
            ok &= np.asarray(confidences[i]) >= min_confidence
        pts.append(pixel_points(d, ok, intrinsics, pose)[2])
    if not pts or not sum(len(p) for p in pts):
        raise SidecarError("depth fusion: no valid depth measurement in any frame with a pose")
    pts = np.concatenate(pts)
    return np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)


def fuse_depth_maps(depths, intrinsics: Intrinsics, world_from_cv_cam, bounds=None, voxel_m: float = 0.01,
                    trunc_m: float = 0.04, confidences=None, min_confidence: int = 1, support_plane=None,
                    progress=no_progress, should_cancel=None) -> tuple[np.ndarray, np.ndarray]:
    """Closed mesh (vertices, faces) fused from depth maps in memory or any sequence (see `fuse_depth`)."""
    return fuse_volume(depths, intrinsics, world_from_cv_cam, bounds, voxel_m, trunc_m, confidences, min_confidence,
                       support_plane, progress=progress, should_cancel=should_cancel).mesh()


def fuse_volume(depths, intrinsics: Intrinsics, world_from_cv_cam, bounds=None, voxel_m: float = 0.01,
                trunc_m: float = 0.04, confidences=None, min_confidence: int = 1, support_plane=None, is_object=None,
                thin_planes=(), progress=no_progress, should_cancel=None) -> TsdfVolume:
    """The TsdfVolume of the depth maps (see `fuse_depth` and TsdfVolume for the arguments)."""
    poses = list(world_from_cv_cam)
    if len(poses) != len(depths):
        raise SidecarError(f"depth fusion: {len(depths)} depth maps but {len(poses)} poses")
    if bounds is None:
        lo, hi = _auto_bounds(depths, intrinsics, poses, confidences, min_confidence)
        voxel_m = max(voxel_m, float(np.cbrt(np.prod(hi - lo) / (0.9 * MAX_VOXELS))))
        trunc_m = max(trunc_m, 3.0 * voxel_m)
    else:
        lo, hi = (np.asarray(b, float).reshape(3) for b in bounds)
        if np.any(hi <= lo):
            raise SidecarError(f"depth fusion: empty bounds {lo.tolist()} .. {hi.tolist()}")
    volume = TsdfVolume.empty(lo, hi, voxel_m, trunc_m, support_plane, is_object, thin_planes)
    used = 0
    for i, pose in enumerate(poses):
        check_cancel(should_cancel)
        if pose is None:
            continue
        depth = depths[i]
        conf = None if confidences is None else confidences[i]
        if np.asarray(depth).shape != (intrinsics.height, intrinsics.width):
            raise SidecarError(f"depth fusion: depth map {i} is {np.asarray(depth).shape[1]}x"
                               f"{np.asarray(depth).shape[0]}, the intrinsics are {intrinsics.width}x"
                               f"{intrinsics.height}")
        volume.integrate(depth, intrinsics, pose, conf, min_confidence)
        used += 1
        progress((i + 1) / len(depths), f"fused depth map {i + 1}/{len(depths)}")
    if not used:
        raise SidecarError("depth fusion: no depth map has a pose")
    return volume


def fuse_depth(depth_frames, world_from_cv_cam, bounds=None, voxel_m: float = 0.01, trunc_m: float = 0.04,
               min_confidence: int = 1, support_plane=None, progress=no_progress,
               should_cancel=None) -> tuple[np.ndarray, np.ndarray]:
    """Closed mesh (vertices (V, 3), faces (F, 3)) of the surfaces in `depth_frames` (a DepthFrames).

    world_from_cv_cam: one pose per depth frame (None skips it). bounds: (lo, hi) world box to fuse — crop
    to an object's box for an occluder — or None for everything measured (voxels then grow to fit
    MAX_VOXELS). support_plane: (normal, offset) of the plane the cropped object stands on, normal toward it.
    min_confidence: ARKit confidence (0 low, 1 medium, 2 high) a depth pixel needs."""
    depths, confidences = lazy_maps(depth_frames)
    return fuse_depth_maps(depths, depth_frames.intrinsics, world_from_cv_cam, bounds, voxel_m, trunc_m, confidences,
                           min_confidence, support_plane, progress, should_cancel)


def lazy_maps(depth_frames) -> tuple:
    """(depth maps, confidence maps or None) of a DepthFrames, each read only when indexed."""
    n = len(depth_frames)
    confidences = None if depth_frames.confidence_paths is None else _LazyList(depth_frames.confidence, n)
    return _LazyList(depth_frames.depth_m, n), confidences


class _LazyList:
    """Read frame i only when asked: keeps one depth map in memory at a time."""

    def __init__(self, read, n: int):
        self._read, self._n = read, n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int):
        return self._read(i)


#: Depth frames a plane refit, an object search or an object's fusion uses, evenly spread over those with
#: a camera: neighbouring frames of a clip see the same surfaces, so more of them add time, not coverage.
FRAMES_USED = 24


def spread_frames(cameras: list, max_frames: int = FRAMES_USED) -> list[int]:
    """Indices of at most max_frames of the depth frames that have a camera, evenly spread."""
    have = [i for i, c in enumerate(cameras) if c is not None]
    if not have:
        return []
    return sorted({have[int(round(k))] for k in np.linspace(0, len(have) - 1, min(max_frames, len(have)))})


def depth_frame_poses(track, depth_frames) -> list:
    """The phone's world_from_cv_cam for each depth frame (matched by frame number, else by timestamp)."""
    if depth_frames.frame_numbers is not None and track.frame_numbers is not None:
        row = {int(f): i for i, f in enumerate(track.frame_numbers)}
        return [track.world_from_cam[row[int(f)]] if int(f) in row else None for f in depth_frames.frame_numbers]
    out = []
    for t in depth_frames.timestamps_s:
        i = int(np.argmin(np.abs(track.timestamps_s - t)))
        out.append(track.world_from_cam[i] if abs(track.timestamps_s[i] - t) < 1e-3 else None)
    return out
