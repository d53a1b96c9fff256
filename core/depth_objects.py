"""Objects found in the depth maps themselves: what stands on a floor or table, as the LiDAR measured it.

Occluders for unknown objects start from the sparse cloud's clusters, and the tracker may put too few points
on an object to make one (walk_320's 320 px frames: none of its four objects; orbit_960d: the meat can on
the floor). A depth capture measures every object in every frame: points over a support's outline, between
MIN_HEIGHT_M and MAX_HEIGHT_M above it, are binned in CELL_M cells; cells that at least MIN_FRAMES depth frames,
and MIN_HIT_SHARE of the frames that see them, put a point in are grouped into connected parts, and the parts'
boxes (nearby ones merged) are handed to depth fusion: as the crops of the sparse clusters they fall in
(`fusion_crops`), or as objects of their own where no cluster or fit covers them. Points under another
support's outline (a table's legs and underside, over the floor) and near a wall are left out.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .camera import Intrinsics, project
from .depth_fusion import spread_frames
from .depth_planes import depth_world_points, outline_mask
from .planes import Plane

CELL_M = 0.01
#: Heights above the support (metres): below MIN the support's own noise, above MAX no tabletop object.
MIN_HEIGHT_M = 0.01
MAX_HEIGHT_M = 0.6
#: Points this close to a wall (metres) are the wall's.
WALL_BAND_M = 0.03
MIN_FRAMES = 3
#: A cell is a surface when the depth put a point in it in at least this share of the frames that saw it
#: (in view, not hidden behind a nearer measurement): range noise scatters points around a far wall or
#: floor in a few frames each, a real surface is hit in most.
MIN_HIT_SHARE = 0.3
#: Parts smaller than this many cells are depth noise (a few flying pixels at an edge).
MIN_CELLS = 8
#: Parts closer than this (metres) are one object's.
JOIN_M = 0.02


def object_boxes(planes: list[Plane], depths, confidences, intrinsics: Intrinsics, cameras: list,
                 m_per_unit: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(support label, box lo, box hi) in world units of each object the depth shows standing on a floor or table.

    depths/confidences: sequences of depth maps (metres) and confidence maps (or None); cameras:
    world_from_cv_cam per depth map in world units (None: no camera); m_per_unit: the depth's metres per world unit."""
    chosen = spread_frames(cameras)
    # supports with their normals up (+z: the scene is oriented), so heights above them are positive
    supports = [p if p.normal[2] > 0 else replace(p, normal=-p.normal, offset=-p.offset)
                for p in planes if p.label in ("floor", "table")]
    walls = [p for p in planes if p.label not in ("floor", "table")]
    if not chosen or not supports:
        return []
    masks = {id(p): outline_mask(p, m_per_unit) for p in supports}
    cell = CELL_M / m_per_unit
    maps = [np.asarray(depths[k], np.float32) for k in chosen]  # read once: the visibility test needs them again
    views = [cameras[k] for k in chosen]
    seen = {id(p): [] for p in supports}  # per support: the cells each frame put a point in
    for k, depth, cam in zip(chosen, maps, views):
        pts = depth_world_points(depth, None if confidences is None else confidences[k], intrinsics, cam, m_per_unit)
        for p in supports:
            height_m = (pts @ p.normal + p.offset) * m_per_unit
            keep = (height_m > MIN_HEIGHT_M) & (height_m < MAX_HEIGHT_M)
            keep[keep] = masks[id(p)](pts[keep])
            for other in supports:
                if other is not p and keep.any():  # under another support's outline: its legs and underside
                    below = (pts[keep] @ other.normal + other.offset) * m_per_unit < WALL_BAND_M
                    keep[np.flatnonzero(keep)[below & masks[id(other)](pts[keep])]] = False
            for wall in walls:
                keep &= np.abs(pts @ wall.normal + wall.offset) * m_per_unit > WALL_BAND_M
            seen[id(p)].append(np.unique(np.floor(pts[keep] / cell).astype(np.int64), axis=0))
    boxes = []  # (support label, lo, hi)
    for p in supports:
        cells, counts = np.unique(np.concatenate(seen[id(p)]), axis=0, return_counts=True)
        cells, counts = cells[counts >= MIN_FRAMES], counts[counts >= MIN_FRAMES]
        seen_by = _views_seeing((cells + 0.5) * cell, maps, intrinsics, views, m_per_unit, CELL_M)
        cells = cells[counts >= MIN_HIT_SHARE * seen_by]
        for part in _connected_parts(cells):
            if len(part) >= MIN_CELLS:
                boxes.append((p.label, part.min(axis=0) * cell, (part.max(axis=0) + 1) * cell))
    return _merged(boxes, JOIN_M / m_per_unit)


