"""The artist's Set Floor and Set Scale, kept in the .blend and replayed on every result computed later.

A result recomputed from scratch (a reopened file, Fit Gallery or Build Occluders after an edit) is oriented
afresh by the pipeline; without the replay it silently dropped the edits, or applied a new one measured in
the edited scene to the unedited result. The edits are stored in the tracker's own frame (the cached solve
does not change), mapped into the current world with `CoreResult.world_from_recon`, and are idempotent:
replaying them on a result that already has them changes nothing. Track, Orient and Run All clear them.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core import pipeline
from ..core.orient import floor_alignment


def _similarity(result: pipeline.CoreResult) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, rotation, translation) of the result's world_from_recon."""
    w = np.eye(4) if result.world_from_recon is None else np.asarray(result.world_from_recon, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(w[:3, :3])))
    return s, w[:3, :3] / s, w[:3, 3]


def record_floor(scene: bpy.types.Scene, result: pipeline.CoreResult, normal_world, offset_world: float) -> None:
    """Keep the plane `normal · x + offset = 0` of the result's world as the floor."""
    s, rot, t = _similarity(result)
    n = np.asarray(normal_world, dtype=np.float64)
    n = n / np.linalg.norm(n)
    settings = scene.ar_scene
    settings.user_floor = (*(rot.T @ n), (float(offset_world) + float(n @ t)) / s)
    settings.user_floor_set = True


def record_scale(scene: bpy.types.Scene, result: pipeline.CoreResult, a_world, b_world, distance_m: float) -> None:
    """Keep `distance_m` as the true distance between two points of the result's world."""
    s, rot, t = _similarity(result)
    a, b = ((np.asarray(p, dtype=np.float64) - t) @ rot / s for p in (a_world, b_world))
    settings = scene.ar_scene
    settings.user_scale_points = (*a, *b)
    settings.user_scale_distance_m = float(distance_m)


def clear(scene: bpy.types.Scene) -> None:
    settings = scene.ar_scene
    settings.user_floor_set = False
    settings.user_scale_distance_m = 0.0


def replay(scene: bpy.types.Scene, result: pipeline.CoreResult) -> None:
    """Apply the scene's recorded floor, then its recorded scale (about the origin, which is on the floor)."""
    settings = scene.ar_scene
    if result.reconstruction is None:
        return
    if result.world_from_recon is None:  # tracked, not oriented: the world is the tracker's frame
        result.world_from_recon = np.eye(4)
    if settings.user_floor_set:
        s, rot, t = _similarity(result)
        n_recon, d_recon = np.array(settings.user_floor[:3]), float(settings.user_floor[3])
        n = rot @ n_recon
        centres = result.reconstruction.world_from_cv_cam[:, :3, 3]
        pipeline.apply_similarity(result, floor_alignment(n, s * d_recon - float(n @ t), centres))
        if result.orientation:
            result.orientation["up"] = {"vector": [0.0, 0.0, 1.0], "source": "user_floor"}
    if settings.user_scale_distance_m > 0.0:
        w = np.asarray(result.world_from_recon, dtype=np.float64)
        a, b = (w[:3, :3] @ np.array(p) + w[:3, 3] for p in (settings.user_scale_points[:3],
                                                             settings.user_scale_points[3:]))
        factor = settings.user_scale_distance_m / float(np.linalg.norm(b - a))
        pipeline.apply_similarity(result, np.diag([factor, factor, factor, 1.0]))
        if result.orientation and result.orientation.get("scale"):
            result.orientation["scale"]["source"] = "user_distance"
