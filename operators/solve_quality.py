"""Inspect the camera solve: go to the frame it fits worst, where an artist looks first."""
from __future__ import annotations

import bpy


class AR_SCENE_OT_go_to_worst_frame(bpy.types.Operator):
    """Go to the frame the camera solve fits worst (its largest mean reprojection error)"""

    bl_idname = "ar_scene.go_to_worst_frame"
    bl_label = "Go to Worst Frame"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if not context.scene.ar_scene.worst_frame:
            cls.poll_message_set("Track the camera first")
            return False
        return True

    def execute(self, context):
        s = context.scene.ar_scene
        context.scene.frame_set(s.worst_frame)
        self.report({"INFO"}, f"Frame {s.worst_frame}: {s.worst_frame_error_px:.3f} px")
        return {"FINISHED"}


CLASSES = (AR_SCENE_OT_go_to_worst_frame,)
