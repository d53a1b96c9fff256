"""Import footage: load a clip into the scene (frame range, fps, resolution, camera background)."""
from __future__ import annotations

from pathlib import Path

import bpy

from ..addon import scene_writer
from ..core.errors import ARSceneError
from ..core.footage import open_footage
from ..core.sidecars import capture_folder_of


class AR_SCENE_OT_import_footage(bpy.types.Operator):
    """Import a phone clip, image sequence or capture folder (Stray Scanner: its video with the phone's poses, IMU and
    depth): sets the scene's frame range, fps, resolution and camera background"""

    bl_idname = "ar_scene.import_footage"
    bl_label = "Import Footage"
    bl_options = {"REGISTER", "UNDO"}

    filepath: bpy.props.StringProperty(name="File Path", subtype="FILE_PATH",
                                       description="Video file, one image of a sequence, or a capture folder "
                                                   "(or any file in it)")
    filter_glob: bpy.props.StringProperty(default="*.mp4;*.mov;*.m4v;*.mkv;*.avi;*.webm;*.jpg;*.jpeg;*.png;*.tif;*.tiff;*.exr",
                                          options={"HIDDEN"})

    def execute(self, context):
        path = Path(bpy.path.abspath(self.filepath))
        capture = capture_folder_of(path)
        try:
            info = open_footage(capture / "rgb.mp4" if capture else path)
        except ARSceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        clip = scene_writer.load_footage(context.scene, info)
        # a capture brings its phone data; any other clip starts without (another clip's would not align)
        context.scene.ar_scene.sidecar_path = str(capture.resolve()) if capture else ""
        scene_writer.ensure_camera(context.scene, clip)
        from ..core.camera import Intrinsics

        settings = context.scene.ar_scene
        intr = Intrinsics.phone_default(info.width, info.height, settings.focal_mm or None)
        scene_writer.apply_intrinsics(context.scene.camera, clip, intr)
        settings.status = (f"Imported {info.frame_count} frames, {info.width}×{info.height} at {info.fps:g} fps"
                           + (" with the phone's capture data" if capture else ""))
        self.report({"INFO"}, settings.status)
        return {"FINISHED"}

    def invoke(self, context, event):
        if self.filepath:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


class AR_SCENE_FH_footage(bpy.types.FileHandler):
    """Drop a video onto the 3D Viewport or Clip Editor to import it."""

    bl_idname = "AR_SCENE_FH_footage"
    bl_label = "AR Scene footage"
    bl_import_operator = "ar_scene.import_footage"
    bl_file_extensions = ".mp4;.mov;.m4v;.mkv;.avi;.webm"

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type in {"VIEW_3D", "CLIP_EDITOR"}


CLASSES = (AR_SCENE_OT_import_footage, AR_SCENE_FH_footage)
