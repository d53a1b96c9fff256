"""Physics and the composite preview."""
from __future__ import annotations

from pathlib import Path

import bpy

from ..addon import compositing, preview, rigid_bodies, virtual
from .edit import oriented_result
from ..core.errors import ARSceneError


def _poll_oriented(cls, context) -> bool:
    if not any("ar_normal" in o for o in context.scene.objects) and not context.scene.ar_scene.planes_found:
        cls.poll_message_set("Orient the scene first (Orient & Scale)")
        return False
    return True


class AR_SCENE_OT_simulate(bpy.types.Operator):
    """Drop the Virtual collection's objects onto the real scene: planes and fitted objects are passive colliders"""

    bl_idname = "ar_scene.simulate"
    bl_label = "Simulate Physics"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not virtual.virtual_objects(context.scene):
            cls.poll_message_set("Put the objects to simulate in the 'Virtual' collection")
            return False
        return _poll_oriented(cls, context)

    def execute(self, context):
        try:
            result = oriented_result(context)
        except ARSceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        passive = rigid_bodies.build_passive_proxies(context.scene, result.planes, result.objects, result.gallery,
                                                     result.occluders)
        engine = rigid_bodies.simulate(context.scene, passive)
        self.report({"INFO"}, f"Simulated {len(virtual.virtual_objects(context.scene))} object(s) with {engine}")
        return {"FINISHED"}


class AR_SCENE_OT_render_preview(bpy.types.Operator):
    """Render the virtual content composited over the footage to preview.mp4 in the output folder"""

    bl_idname = "ar_scene.render_preview"
    bl_label = "Render Preview"

    @classmethod
    def poll(cls, context):
        if context.scene.active_clip is None:
            cls.poll_message_set("Import footage first")
            return False
        folder = context.scene.ar_scene.output_dir
        if not folder:
            cls.poll_message_set("Set an output folder")
            return False
        if folder.startswith("//") and not bpy.data.filepath:  # relative to nothing: it would land in Blender's cwd
            cls.poll_message_set("Save the file first, or set an absolute Output folder")
            return False
        return True

    def _target(self, context) -> Path:
        return Path(bpy.path.abspath(context.scene.ar_scene.output_dir)) / "preview.mp4"

    def _distorted(self, context) -> bool:
        cam = context.scene.active_clip.tracking.camera
        return any(abs(k) > 1e-6 for k in (cam.k1, cam.k2, cam.k3))

    def execute(self, context):
        scene = context.scene
        seconds = preview.render_preview(scene, scene.active_clip, self._target(context), self._distorted(context),
                                         samples=scene.ar_scene.preview_samples)
        scene.ar_scene.status = f"Preview rendered in {seconds:.0f} s: {self._target(context)}"
        self.report({"INFO"}, scene.ar_scene.status)
        return {"FINISHED"}

    def invoke(self, context, event):
        """Blender's own render job: progress in the status bar, ESC cancels, the UI stays live."""
        scene = context.scene
        target = self._target(context)
        target.parent.mkdir(parents=True, exist_ok=True)
        compositing.setup_render(scene, scene.ar_scene.preview_samples)
        compositing.setup_compositor(scene, scene.active_clip, self._distorted(context))
        compositing.setup_video_output(scene, str(target))
        return bpy.ops.render.render("INVOKE_DEFAULT", animation=True)


CLASSES = (AR_SCENE_OT_simulate, AR_SCENE_OT_render_preview)
