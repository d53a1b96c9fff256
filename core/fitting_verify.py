"""Free-space check of a fitted object against the camera views.

A point the cameras saw *through* the place where the fit puts a solid object contradicts the fit: for every
observation (point, frame) whose sight line from the camera crosses the object's bounding sphere, march the ray
through the entry's solid voxels (mesh frame) and count the points seen clearly behind its first solid voxel.
Targets inside the solid or within the margin of its surface are skipped: noisy points of the object itself.
"""
from __future__ import annotations

import numpy as np

from .camera import invert_rigid, project
from .gallery import GalleryModel
from .gallery_mesh import SolidGrid


def free_space_violations(model: GalleryModel, world_from_object: np.ndarray, points_world: np.ndarray,
                          own_points: np.ndarray, cameras: list, observations: np.ndarray, margin_m: float,
                          max_rays: int = 4000, rng: np.random.Generator | None = None,
                          solid: SolidGrid | None = None) -> tuple[int, int]:
    """(sight lines that pass the object, of which seen through it). `own_points` are skipped (they lie on it);
    solid: the volume the lines must not cross (default: the model's)."""
    obs = np.asarray(observations)
    if obs.ndim != 2 or len(obs) == 0:
        return 0, 0
    point_idx = obs[:, 0].astype(np.int64)
    frame = obs[:, 1].astype(np.int64)
    valid = (point_idx >= 0) & (point_idx < len(points_world)) & (frame >= 1) & (frame <= len(cameras))
    valid[valid] &= ~np.isin(point_idx[valid], own_points)
    point_idx, frame = point_idx[valid], frame[valid]
    centres = np.full((len(cameras), 3), np.nan)
    for i, cam in enumerate(cameras):
        if cam is not None:
            centres[i] = np.asarray(cam[0], dtype=np.float64)[:3, 3]
    origin = centres[frame - 1]
    target = points_world[point_idx]
    keep = np.all(np.isfinite(origin), axis=1)
    return seen_through(model, world_from_object, origin[keep], target[keep], margin_m, max_rays, rng, solid)


def seen_through(model: GalleryModel, world_from_object: np.ndarray, origins_world: np.ndarray,
                 targets_world: np.ndarray, margin_m: float, max_rays: int = 4000,
                 rng: np.random.Generator | None = None, solid: SolidGrid | None = None) -> tuple[int, int]:
    """(sight lines from the origins to the targets they saw that pass the object, of which go through it):
    tracked points and their cameras, or depth pixels and theirs (`core.depth_fit_check`). solid: the volume
    the lines must not cross (default: the model's)."""
    solid = model.solid if solid is None else solid
    if len(targets_world) == 0:
        return 0, 0
    object_from_world = np.linalg.inv(world_from_object)  # a similarity when the scene's scale is not known
    o = np.asarray(origins_world, float) @ object_from_world[:3, :3].T + object_from_world[:3, 3]
    x = np.asarray(targets_world, float) @ object_from_world[:3, :3].T + object_from_world[:3, 3]
    # Points in the object or on its surface are its own (noisy, or left out of the cluster), not points seen
    # through it: only points clearly outside it testify to free space. One such point tracked over many
    # frames would otherwise weigh like many.
    near_surface, _ = model.tree.query(x, distance_upper_bound=margin_m)
    outside = ~solid.contains(x) & ~np.isfinite(near_surface)
    o, x = o[outside], x[outside]
    centre = model.center
    radius = 0.5 * float(np.linalg.norm(model.extents))
    seg = x - o
    length = np.linalg.norm(seg, axis=1)
    direction = seg / np.maximum(length, 1e-12)[:, None]
    along = np.einsum("ij,ij->i", centre - o, direction)
    closest = np.linalg.norm(o + direction * along[:, None] - centre, axis=1)
    # The sight line passes the sphere and the point lies beyond the object's near side.
    passing = (closest < radius) & (along > 0) & (length > along - radius)
    o, direction, length = o[passing], direction[passing], length[passing]
    if len(o) > max_rays:
        pick = (rng or np.random.default_rng(0)).choice(len(o), max_rays, replace=False)
        o, direction, length = o[pick], direction[pick], length[pick]
    if len(o) == 0:
        return 0, 0
    along = np.einsum("ij,ij->i", centre - o, direction)
    t_min = np.maximum(along - radius, 0.0)
    t_max = np.maximum(np.minimum(along + radius, length - margin_m), t_min)
    first = solid.first_hit(o, direction, t_min, t_max)
    return int(len(o)), int(np.sum(first < length - margin_m))


def moving_frames(corners_world: np.ndarray, cameras: list, moving_observations: np.ndarray,
                  min_tracks: int = 5) -> list[int]:
    """Frames in which at least min_tracks independently moving 2D tracks fall inside the image footprint (the
    bounding rectangle of the projected corners) of an object: it, or something in front of it, moved there."""
    mov = np.asarray(moving_observations, dtype=np.float64).reshape(-1, 4)
    out = []
    for f in np.unique(mov[:, 1]).astype(int).tolist():
        if not 1 <= f <= len(cameras) or cameras[f - 1] is None:
            continue
        world_from_cam, intr = cameras[f - 1]
        uv = project(intr, invert_rigid(world_from_cam), corners_world)
        if np.isnan(uv).any():
            continue  # partly behind the camera: no usable footprint
        u, v = uv[:, 0], uv[:, 1]
        sel = mov[mov[:, 1] == f]
        inside = (sel[:, 2] >= u.min()) & (sel[:, 2] <= u.max()) & (sel[:, 3] >= v.min()) & (sel[:, 3] <= v.max())
        if inside.sum() >= min_tracks:
            out.append(f)
    return out
