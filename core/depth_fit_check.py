"""Gallery fits checked against a LiDAR capture's depth maps.

Each depth pixel is a sight line from the camera to a surface the phone measured, so the space in between is
empty: a fit that puts solid there is refuted (`depth_free_space`, the free-space check of
`core.fitting_verify` on measured sight lines instead of those to triangulated points). And the top: a sparse
cloud is a thin sample of an object's surface, and a look-alike at its true size (a soup can lying where a
foam brick stands, 1.7 cm taller) explains the points about as well, while the sight lines past it seldom
cross the narrow band between the two tops. The depth maps measured the object's top from above in many
frames: where the fitted model's upper surface stands clearly above the measured one, the cameras saw
through it (`top_gap`). Upper percentiles of the two heights over the same measured points are compared, so
a fit a few millimetres or degrees off (whose edges overhang the table) is not refuted by its edges.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .depth_views import DepthViews
from .fitting_verify import seen_through
from .gallery import GalleryModel


def depth_free_space(model: GalleryModel, world_from_object: np.ndarray, views: DepthViews, margin_m: float,
                     max_rays: int = 4000, rng: np.random.Generator | None = None) -> tuple[int, int]:
    """(depth sight lines that pass the posed model, of which go through it before reaching what they
    measured, beyond margin_m).

    They are tested against the solid less its outer layer of voxels, which overhangs the true surface by
    up to one: thousands of depth pixels graze an object's silhouette, and a can seen along its axis from
    above had 9 % of its exact depth maps' sight lines through its voxels, 0.4 % through their interior."""
    centre, radius, _ = _bounding_sphere(model, world_from_object)
    origins, targets = views.sight_lines(centre, radius)
    return seen_through(model, world_from_object, origins, targets, margin_m, max_rays, rng,
                        solid=model.solid.interior(model.solid.pitch))


def _bounding_sphere(model: GalleryModel, world_from_object: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(centre, radius) of the posed model's bounding sphere in the world, and the pose's scale."""
    world_from_object = np.asarray(world_from_object, float)
    scale = float(np.cbrt(np.linalg.det(world_from_object[:3, :3])))
    centre = world_from_object[:3, :3] @ model.center + world_from_object[:3, 3]
    return centre, 0.5 * float(np.linalg.norm(model.extents)) * scale, scale


@dataclass
class TopCheck:
    """How far the fitted model's top stands above the measured top (metres; negative: below), over `points`
    depth points measured on or over its footprint by cameras looking down on it."""

    gap_m: float
    points: int


def top_gap(model: GalleryModel, world_from_object: np.ndarray, up, support_offset: float, views: DepthViews,
            min_elevation_deg: float, percentile: float = 95.0) -> TopCheck:
    """The model's upper surface against the depth maps, at the measured points over its footprint.

    up: unit world up (the support plane's normal), support_offset: the plane's `up · x + offset = 0`. Only
    cameras that look down on the model's top at min_elevation_deg or more count: the highest surfaces they
    measured over its footprint are its top (a camera level with it sees only its sides). Each point's model
    height is found by a vertical ray from above (`SolidGrid.first_hit`)."""
    up = np.asarray(up, float)
    world_from_object = np.asarray(world_from_object, float)
    centre, radius, scale = _bounding_sphere(model, world_from_object)
    surface = model.points @ world_from_object[:3, :3].T + world_from_object[:3, 3]
    top = float(np.max(surface @ up)) + support_offset
    top_centre = centre + (top - (centre @ up + support_offset)) * up
    above = []
    for k, cam in enumerate(views.cameras):
        sight = np.asarray(cam, float)[:3, 3] - top_centre
        rise = float(sight @ up)
        if rise > np.tan(np.radians(min_elevation_deg)) * float(np.linalg.norm(sight - rise * up)):
            above.append(k)
    _, measured = views.subset(above).sight_lines(centre, radius)
    if len(measured) == 0:
        return TopCheck(0.0, 0)
    # each vertical ray starts above the model's top, over the measured point
    height = measured @ up + support_offset
    start = measured + np.outer(top + radius - height, up)
    object_from_world = np.linalg.inv(world_from_object)
    origins = start @ object_from_world[:3, :3].T + object_from_world[:3, 3]
    down = -(object_from_world[:3, :3] @ up) * scale  # unit length in the object frame
    n = len(origins)
    travel = model.solid.first_hit(origins, np.broadcast_to(down, origins.shape), np.zeros(n),
                                   np.full(n, 2.0 * radius / scale))
    hit = np.isfinite(travel)
    if not hit.any():
        return TopCheck(0.0, 0)
    model_height = (top + radius) - travel[hit] * scale
    gap = np.percentile(model_height, percentile) - np.percentile(height[hit], percentile)
    return TopCheck(float(gap) * views.m_per_unit, int(hit.sum()))