def _merged(boxes: list, gap: float) -> list:
    """Boxes on the same support closer than gap joined into one: an object's surface often comes out as a few
    parts (a can's side and top), and each part's box would be fused into the same object again."""
    boxes = list(boxes)
    joined = True
    while joined:
        joined = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                (la, lo_a, hi_a), (lb, lo_b, hi_b) = boxes[i], boxes[j]
                if la == lb and boxes_overlap((lo_a - gap, hi_a + gap), (lo_b, hi_b)):
                    boxes[i] = (la, np.minimum(lo_a, lo_b), np.maximum(hi_a, hi_b))
                    del boxes[j]
                    joined = True
                    break
            if joined:
                break
    return boxes


def _views_seeing(points: np.ndarray, depths: list, intr: Intrinsics, cameras: list, m_per_unit: float,
                  tolerance_m: float) -> np.ndarray:
    """How many of the depth maps see each point (N, 3): in the image and not behind what the map measured there."""
    count = np.zeros(len(points), np.int64)
    for depth, cam in zip(depths, cameras):
        cam_from_world = np.linalg.inv(np.asarray(cam, float))
        z_m = (points @ cam_from_world[2, :3] + cam_from_world[2, 3]) * m_per_unit
        uv = project(intr, cam_from_world, points)  # NaN behind the camera
        front = np.isfinite(uv).all(axis=1)
        u, v = np.full(len(points), -1), np.full(len(points), -1)
        u[front], v[front] = np.rint(uv[front]).astype(np.int64).T
        inside = front & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        measured = depth[v[inside], u[inside]]
        seen = np.zeros(len(points), bool)
        seen[inside] = np.isfinite(measured) & (measured >= z_m[inside] - tolerance_m)
        count += seen
    return count


def _connected_parts(cells: np.ndarray) -> list[np.ndarray]:
    """Groups of integer cells (N, 3) connected through faces, edges or corners."""
    if not len(cells):
        return []
    lo = cells.min(axis=0) - 1
    span = cells.max(axis=0) - lo + 2
    key = ((cells[:, 0] - lo[0]) * span[1] + (cells[:, 1] - lo[1])) * span[2] + (cells[:, 2] - lo[2])
    order = np.argsort(key)
    sorted_key = key[order]
    src, dst = [], []
    for offset in np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3):
        shifted = key + (offset[0] * span[1] + offset[1]) * span[2] + offset[2]
        j = np.minimum(np.searchsorted(sorted_key, shifted), len(key) - 1)
        hit = sorted_key[j] == shifted
        src.append(np.flatnonzero(hit))
        dst.append(order[j[hit]])
    src, dst = np.concatenate(src), np.concatenate(dst)
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(len(cells), len(cells)))
    n, labels = connected_components(graph, directed=False)
    return [cells[labels == k] for k in range(n)]


def fusion_crops(cluster_box, support, found: list, used: set, supports: dict) -> list:
    """(support plane, box) crops to fuse an unknown cluster's occluders in.

    The objects the depth measured inside the cluster's box (`found`: (support label, lo, hi)), each in its own
    tight box, since a sparse cluster often spans neighbours and stray points (orbit_320: one 0.7 m cluster
    for a 7 cm can and a 14 cm box); their indices are added to `used`, and boxes an earlier cluster took are
    not fused again (an empty list: everything the depth found there has its occluder). Parts of the cluster
    the depth found nothing at (an object under MIN_HEIGHT_M) get no crop. The cluster's own box on its
    support when the depth found nothing inside it at all."""
    inside = [k for k, (_, lo, hi) in enumerate(found) if boxes_overlap((lo, hi), cluster_box)]
    if not inside:
        return [(support, cluster_box)]
    mine = [k for k in inside if k not in used]
    used.update(mine)
    return [(supports[found[k][0]], tuple(found[k][1:])) for k in mine]


def boxes_overlap(a, b) -> bool:
    """Whether boxes a and b, each (lo, hi), share a point."""
    return bool(np.all(np.asarray(a[0]) <= b[1]) and np.all(np.asarray(a[1]) >= b[0]))


def boxes_mostly_inside(found: list, box, min_fraction: float = 0.5) -> list[int]:
    """Indices of the `found` boxes ((support label, lo, hi)) at least min_fraction of whose volume lies in box
    ((lo, hi)): the same object. A box two objects share (the fitted one and a neighbour touching it) is
    mostly outside either's own box, and is kept."""
    lo, hi = (np.asarray(b, float) for b in box)
    out = []
    for k, (_, f_lo, f_hi) in enumerate(found):
        f_lo, f_hi = np.asarray(f_lo, float), np.asarray(f_hi, float)
        common = np.prod(np.clip(np.minimum(hi, f_hi) - np.maximum(lo, f_lo), 0.0, None))
        if common >= min_fraction * np.prod(f_hi - f_lo):
            out.append(k)
    return out
