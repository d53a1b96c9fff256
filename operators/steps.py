"""The pipeline's steps as operators: Track, Orient, Fit Gallery, Build Occluders, Run All.

`execute` runs synchronously (scripts, `blender -b`); `invoke` runs the same computation on a
worker thread with progress, a status-bar message and ESC to cancel. Only the main thread
touches bpy: the worker computes in core, and the result is applied to the scene when done,
so a cancel leaves the scene exactly as it was.
"""
from __future__ import annotations

import bpy

from ..addon import jobs, session, user_edits
from ..addon.background import BackgroundJob, ModalDriver
from ..core.errors import ARSceneError, Cancelled
from ..core.progress import never_cancel, no_progress


def _needs_footage(cls, context) -> bool:
    if not context.scene.ar_scene.footage_path:
        cls.poll_message_set("Import footage first (Footage panel, or drop a video on the viewport)")
        return False
    return True


class _StepOperator:
    """Shared machinery: subclasses set `step` (one of jobs.STEPS)."""

    bl_options = {"REGISTER", "UNDO"}
    step = "track"
    clears_edits = False  # a step that orients afresh drops Set Floor / Set Scale (addon.user_edits)

    @classmethod
    def poll(cls, context):
        return _needs_footage(cls, context)

    def _job(self, context):
        scene = context.scene
        path = bpy.path.abspath(scene.ar_scene.footage_path)
        options = session.options_from_scene(scene)
        if self.clears_edits:  # oriented afresh: not at the scale of a Set Scale this step drops
            options.user_distance = None
        step = self.step
        return lambda progress, cancel: jobs.compute_steps(path, options, step, progress, cancel)

    def _finish(self, context, result) -> None:
        if self.clears_edits:
            user_edits.clear(context.scene)  # a fresh orientation, asked for: the hand edits were on the old one
        else:
            user_edits.replay(context.scene, result)
        session.put(context.scene, result)
        jobs.apply_to_scene(context.scene, result)
        s = context.scene.ar_scene
        rec = result.reconstruction
        parts = [f"{s.frames_registered} frames, {s.solve_error_px:.2f} px ({rec.mode})"] if rec is not None else []
        if self.step != "track":
            parts.append(f"{s.planes_found} planes, scale from {s.scale_source or 'nothing'}")
        if self.step in ("fit_gallery", "occluders"):
            parts.append(f"{s.objects_fitted} objects fitted")
        if self.step == "occluders":
            parts.append(f"{s.occluders_built} occluders")
        s.status = "; ".join(parts)

    def _fail(self, context, exc: ARSceneError):
        context.scene.ar_scene.last_error = str(exc)
        self.report({"ERROR"}, str(exc))
        return {"CANCELLED"}

    def execute(self, context):
        try:
            result = self._job(context)(no_progress, never_cancel)
        except ARSceneError as exc:
            return self._fail(context, exc)
        self._finish(context, result)
        self.report({"INFO"}, context.scene.ar_scene.status)
        return {"FINISHED"}

    def invoke(self, context, event):
        try:
            work = self._job(context)
        except ARSceneError as exc:  # settings that cannot be used (Phone Data columns), before any work
            return self._fail(context, exc)
        job = BackgroundJob(work, name=f"ar_scene.{self.step}")
        self._driver = ModalDriver(job, context.window_manager, context.window, context.workspace)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        state = self._driver.handle(event.type)
        if state != "DONE":
            return {state}
        try:
            result = self._driver.job.result()
        except Cancelled:
            self.report({"WARNING"}, "Cancelled; the scene is unchanged")
            return {"CANCELLED"}
        except ARSceneError as exc:
            return self._fail(context, exc)
        self._finish(context, result)
        self.report({"INFO"}, context.scene.ar_scene.status)
        return {"FINISHED"}


class AR_SCENE_OT_track(_StepOperator, bpy.types.Operator):
    """Solve the camera from the footage: animated camera, sparse points, and 2D tracks in the clip"""

    bl_idname = "ar_scene.track"
    bl_label = "Track Camera"
    step = "track"
    clears_edits = True


class AR_SCENE_OT_orient(_StepOperator, bpy.types.Operator):
    """Find floor, tables and walls, then orient (Z up, floor at 0) and scale the scene (tracks first if needed)"""

    bl_idname = "ar_scene.orient"
    bl_label = "Orient & Scale"
    step = "orient"
    clears_edits = True


class AR_SCENE_OT_fit_gallery(_StepOperator, bpy.types.Operator):
    """Fit scanned gallery objects to the point cloud (runs the steps before it if needed)"""

    bl_idname = "ar_scene.fit_gallery"
    bl_label = "Fit Gallery"
    step = "fit_gallery"

    @classmethod
    def poll(cls, context):
        if not _needs_footage(cls, context):
            return False
        if not context.scene.ar_scene.gallery_dir:
            cls.poll_message_set("Choose a gallery folder first")
            return False
        return True


class AR_SCENE_OT_build_occluders(_StepOperator, bpy.types.Operator):
    """Build holdout occluders, shadow catchers and rigid-body proxies (runs the steps before it if needed)"""

    bl_idname = "ar_scene.build_occluders"
    bl_label = "Build Occluders"
    step = "occluders"


class AR_SCENE_OT_run_all(_StepOperator, bpy.types.Operator):
    """Run every step on the imported footage: track, orient, fit the gallery (if set) and build occluders"""

    bl_idname = "ar_scene.run_all"
    bl_label = "Run All Steps"
    step = "occluders"
    clears_edits = True


CLASSES = (AR_SCENE_OT_track, AR_SCENE_OT_orient, AR_SCENE_OT_fit_gallery, AR_SCENE_OT_build_occluders,
           AR_SCENE_OT_run_all)
