"""The part of a frame that virtual content can change: the render border of a preview frame.

With a transparent film, a pixel that sees no virtual object and no shadow of one renders alpha 0, and
the composite shows the footage there unchanged: path-tracing it is wasted time (most of a preview's
pixels hit a shadow catcher, the dearest surface to shade). The region is a conservative bound built
from the virtual objects' boxes, grown for the soft contact shadows the world light casts, and the
corners of those boxes cast by each light onto each catcher plane. It is only an optimisation, so any
doubt (a point behind the camera, a light grazing a catcher, a region covering most of the frame)
gives None: render the whole frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from .fitting_cluster import box_corners
from .occluders import plane_basis
from .polygon import signed_area
from .planes import fit_plane

# The world light darkens a catcher near an object: a size beyond the footprint of an object resting on
# it, or under an object three sizes up, the occluded share of the sky is about 3 % (a sphere), under
# the noise of a preview. The soft shadow widens with the gap between object and catcher.
AMBIENT_REACH = 1.0
AMBIENT_HEIGHT = 3.0
GRAZING_COS = 1e-3  # a light this close to parallel with a catcher casts shadows to the horizon
FLAT_M = 1e-3  # a catcher mesh thinner than this along its normal is a plane
CONVEX_SHARE = 0.98  # a flat mesh covering this much of its convex hull hides what lies behind the hull


@dataclass(frozen=True)
class Light:
    """A shadow-casting light in world coordinates: a sun (`direction` the light travels, unit) or a
    point-like light (`position`); `spread_rad` is the angular diameter that softens a sun's shadow."""

    direction: np.ndarray | None = None
    position: np.ndarray | None = None
    spread_rad: float = 0.0


@dataclass(frozen=True)
class Catcher:
    """A flat shadow catcher: its plane (`normal · x + offset = 0`) and, when the mesh is convex, its outline
    (world vertices, counter-clockwise about the normal), which hides from the camera what lies behind it."""

    normal: np.ndarray
    offset: float
    outline: np.ndarray | None = None


def catcher_from_mesh(vertices_world: np.ndarray, faces: list) -> Catcher | None:
    """The catcher a mesh makes, or None when it is not flat (its shadows cannot be bounded by a plane)."""
    verts = np.asarray(vertices_world, float).reshape(-1, 3)
    if len(verts) < 3:
        return None
    normal, offset = fit_plane(verts)
    if np.abs(verts @ normal + offset).max() > FLAT_M:
        return None
    flat = verts @ plane_basis(normal).T
    area = sum(abs(signed_area(flat[list(f)])) for f in faces)  # shoelace: right for concave n-gons too
    try:
        hull = ConvexHull(flat)
    except Exception:  # degenerate (collinear) outline: a plane, but it hides nothing
        return Catcher(normal, offset)
    convex = area >= CONVEX_SHARE * hull.volume  # a 2-D hull's volume is its area
    return Catcher(normal, offset, verts[hull.vertices] if convex else None)


def hidden_behind(points: np.ndarray, eye: np.ndarray, catcher: Catcher) -> bool:
    """Whether the catcher's outline hides every point from `eye`: each sight line crosses the plane inside it.

    The outline is convex, so the points' convex hull (a shadow) is then hidden too."""
    if catcher.outline is None or len(points) == 0:
        return False
    side_eye = catcher.normal @ eye + catcher.offset
    side = points @ catcher.normal + catcher.offset
    if side_eye == 0 or np.any(side * side_eye >= 0):
        return False  # a point on the camera's side (or on the plane) is not behind it
    crossing = eye + (side_eye / (side_eye - side))[:, None] * (points - eye)
    axes = plane_basis(catcher.normal)
    q = (crossing - catcher.outline[0]) @ axes.T
    ring = (catcher.outline - catcher.outline[0]) @ axes.T
    edges = np.roll(ring, -1, axis=0) - ring
    rel = q[:, None, :] - ring[None]
    cross = edges[None, :, 0] * rel[..., 1] - edges[None, :, 1] * rel[..., 0]
    return bool(np.all(cross >= 0))


