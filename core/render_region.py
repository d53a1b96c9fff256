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

# The world light darkens a catcher near an object: a size beyond the footprint of an object resting on
# it, or under an object three sizes up, the occluded share of the sky is about 3 % (a sphere), under
# the noise of a preview. The soft shadow widens with the gap between object and catcher.
AMBIENT_REACH = 1.0
AMBIENT_HEIGHT = 3.0
GRAZING_COS = 1e-3  # a light this close to parallel with a catcher casts shadows to the horizon


@dataclass(frozen=True)
class Light:
    """A shadow-casting light in world coordinates: a sun (`direction` the light travels, unit) or a
    point-like light (`position`); `spread_rad` is the angular diameter that softens a sun's shadow."""

    direction: np.ndarray | None = None
    position: np.ndarray | None = None
    spread_rad: float = 0.0


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box [lo, hi]."""
    pick = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=bool)
    return np.where(pick, hi, lo)


def _in_plane_axes(normal: np.ndarray) -> np.ndarray:
    """(2, 3) unit axes spanning the plane with this unit normal."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(normal, u)])


def _square(points: np.ndarray, axes: np.ndarray, half: np.ndarray | float) -> np.ndarray:
    """Each point widened to the corners of a square of half-side `half` (scalar or per point) in `axes`."""
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], float)
    offsets = (signs @ axes)[None] * np.reshape(half, (-1, 1, 1))
    return (points[:, None, :] + offsets).reshape(-1, 3)


def influence_points(boxes_world: list[tuple[np.ndarray, np.ndarray]], lights: list[Light],
                     catchers: list[tuple[np.ndarray, float]]) -> np.ndarray | None:
    """World points whose convex hull holds every point virtual content can change.

    Per box: its corners; on each catcher plane (`normal · x + offset = 0`) within AMBIENT_HEIGHT sizes,
    its footprint grown by AMBIENT_REACH sizes plus the gap (the world light's soft shadow); and its
    corners cast along each light onto each catcher, widened by the light's penumbra (an upper bound:
    the cone's slant stretch in both plane axes). None when a shadow runs to the horizon.
    """
    points = [np.zeros((0, 3))]
    for lo, hi in boxes_world:
        corners = box_corners(np.asarray(lo, float), np.asarray(hi, float))
        size = float(np.max(corners.max(axis=0) - corners.min(axis=0)))
        points.append(corners)
        for normal, offset in catchers:
            normal = np.asarray(normal, float)
            axes = _in_plane_axes(normal)
            height = corners @ normal + offset
            gap = float(np.min(np.abs(height))) if np.all(height > 0) or np.all(height < 0) else 0.0
            if gap <= AMBIENT_HEIGHT * size:
                points.append(_square(corners - height[:, None] * normal, axes, AMBIENT_REACH * size + gap))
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
                points.append(_square(cast, axes, t * np.tan(light.spread_rad / 2) / np.abs(facing[toward])))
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
