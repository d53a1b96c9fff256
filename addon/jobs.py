"""Jobs shared by the batch command and the operators: compute in core, then write Blender data.

`compute_*` functions touch no bpy (the operators run them on a worker thread);
`apply_*` functions run on the main thread and write the scene; `save_outputs` writes the
.blend, points.ply and report.json atomically, report last.
"""
from __future__ import annotations

import tomllib
import copy
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..core import pipeline
from ..core.atomic import atomic_path, write_json
from ..core.fitting_cluster import box_corners
from ..core.planes import interior_point
from ..core.pointio import write_ply
from ..core.progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress, sub_progress
from ..core.report import ReportInputs, StageStatus, build_report
from . import compositing, preview, rigid_bodies, scene_writer, virtual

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
    passive_bodies: list = field(default_factory=list)


def compute(footage_path: str, options: pipeline.ProcessOptions,
            progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> pipeline.CoreResult:
    """Everything that needs no Blender; safe on a worker thread."""
    return pipeline.run_core(footage_path, options, progress, should_cancel)


#: The UI's steps, in pipeline order; running one runs whatever it needs before it.
STEPS = ("track", "orient", "fit_gallery", "occluders")


def compute_steps(footage_path: str, options: pipeline.ProcessOptions, upto: str,
                  progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> pipeline.CoreResult:
    """Run every step up to `upto` into a fresh result (tracking comes from the disk cache when the
    footage and settings are unchanged), so a cancelled or failed step leaves nothing half-updated."""
    level = STEPS.index(upto)
    result = pipeline.prepare(footage_path, options)
    if level >= 2:  # a gallery fit will run
        pipeline.check_gallery(options)
    pipeline.run_tracking(result, options, sub_progress(progress, 0.0, 0.7), should_cancel)
    if level >= 1:
        check_cancel(should_cancel)
        fit_options = copy.copy(options)
        if level == 1:
            fit_options.gallery_dir = None
        pipeline.run_orient_and_fit(result, fit_options, sub_progress(progress, 0.7, 0.95), should_cancel)
    if level >= 3:
        pipeline.run_occluders(result, options)
    progress(1.0, "Done")
    return result


def apply_to_scene(scene: bpy.types.Scene, result: pipeline.CoreResult) -> AppliedScene:
    """Write the footage, camera, solve and points into `scene` (main thread only)."""
    clip = scene_writer.load_footage(scene, result.footage, result.frame_range)
    cam = scene_writer.ensure_camera(scene, clip)
    rec = result.reconstruction
    scene_writer.apply_intrinsics(cam, clip, rec.intrinsics if rec is not None else result.intrinsics)
    applied = AppliedScene(clip, cam)
    settings = scene.ar_scene
    if rec is not None:
        scene_writer.animate_camera(cam, rec, result.footage)
        scene_writer.write_points(scene, rec)
        applied.track_count = scene_writer.write_tracks(clip, rec, result.footage)
        settings.frames_registered = len(rec.frames)
        settings.solve_error_px = float(rec.quality.get("mean_reprojection_error_px", 0.0) or 0.0)
        settings.solve_mode = rec.mode
        settings.worst_frame, settings.worst_frame_error_px = _worst_frame(rec, result.footage)
    settings.planes_found = len(result.planes)
    settings.scale_source = (result.orientation or {}).get("scale", {}).get("source", "") if result.orientation else ""
    settings.objects_fitted = sum(o.gallery_id is not None for o in result.objects)
    settings.occluders_built = len(result.occluders)
    settings.last_error = ""
    # every generated set is rewritten, empty when its step has not run: a re-run of an earlier step (a new
    # track, a new orientation) leaves nothing of the old world behind
    scene_writer.write_planes(scene, result.planes)
    fitted = scene_writer.write_fitted_objects(scene, result.objects, result.gallery)
    scene_writer.write_occluders(scene, result.occluders, fitted)
    if result.stages.get("orient") and result.stages["orient"].status != "skipped":
        scene_writer.ensure_lighting(scene)
        applied.passive_bodies = rigid_bodies.build_passive_proxies(scene, result.planes, result.objects,
                                                                    result.gallery, result.occluders)
        compositing.setup_render(scene)
        compositing.setup_compositor(scene, clip, distorted=_is_distorted(result))
    else:
        scene_writer.clear_generated(scene_writer.generated_collection(scene, "physics"))
    return applied


def apply_edited_objects(scene: bpy.types.Scene, result: pipeline.CoreResult,
                         options: pipeline.ProcessOptions) -> AppliedScene:
    """Write `result` after its objects were changed by hand (another entry, a verified pose, a new scale): their
    occluders are built again first where the occluder step had run, so no holdout stays where an object was."""
    if result.stages.get("occluders") is not None:
        pipeline.run_occluders(result, options)
    return apply_to_scene(scene, result)


def _worst_frame(rec, footage) -> tuple[int, float]:
    """(scene frame, error px) of the registered frame with the largest mean reprojection error; (0, 0) if none."""
    errors = np.where(np.isfinite(rec.frame_error_px), rec.frame_error_px, -1.0)
    if not len(errors) or errors.max() < 0:
        return 0, 0.0
    i = int(np.argmax(errors))
    return int(footage.blender_frames()[rec.frames[i] - 1]), float(errors[i])


def _is_distorted(result: pipeline.CoreResult) -> bool:
    rec = result.reconstruction
    return rec is not None and any(abs(k) > 1e-6 for k in rec.intrinsics.distortion_params)


def demo_sample_points(result: pipeline.CoreResult, clearance_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Where the demo's virtual samples go: on the support just behind the first real object as seen from
    the first frame, clear of it by `clearance_m` (so it is partly hidden and does not start inside the
    object's rigid-body proxy), and above the table top's innermost point (so the ball lands on it and
    stays there)."""
    rec = result.reconstruction
    supports = [p for p in result.planes if p.label == "table"] or [p for p in result.planes if p.label == "floor"]
    drop = interior_point(supports[0].polygon, supports[0].normal) if supports else np.zeros(3)
    real = [o for o in result.objects if o.gallery_id is not None] or list(result.objects)
    if not real:
        return drop + np.array([2.0 * clearance_m, 0.0, 0.0]), drop
    obj = real[0]
    target = np.asarray(obj.world_from_object)[:3, 3].copy()
    view = target - rec.world_from_cv_cam[0][:3, 3]
    view[2] = 0.0
    view /= max(np.linalg.norm(view), 1e-9)
    reach = float(np.max((_object_extent(result, obj) - target) @ view))
    behind = target + (max(reach, 0.0) + clearance_m) * view
    behind[2] = drop[2] if supports else 0.0
    return behind, drop


def _object_extent(result: pipeline.CoreResult, obj) -> np.ndarray:
    """World points spanning a real object: its posed gallery scan, or an unknown object's box corners."""
    if obj.gallery_id is not None and result.gallery is not None:
        world = np.asarray(obj.world_from_object)
        return result.gallery.load_model(obj.gallery_id).points @ world[:3, :3].T + world[:3, 3]
    if obj.bbox_world is not None:
        return box_corners(*obj.bbox_world)
    return np.asarray(obj.world_from_object)[None, :3, 3]


def save_outputs(result: pipeline.CoreResult, out_dir: str | Path, save_blend: bool = True,
                 preview_file: str | None = None) -> dict:
    """Write points.ply, scene.blend and report.json into `out_dir` (each atomically)."""
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rec = result.reconstruction
    outputs: dict[str, str | None] = {"blend": None, "points": None, "preview": preview_file}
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
        intrinsics_source=("solved" if rec is not None and result.intrinsics_source != "capture"
                           else result.intrinsics_source),
        version=extension_version(), frame_range=result.frame_range, reconstruction=rec,
        points_file=outputs["points"], orientation=result.orientation, planes=result.planes_report(),
        objects=result.objects_report(), occluders=[o.to_report() for o in result.occluders], sidecar=result.sidecar,
        stages=result.stages, outputs=outputs))
    write_json(out / "report.json", report)
    return report


def process(footage_path: str, out_dir: str, options: pipeline.ProcessOptions | None = None,
            progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel,
            demo_samples: bool = False) -> dict:
    """The whole batch job on the current file's scene: compute, apply, save. Returns the report."""
    options = options or pipeline.ProcessOptions()
    result = compute(footage_path, options, sub_progress(progress, 0.0, 0.6), should_cancel)
    scene = bpy.context.scene
    applied = apply_to_scene(scene, result)
    oriented = result.stages["orient"].status != "skipped"
    if demo_samples and oriented:
        virtual.add_demo_samples(scene, *demo_sample_points(result))
    if options.simulate and oriented:
        t0 = time.perf_counter()
        engine = rigid_bodies.simulate(scene, applied.passive_bodies, sub_progress(progress, 0.6, 0.7))
        n = len(virtual.virtual_objects(scene))
        result.stages["physics"] = StageStatus("done" if n else "degraded",
                                               f"{engine}: {n} virtual object(s)" if n else
                                               "no objects in the Virtual collection to simulate",
                                               time.perf_counter() - t0)
    elif options.simulate:
        result.stages["physics"] = StageStatus("skipped", "the scene was not oriented (track only)")
    else:
        result.stages["physics"] = StageStatus("skipped", "not asked for (--simulate)")
    preview_file = None
    if options.preview and oriented:
        out = Path(out_dir).resolve()
        seconds = preview.render_preview(scene, applied.clip, out / "preview.mp4", _is_distorted(result),
                                         progress=sub_progress(progress, 0.7, 0.98))
        result.stages["preview"] = StageStatus("done", seconds=seconds)
        preview_file = "preview.mp4"
    elif options.preview:
        result.stages["preview"] = StageStatus("skipped", "the scene was not oriented (track only)")
    else:
        result.stages["preview"] = StageStatus("skipped", "not asked for (--preview)")
    return save_outputs(result, out_dir, preview_file=preview_file)
