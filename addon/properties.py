"""Per-scene settings and state (`Scene.ar_scene`), shown by the panels and used by the operators."""
from __future__ import annotations

import bpy

#: For the paths the steps resolve with bpy.path.abspath: Blender 4.5+ shows a "//" path in red unless its
#: property declares it takes one (4.2 has no such option).
_RELATIVE = ({"ANIMATABLE", "PATH_SUPPORTS_BLEND_RELATIVE"}
             if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties else {"ANIMATABLE"})


class ARSceneSettings(bpy.types.PropertyGroup):
    footage_path: bpy.props.StringProperty(
        name="Footage", subtype="FILE_PATH", options=_RELATIVE, description="The imported phone clip or image sequence")
    sidecar_path: bpy.props.StringProperty(
        name="Phone Data", subtype="FILE_PATH", options=_RELATIVE,
        description="The phone's own tracking recorded with the clip: its capture folder (Stray Scanner: poses, "
                    "IMU, LiDAR depth; set by Import Footage), or a pose CSV/JSON or IMU CSV. Its poses refine the "
                    "solve and set the metric scale, its gravity the up direction")
    sidecar_convention: bpy.props.EnumProperty(
        name="Pose Convention", default="AUTO",
        items=[("AUTO", "From the File", "A JSON pose file names its own; a CSV needs one of the others"),
               ("arkit", "ARKit / ARCore / OpenGL", "Cameras look along −Z with Y up"),
               ("opencv", "OpenCV / COLMAP", "Cameras look along +Z with Y down")],
        description="Camera convention of a pose file's orientations")
    sidecar_columns: bpy.props.StringProperty(
        name="Columns", default="",
        description="Only for a log whose header names its columns in a way not recognised: ROLE=NAME[,NAME...] "
                    "separated by ';', e.g. 'time=clock; accel=s4,s5,s6'. Roles: time, accel, gyro, gravity "
                    "(x,y,z) for an IMU log; time, frame, position (x,y,z), quaternion (x,y,z,w) for a pose file")
    sidecar_time_unit: bpy.props.EnumProperty(
        name="Time Unit", default="AUTO",
        items=[("AUTO", "Time: Auto", "From the header, else the sample rate"), ("s", "s", "Seconds"),
               ("ms", "ms", "Milliseconds"), ("us", "µs", "Microseconds"), ("ns", "ns", "Nanoseconds")],
        description="Unit of a log's timestamps")
    sidecar_accel_unit: bpy.props.EnumProperty(
        name="Acceleration Unit", default="AUTO",
        items=[("AUTO", "Accel: Auto", "From the header, else the magnitudes"), ("g", "g", "Standard gravity"),
               ("m/s2", "m/s²", "Metres per second squared")],
        description="Unit of an IMU log's accelerations")
    sidecar_gyro_unit: bpy.props.EnumProperty(
        name="Rotation Rate Unit", default="AUTO",
        items=[("AUTO", "Gyro: Auto", "From the header, else the magnitudes"), ("rad/s", "rad/s", "Radians per second"),
               ("deg/s", "°/s", "Degrees per second")],
        description="Unit of an IMU log's rotation rates")
    focal_mm: bpy.props.FloatProperty(
        name="Focal Length Prior", default=0.0, min=0.0, soft_max=200.0, unit="CAMERA",
        description="35 mm-equivalent focal length to start the solve from; 0 uses the phone default (26 mm)")
    frame_start: bpy.props.IntProperty(name="Start", default=1, min=1,
                                       description="First footage frame to track (1 = first frame)")
    frame_end: bpy.props.IntProperty(name="End", default=0, min=0,
                                     description="Last footage frame to track; 0 tracks to the end")
    gallery_dir: bpy.props.StringProperty(name="Gallery", subtype="DIR_PATH", options=_RELATIVE,
                                          description="Scan gallery folder used by Gallery Fit")
    dilation_mm: bpy.props.FloatProperty(
        name="Occluder Dilation", default=0.0, min=0.0, soft_max=20.0, precision=1,
        description="Grow fitted-object and unknown-object occluders by this many millimetres (conservative edges)")
    preview_samples: bpy.props.IntProperty(name="Preview Samples", default=4, min=1, soft_max=256,
                                           description="Cycles samples per pixel for the preview render")
    camera_height_m: bpy.props.FloatProperty(
        name="Camera Height", default=0.0, min=0.0, soft_max=3.0, unit="LENGTH",
        description="The camera's height over the floor while filming, for the metric scale when nothing better "
                    "sets it (a fitted gallery object, the phone's data); 0 uses the 1.4 m default")
    scale_distance_m: bpy.props.FloatProperty(
        name="Distance", default=1.0, min=1e-4, unit="LENGTH",
        description="Real distance between the two selected points, for Set Scale")
    output_dir: bpy.props.StringProperty(name="Output", subtype="DIR_PATH", default="//ar_scene", options=_RELATIVE,
                                         description="Folder for Render Preview's preview.mp4 (relative to the saved .blend)")
    # State written by the jobs (read-only in the UI).
    status: bpy.props.StringProperty(name="Status", default="", description="Result of the last step")
    report_path: bpy.props.StringProperty(name="Report", subtype="FILE_PATH",
                                          description="report.json of the last run")
    frames_registered: bpy.props.IntProperty(name="Frames Registered", default=0,
                                             description="Frames the camera solve registered")
    solve_error_px: bpy.props.FloatProperty(name="Solve Error", default=0.0, precision=3,
                                            description="Mean reprojection error of the solve, in pixels")
    solve_mode: bpy.props.StringProperty(name="Solve Mode", default="",
                                         description="full (6-DoF) or tripod (rotation only)")
    worst_frame: bpy.props.IntProperty(name="Worst Frame", default=0,
                                       description="Scene frame the solve fits worst (largest reprojection error)")
    worst_frame_error_px: bpy.props.FloatProperty(name="Worst Frame Error", default=0.0, precision=3,
                                                  description="Mean reprojection error of the worst frame, in pixels")
    planes_found: bpy.props.IntProperty(name="Planes", default=0, description="Planes found by Orient")
    scale_source: bpy.props.StringProperty(name="Scale Source", default="",
                                           description="Where the scene's metric scale came from")
    objects_fitted: bpy.props.IntProperty(name="Objects Fitted", default=0,
                                          description="Gallery objects fitted to the footage")
    occluders_built: bpy.props.IntProperty(name="Occluders", default=0, description="Holdout meshes built")
    last_error: bpy.props.StringProperty(name="Last Error", default="", description="The last step's error, if any")
    # The artist's Set Floor / Set Scale in the tracker's frame (addon.user_edits), replayed on later results.
    user_floor_set: bpy.props.BoolProperty(default=False, options={"HIDDEN"})
    user_floor: bpy.props.FloatVectorProperty(size=4, options={"HIDDEN"},
                                              description="Floor plane (normal, offset) in the tracker's frame")
    user_scale_points: bpy.props.FloatVectorProperty(size=6, options={"HIDDEN"},
                                                     description="Set Scale's two points in the tracker's frame")
    user_scale_distance_m: bpy.props.FloatProperty(default=0.0, options={"HIDDEN"},
                                                   description="Set Scale's distance; 0: no scale set by hand")


CLASSES = (ARSceneSettings,)


def register_extra() -> None:
    bpy.types.Scene.ar_scene = bpy.props.PointerProperty(type=ARSceneSettings)


def unregister_extra() -> None:
    del bpy.types.Scene.ar_scene