def _square(points: np.ndarray, axes: np.ndarray, half: np.ndarray | float) -> np.ndarray:
    """Each point widened to the corners of a square of half-side `half` (scalar or per point) in `axes`."""
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], float)
    offsets = (signs @ axes)[None] * np.reshape(half, (-1, 1, 1))
    return (points[:, None, :] + offsets).reshape(-1, 3)


def influence_points(boxes_world: list[tuple[np.ndarray, np.ndarray]], lights: list[Light],
                     catchers: list[Catcher], eye: np.ndarray | None = None) -> np.ndarray | None:
    """World points whose projections bound every pixel virtual content can change.

    Per box: its corners; on each catcher plane within AMBIENT_HEIGHT sizes,
    its footprint grown by AMBIENT_REACH sizes plus the gap (the world light's soft shadow); and its
    corners cast along each light onto each catcher, widened by the light's penumbra (an upper bound:
    the cone's slant stretch in both plane axes). With the camera centre `eye`, a shadow that another
    catcher hides from it entirely (under a table top) is left out. None when a shadow runs to the horizon.
    """
    points = [np.zeros((0, 3))]
    for lo, hi in boxes_world:
        corners = box_corners(np.asarray(lo, float), np.asarray(hi, float))
        size = float(np.max(corners.max(axis=0) - corners.min(axis=0)))
        points.append(corners)
        for catcher in catchers:
            normal, offset = np.asarray(catcher.normal, float), catcher.offset
            axes = plane_basis(normal)
            others = [c for c in catchers if c is not catcher] if eye is not None else []

            def add(group: np.ndarray) -> None:
                if not any(hidden_behind(group, eye, c) for c in others):
                    points.append(group)

            height = corners @ normal + offset
            gap = float(np.min(np.abs(height))) if np.all(height > 0) or np.all(height < 0) else 0.0
            if gap <= AMBIENT_HEIGHT * size:
                add(_square(corners - height[:, None] * normal, axes, AMBIENT_REACH * size + gap))
            for light in lights:
                rays = (np.broadcast_to(light.direction, corners.shape) if light.direction is not None
                        else corners - light.position)
                rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
                facing = rays @ normal
                toward = height * facing < 0  # the ray runs from the corner onto the plane
                if np.any(np.abs(facing) < GRAZING_COS):
                    return None
                t = -height[toward] / facing[toward]
                cast = corners[toward] + t[:, None] * rays[toward]
                add(_square(cast, axes, t * np.tan(light.spread_rad / 2) / np.abs(facing[toward])))
    return np.concatenate(points)


def border_from_view(view_xyz: np.ndarray, margin: float = 0.02, full_above: float = 0.75
                     ) -> tuple[float, float, float, float] | None:
    """(min_x, max_x, min_y, max_y) in the frame's normalised coordinates (0..1 from the bottom left,
    as Blender's render border) bounding points given as (x, y, depth) in that frame, padded by `margin`.

    None (render the whole frame) when a point is at or behind the camera, where its projection says
    nothing, or when the border would cover more than `full_above` of the frame.
    """
    view_xyz = np.asarray(view_xyz, float).reshape(-1, 3)
    if len(view_xyz) == 0:
        return 0.0, margin, 0.0, margin  # nothing virtual: a sliver, the rest of the frame is footage
    if np.any(view_xyz[:, 2] <= 1e-6):
        return None
    lo = np.clip(view_xyz[:, :2].min(axis=0) - margin, 0.0, 1.0)
    hi = np.clip(view_xyz[:, :2].max(axis=0) + margin, 0.0, 1.0)
    lo = np.minimum(lo, 1.0 - margin)  # a region wholly off one edge still keeps a sliver to render
    hi = np.maximum(hi, lo + margin)
    if float(np.prod(hi - lo)) > full_above:
        return None
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])
