"""Jobs shared by the batch command and the operators: compute in core, then write Blender data.

`compute_*` functions touch no bpy (the operators run them on a worker thread);
`apply_*` functions run on the main thread and write the scene; `save_outputs` writes the
.blend, points.ply and report.json atomically, report last.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import bpy

from ..core import pipeline
from ..core.atomic import atomic_path, write_json
from ..core.pointio import write_ply
from ..core.progress import CancelFn, ProgressFn, never_cancel, no_progress
from ..core.report import ReportInputs, build_report
from . import scene_writer

EXTENSION_ROOT = Path(__file__).resolve().parents[1]
SAMPLE_FOOTAGE = EXTENSION_ROOT / "blend_assets" / "sample" / "demo_clip.mp4"
SAMPLE_GALLERY = EXTENSION_ROOT / "blend_assets" / "gallery"


def extension_version() -> str:
    with open(EXTENSION_ROOT / "blender_manifest.toml", "rb") as f:
        return tomllib.load(f)["version"]


@dataclass
class AppliedScene:
    clip: bpy.types.MovieClip
    camera: bpy.types.Object
    track_count: int = 0


def compute(footage_path: str, options: pipeline.ProcessOptions,
            progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> pipeline.CoreResult:
    """Everything that needs no Blender; safe on a worker thread."""
    return pipeline.run_core(footage_path, options, progress, should_cancel)


def apply_to_scene(scene: bpy.types.Scene, result: pipeline.CoreResult) -> AppliedScene:
    """Write the footage, camera, solve and points into `scene` (main thread only)."""
    clip = scene_writer.load_footage(scene, result.footage)
    cam = scene_writer.ensure_camera(scene, clip)
    rec = result.reconstruction
    scene_writer.apply_intrinsics(cam, clip, rec.intrinsics if rec is not None else result.intrinsics)
    applied = AppliedScene(clip, cam)
    if rec is not None:
        scene_writer.animate_camera(cam, rec)
        scene_writer.write_points(scene, rec)
        applied.track_count = scene_writer.write_tracks(clip, rec)
        settings = scene.ar_scene
        settings.frames_registered = len(rec.frames)
        settings.solve_error_px = float(rec.quality.get("mean_reprojection_error_px", 0.0) or 0.0)
    scene_writer.write_planes(scene, result.planes)
    if result.gallery is not None:
        scene_writer.write_fitted_objects(scene, result.objects, result.gallery)
    return applied


def save_outputs(result: pipeline.CoreResult, out_dir: str | Path, save_blend: bool = True) -> dict:
    """Write points.ply, scene.blend and report.json into `out_dir` (each atomically)."""
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rec = result.reconstruction
    outputs: dict[str, str | None] = {"blend": None, "points": None, "preview": None}
    if rec is not None:
        write_ply(out / "points.ply", rec.points_xyz, rec.points_rgb, {"error_px": rec.points_error_px})
        outputs["points"] = "points.ply"
    if save_blend:
        with atomic_path(out / "scene.blend", suffix=".blend") as tmp:
            tmp.unlink()  # Blender would keep an existing file as a .blend1 backup
            bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, compress=True)
        outputs["blend"] = "scene.blend"
    report = build_report(ReportInputs(
        footage=result.footage, intrinsics=rec.intrinsics if rec is not None else result.intrinsics,
        intrinsics_source="solved" if rec is not None else result.intrinsics_source,
        version=extension_version(), frame_range=result.frame_range, reconstruction=rec,
        points_file=outputs["points"], orientation=result.orientation, planes=result.planes_report(),
        objects=result.objects_report(), stages=result.stages, outputs=outputs))
    write_json(out / "report.json", report)
    return report


def process(footage_path: str, out_dir: str, options: pipeline.ProcessOptions | None = None,
            progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> dict:
    """The whole batch job on the current file's scene: compute, apply, save. Returns the report."""
    options = options or pipeline.ProcessOptions()
    result = compute(footage_path, options, progress, should_cancel)
    apply_to_scene(bpy.context.scene, result)
    return save_outputs(result, out_dir)
