"""The "AR Scene" sidebar tab in the 3D Viewport and the Clip Editor, laid out as the pipeline's
steps. Each step shows its state and key numbers and a button that runs it (and every step
before it that is needed)."""
from __future__ import annotations

import bpy

from ..addon import virtual
from ..core.sidecars import capture_folder_of


def _numbers(layout, rows) -> None:
    col = layout.column(align=True)
    for text, icon in rows:
        col.label(text=text, icon=icon)


def draw_footage(layout, context) -> None:
    s = context.scene.ar_scene
    layout.operator("ar_scene.import_footage", icon="FILE_MOVIE")
    if s.footage_path:
        scene = context.scene
        _numbers(layout, [(bpy.path.basename(s.footage_path), "SEQUENCE"),
                          (f"Frames {scene.frame_start}–{scene.frame_end}, {scene.render.resolution_x}×"
                           f"{scene.render.resolution_y}", "TIME")])
        col = layout.column(align=True)
        col.prop(s, "sidecar_path")
        if s.sidecar_path and not capture_folder_of(bpy.path.abspath(s.sidecar_path)):  # a capture's are its app's
            col.prop(s, "sidecar_convention", text="")
            row = col.row(align=True)
            for unit in ("sidecar_time_unit", "sidecar_accel_unit", "sidecar_gyro_unit"):
                row.prop(s, unit, text="")
            col.prop(s, "sidecar_columns")
    else:
        layout.label(text="No footage: import a clip or drop one here", icon="INFO")


def draw_track(layout, context) -> None:
    s = context.scene.ar_scene
    col = layout.column(align=True)
    col.prop(s, "focal_mm")
    row = col.row(align=True)
    row.prop(s, "frame_start")
    row.prop(s, "frame_end")
    layout.operator("ar_scene.track", icon="TRACKER")
    if s.frames_registered:
        rows = [(f"{s.frames_registered} frames registered ({s.solve_mode})", "CHECKMARK"),
                (f"Solve error {s.solve_error_px:.3f} px", "DRIVER_DISTANCE")]
        cam = context.scene.camera
        if cam is not None and "ar_reprojection_error_px" in cam:  # animated per frame by the solve
            rows.append((f"Frame {context.scene.frame_current}: {cam['ar_reprojection_error_px']:.3f} px, "
                         f"{int(cam['ar_track_count'])} tracks", "TIME"))
        _numbers(layout, rows)
        if s.worst_frame:
            layout.operator("ar_scene.go_to_worst_frame", icon="FRAME_NEXT",
                            text=f"Worst Frame {s.worst_frame} ({s.worst_frame_error_px:.3f} px)")
    if s.last_error:
        layout.label(text=s.last_error, icon="ERROR")


def draw_orient(layout, context) -> None:
    s = context.scene.ar_scene
    layout.prop(s, "camera_height_m")
    layout.operator("ar_scene.orient", icon="ORIENTATION_GLOBAL")
    if s.planes_found or s.scale_source:
        _numbers(layout, [(f"{s.planes_found} planes", "MESH_PLANE"), (f"Scale from {s.scale_source}", "EMPTY_ARROWS")])
    row = layout.row(align=True)
    row.operator("ar_scene.set_floor", icon="AXIS_TOP")
    col = layout.column(align=True)
    col.prop(s, "scale_distance_m")
    col.operator("ar_scene.set_scale", icon="DRIVER_DISTANCE")


def draw_gallery(layout, context) -> None:
    s = context.scene.ar_scene
    layout.prop(s, "gallery_dir")
    row = layout.row()
    row.template_list("AR_SCENE_UL_gallery", "", context.scene, "ar_scene_gallery", context.scene,
                      "ar_scene_gallery_index", rows=3)
    row.operator("ar_scene.gallery_refresh", text="", icon="FILE_REFRESH")
    layout.operator("ar_scene.gallery_add", icon="ADD")
    layout.operator("ar_scene.fit_gallery", icon="MOD_SHRINKWRAP")
    fitted = [o for o in context.scene.objects if "ar_gallery_id" in o]
    if fitted:
        col = layout.column(align=True)
        for obj in fitted:
            moved = " (moved during the clip)" if obj.get("ar_moving") else ""
            col.label(text=f"{obj['ar_gallery_id']}: score {obj.get('ar_score', 0):.2f}{moved}",
                      icon="ERROR" if moved else "OBJECT_DATA")
        row = layout.row(align=True)
        row.operator("ar_scene.verify_object", icon="CHECKMARK")
        row.operator("ar_scene.refit_object", icon="FILE_REFRESH")
    elif s.objects_fitted == 0 and s.planes_found:
        layout.label(text="No objects fitted yet", icon="INFO")


def draw_occluders(layout, context) -> None:
    s = context.scene.ar_scene
    layout.prop(s, "dilation_mm")
    layout.operator("ar_scene.build_occluders", icon="MOD_MASK")
    if s.occluders_built:
        layout.label(text=f"{s.occluders_built} occluders", icon="CHECKMARK")
    layout.operator("ar_scene.place_on_plane", icon="SNAP_FACE")
    layout.operator("ar_scene.simulate", icon="PHYSICS")
    n = len(virtual.virtual_objects(context.scene))
    layout.label(text=f"{n} object(s) in 'Virtual'", icon="OUTLINER_COLLECTION")


def draw_preview(layout, context) -> None:
    s = context.scene.ar_scene
    layout.prop(s, "output_dir")
    layout.prop(s, "preview_samples")
    layout.operator("ar_scene.render_preview", icon="RENDER_ANIMATION")
    layout.operator("ar_scene.run_all", icon="PLAY")
    if s.status:
        layout.label(text=s.status)


STEPS = (("footage", "Footage", draw_footage), ("track", "Track", draw_track),
         ("orient", "Orient & Scale", draw_orient), ("gallery", "Gallery Fit", draw_gallery),
         ("occluders", "Occluders & Physics", draw_occluders), ("preview", "Preview", draw_preview))
SPACES = (("VIEW_3D", "view3d"), ("CLIP_EDITOR", "clip"))


def _panel(step: str, label: str, draw_fn, space: str, suffix: str, order: int) -> type:
    def draw(self, context):
        draw_fn(self.layout, context)

    return type(f"AR_SCENE_PT_{step}_{suffix}", (bpy.types.Panel,), {
        "bl_idname": f"AR_SCENE_PT_{step}_{suffix}", "bl_label": label, "bl_space_type": space,
        "bl_region_type": "UI", "bl_category": "AR Scene", "bl_order": order, "draw": draw,
        "__doc__": f"AR Scene: {label}",
    })


CLASSES = tuple(_panel(step, label, fn, space, suffix, i)
                for space, suffix in SPACES for i, (step, label, fn) in enumerate(STEPS))
