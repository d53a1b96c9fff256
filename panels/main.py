"""The "AR Scene" sidebar tab, laid out as the pipeline's steps."""
from __future__ import annotations

import bpy


class _ARScenePanel:
    bl_region_type = "UI"
    bl_category = "AR Scene"


class AR_SCENE_PT_footage_view3d(_ARScenePanel, bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_label = "Footage"
    bl_idname = "AR_SCENE_PT_footage_view3d"

    def draw(self, context):
        draw_footage(self.layout, context)


class AR_SCENE_PT_footage_clip(_ARScenePanel, bpy.types.Panel):
    bl_space_type = "CLIP_EDITOR"
    bl_label = "Footage"
    bl_idname = "AR_SCENE_PT_footage_clip"

    def draw(self, context):
        draw_footage(self.layout, context)


def draw_footage(layout, context) -> None:
    settings = context.scene.ar_scene
    layout.operator("ar_scene.import_footage", icon="FILE_MOVIE")
    if settings.footage_path:
        layout.label(text=bpy.path.basename(settings.footage_path), icon="SEQUENCE")
        scene = context.scene
        layout.label(text=f"Frames {scene.frame_start}–{scene.frame_end}, "
                          f"{scene.render.resolution_x}×{scene.render.resolution_y}")
    col = layout.column(align=True)
    col.prop(settings, "focal_mm")
    row = col.row(align=True)
    row.prop(settings, "frame_start")
    row.prop(settings, "frame_end")
    layout.operator("ar_scene.run_all", icon="PLAY")
    if settings.frames_registered:
        layout.label(text=f"{settings.frames_registered} frames, {settings.solve_error_px:.2f} px")
    if settings.status:
        layout.label(text=settings.status)


CLASSES = (AR_SCENE_PT_footage_view3d, AR_SCENE_PT_footage_clip)
