"""The pipeline's in-memory results per scene, so each UI step builds on the previous ones.

A result is rebuilt transparently when missing (a reopened .blend): tracking comes back from
the on-disk cache, later steps are cheap to redo.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core import pipeline
from ..core.sidecar_table import parse_columns
from ..core.sidecars import capture_folder_of
from . import preferences

_results: dict[str, pipeline.CoreResult] = {}


def cache_dir() -> str:
    prefs = preferences.get()
    if prefs is not None and prefs.cache_dir:
        return bpy.path.abspath(prefs.cache_dir)
    return bpy.utils.extension_path_user(preferences.package_name(), path="cache", create=True)


def options_from_scene(scene: bpy.types.Scene, **overrides) -> pipeline.ProcessOptions:
    s = scene.ar_scene
    prefs = preferences.get()
    frames = (s.frame_start, s.frame_end) if s.frame_end else ((s.frame_start, 0) if s.frame_start > 1 else None)
    gallery = s.gallery_dir or next((g.path for g in prefs.galleries if g.path), "") if prefs else s.gallery_dir
    opts = pipeline.ProcessOptions(frames=frames, focal_mm=s.focal_mm or None,
                                   camera_height_m=s.camera_height_m or None,
                                   gallery_dir=bpy.path.abspath(gallery) if gallery else None,
                                   dilation_mm=s.dilation_mm, cache_dir=cache_dir(),
                                   proxy_max_side=prefs.proxy_max_side if prefs else 960,
                                   threads=prefs.worker_threads if prefs else 0,
                                   sidecar=bpy.path.abspath(s.sidecar_path) if s.sidecar_path else None,
                                   sidecar_options=_phone_data_options(s))
    if s.user_scale_distance_m > 0.0:  # Set Scale: a measured scale, which the gallery is then fitted at
        pts = np.array(s.user_scale_points, dtype=np.float64)
        opts.user_distance = (pts[:3], pts[3:], float(s.user_scale_distance_m))
    for key, value in overrides.items():
        setattr(opts, key, value)
    return opts


def _phone_data_options(s) -> dict:
    """The pose convention, units and column names, for a log file only: a capture's are its app's, and the steps
    would refuse the capture for a convention left set from an earlier file."""
    if capture_folder_of(bpy.path.abspath(s.sidecar_path)):
        return {}
    chosen = {"convention": s.sidecar_convention, "time_unit": s.sidecar_time_unit,
              "accel_unit": s.sidecar_accel_unit, "gyro_unit": s.sidecar_gyro_unit}
    options = {key: value for key, value in chosen.items() if value != "AUTO"}
    items = [item for item in s.sidecar_columns.split(";") if item.strip()]
    if items:
        options["columns"] = parse_columns(items)
    return options


def get(scene: bpy.types.Scene) -> pipeline.CoreResult | None:
    result = _results.get(scene.name)
    if result is not None and result.footage.path != bpy.path.abspath(scene.ar_scene.footage_path):
        return None
    return result


def put(scene: bpy.types.Scene, result: pipeline.CoreResult) -> None:
    _results[scene.name] = result


def clear() -> None:
    _results.clear()
