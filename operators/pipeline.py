"""Run the whole pipeline from the UI: synchronous `execute`, modal `invoke` with a worker thread.

Only the main thread touches bpy: the worker runs the core computation, the timer polls it,
reports progress, and applies the result to the scene when it is done. ESC cancels; nothing
is written to the scene before the computation finishes.
"""
from __future__ import annotations

import threading

import bpy

from ..addon import jobs
from ..core import pipeline
from ..core.errors import ARSceneError, Cancelled


def _options(settings) -> pipeline.ProcessOptions:
    frames = (settings.frame_start, settings.frame_end) if settings.frame_end else None
    return pipeline.ProcessOptions(frames=frames, focal_mm=settings.focal_mm or None,
                                   gallery_dir=bpy.path.abspath(settings.gallery_dir) or None)


class AR_SCENE_OT_run_all(bpy.types.Operator):
    """Run every pipeline step on the imported footage (track, orient, fit, occluders)"""

    bl_idname = "ar_scene.run_all"
    bl_label = "Run All Steps"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not context.scene.ar_scene.footage_path:
            cls.poll_message_set("Import footage first")
            return False
        return True

    def _finish(self, context, result: pipeline.CoreResult) -> None:
        jobs.apply_to_scene(context.scene, result)
        settings = context.scene.ar_scene
        rec = result.reconstruction
        settings.status = (f"Solved {len(rec.frames)} frames" if rec is not None else
                           "; ".join(f"{k}: {v.reason}" for k, v in result.stages.items() if v.status != "done"))

    def execute(self, context):
        settings = context.scene.ar_scene
        try:
            result = jobs.compute(bpy.path.abspath(settings.footage_path), _options(settings))
        except ARSceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._finish(context, result)
        self.report({"INFO"}, settings.status)
        return {"FINISHED"}

    def invoke(self, context, event):
        settings = context.scene.ar_scene
        self._cancel = threading.Event()
        self._state = {"fraction": 0.0, "message": "Starting", "result": None, "error": None}
        path, options = bpy.path.abspath(settings.footage_path), _options(settings)

        def work():
            try:
                self._state["result"] = jobs.compute(path, options, self._progress, self._cancel.is_set)
            except BaseException as exc:  # handed to the main thread, which reports or re-raises it
                self._state["error"] = exc

        self._thread = threading.Thread(target=work, daemon=True)
        self._thread.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _progress(self, fraction: float, message: str) -> None:
        self._state["fraction"], self._state["message"] = fraction, message

    def modal(self, context, event):
        wm = context.window_manager
        if event.type == "ESC":
            self._cancel.set()
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        wm.progress_update(int(self._state["fraction"] * 100))
        context.workspace.status_text_set(f"AR Scene: {self._state['message']} (Esc to cancel)")
        if self._thread.is_alive():
            return {"RUNNING_MODAL"}
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        error = self._state["error"]
        if isinstance(error, Cancelled):
            self.report({"WARNING"}, "Cancelled; the scene is unchanged")
            return {"CANCELLED"}
        if isinstance(error, ARSceneError):
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        if error is not None:
            raise error
        self._finish(context, self._state["result"])
        self.report({"INFO"}, context.scene.ar_scene.status)
        return {"FINISHED"}


CLASSES = (AR_SCENE_OT_run_all,)
