"""Build the clip's scene in bpy, render it with Cycles on the CPU and encode the video."""
from __future__ import annotations

import glob
import os
from pathlib import Path

import bpy
import numpy as np
import trimesh
from mathutils import Matrix

from . import layout
from .materials import textured_material


def reset() -> None:
    """Start from an empty factory scene, so a seed always gives the same clip."""
    bpy.ops.wm.read_factory_settings(use_empty=True)


def add_mesh(name: str, mesh: trimesh.Trimesh, world_from_object: np.ndarray, material, smooth: bool,
             pass_index: int = 0) -> bpy.types.Object:
    data = bpy.data.meshes.new(name)
    data.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())
    data.polygons.foreach_set("use_smooth", [smooth] * len(data.polygons))
    data.materials.append(material)
    obj = bpy.data.objects.new(name, data)
    obj.matrix_world = Matrix(np.asarray(world_from_object).tolist())
    obj.pass_index = pass_index
    bpy.context.scene.collection.objects.link(obj)
    return obj


def build_room(rng: np.random.Generator, table_pass_index: int) -> None:
    """Floor, walls and table, each with its own procedural material; sun, fill light and sky."""
    for i, plane in enumerate(layout.room_planes()):
        if plane["label"] == "table":
            continue
        poly = np.asarray(plane["polygon"])
        quad = trimesh.Trimesh(poly, [[0, 1, 2], [0, 2, 3]], process=False)
        if np.dot(quad.face_normals[0], plane["normal"]) < 0:
            quad.invert()
        add_mesh(f"{plane['label']}_{i}", quad, np.eye(4),
                 textured_material(f"mat_{plane['label']}_{i}", rng, plane["label"]), smooth=False)
    table_mat = textured_material("mat_table", rng, "table")
    for name, part in layout.table_parts().items():
        add_mesh(name, part, np.eye(4), table_mat, smooth=False, pass_index=table_pass_index)
    sun = bpy.data.lights.new("sun", "SUN")
    sun.energy, sun.angle = 2.5, np.radians(3.0)
    sun_obj = bpy.data.objects.new("sun", sun)
    sun_obj.rotation_euler = (np.radians(rng.uniform(30, 45)), 0.0, rng.uniform(0, 2 * np.pi))
    bpy.context.scene.collection.objects.link(sun_obj)
    fill = bpy.data.lights.new("fill", "AREA")
    fill.energy, fill.size = 60.0, 1.5
    fill_obj = bpy.data.objects.new("fill", fill)
    fill_obj.location = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 2.6)
    bpy.context.scene.collection.objects.link(fill_obj)
    world = bpy.data.worlds.new("world")
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.55, 0.6, 0.7, 1.0)
    bg.inputs["Strength"].default_value = 0.5
    bpy.context.scene.world = world


def add_camera(width: int, height: int, focal_mm: float, poses: np.ndarray) -> bpy.types.Object:
    """A pinhole camera whose 36 mm sensor spans the longer image side, keyed at every frame."""
    cam = bpy.data.cameras.new("camera")
    cam.lens = focal_mm
    cam.sensor_width = cam.sensor_height = 36.0
    cam.sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
    cam.shift_x = cam.shift_y = 0.0
    cam.clip_start, cam.clip_end = 0.05, 100.0
    obj = bpy.data.objects.new("camera", cam)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.scene.camera = obj
    obj.rotation_mode = "QUATERNION"
    prev = None
    for i, pose in enumerate(poses, start=1):
        loc, quat, _ = Matrix(pose.tolist()).decompose()
        if prev is not None and prev.dot(quat) < 0:
            quat.negate()  # keep the interpolation (motion blur) on the short arc
        obj.location, obj.rotation_quaternion = loc, quat
        obj.keyframe_insert("location", frame=i)
        obj.keyframe_insert("rotation_quaternion", frame=i)
        prev = quat.copy()
    return obj


def configure_render(width: int, height: int, frames: int, fps: int, samples: int, motion_blur: bool,
                     seed: int, animated_noise: bool = True) -> None:
    s = bpy.context.scene
    s.render.engine = "CYCLES"
    s.cycles.device = "CPU"
    s.cycles.samples = samples
    s.cycles.use_adaptive_sampling = True
    s.cycles.adaptive_threshold = 0.05
    s.cycles.use_denoising = True  # OIDN: about free at these sizes, and phones denoise too
    s.cycles.denoiser = "OPENIMAGEDENOISE"
    s.cycles.denoising_input_passes = "RGB_ALBEDO"
    s.cycles.denoising_prefilter = "FAST"
    s.cycles.max_bounces, s.cycles.diffuse_bounces, s.cycles.glossy_bounces = 1, 1, 0
    s.cycles.transmission_bounces = s.cycles.volume_bounces = 0
    s.cycles.transparent_max_bounces = 2
    s.cycles.caustics_reflective = s.cycles.caustics_refractive = False
    s.cycles.seed = seed
    s.cycles.use_animated_seed = animated_noise  # new sampling noise each frame, like sensor noise
    s.render.use_persistent_data = True
    s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage = width, height, 100
    s.render.pixel_aspect_x = s.render.pixel_aspect_y = 1.0
    s.render.fps, s.render.fps_base = fps, 1.0
    s.frame_start, s.frame_end = 1, frames
    s.render.use_motion_blur = motion_blur
    s.render.motion_blur_shutter = 0.5
    s.view_settings.view_transform = "Standard"
    s.render.image_settings.file_format = "PNG"
    s.render.image_settings.color_mode = "RGB"
    s.render.image_settings.color_depth = "8"


def add_pass_outputs(pass_dir: Path, depth: bool, masks: bool) -> None:
    """Write the Cycles Z and object-index passes of every frame as float EXR through the compositor."""
    if not (depth or masks):
        return
    s = bpy.context.scene
    vl = s.view_layers[0]
    vl.use_pass_z, vl.use_pass_object_index = depth, masks
    tree = bpy.data.node_groups.new("passes", "CompositorNodeTree")
    s.compositing_node_group = tree
    rl = tree.nodes.new("CompositorNodeRLayers")
    out = tree.nodes.new("CompositorNodeOutputFile")
    out.directory, out.file_name = str(pass_dir), ""
    out.format.media_type = "IMAGE"
    out.format.file_format = "OPEN_EXR"
    out.format.color_depth = "32"
    out.format.color_mode = "BW"
    for wanted, socket, label in ((depth, "Depth", "depth_"), (masks, "Object Index", "index_")):
        if wanted:
            out.file_output_items.new("FLOAT", label)
            tree.links.new(rl.outputs[socket], out.inputs[label])


def read_exr(path: str) -> np.ndarray:
    """First channel of a float EXR as an (H, W) array, top row first."""
    img = bpy.data.images.load(path, check_existing=False)
    w, h = img.size
    px = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, -1)[::-1, :, 0].copy()


def render_frames(frames_dir: Path) -> None:
    s = bpy.context.scene
    s.render.filepath = str(frames_dir / "frame_")
    bpy.ops.render.render(animation=True)


def camera_matrices() -> np.ndarray:
    """The evaluated camera world matrix at every frame: what Cycles actually rendered from."""
    s = bpy.context.scene
    out = []
    for f in range(s.frame_start, s.frame_end + 1):
        s.frame_set(f)
        m = np.array(s.camera.matrix_world, dtype=np.float64)
        u, _, vt = np.linalg.svd(m[:3, :3])
        m[:3, :3] = u @ vt  # drop float32 round-off from the quaternion
        out.append(m)
    return np.asarray(out)


def encode_video(frames_dir: Path, out_path: Path, width: int, height: int, fps: int) -> None:
    """H.264 MP4 of the PNG frames through Blender's sequencer (no external ffmpeg needed)."""
    files = sorted(glob.glob(str(frames_dir / "frame_*.png")))
    scene = bpy.data.scenes.new("encode")
    editor = scene.sequence_editor_create()
    strip = editor.strips.new_image("frames", files[0], 1, 1)
    for f in files[1:]:
        strip.elements.append(os.path.basename(f))
    scene.frame_start, scene.frame_end = 1, len(files)
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = width, height, 100
    scene.render.fps, scene.render.fps_base = fps, 1.0
    scene.view_settings.view_transform = "Standard"
    scene.render.use_sequencer = True
    im = scene.render.image_settings
    im.media_type = "VIDEO"
    im.file_format = "FFMPEG"
    ff = scene.render.ffmpeg
    ff.format, ff.codec = "MPEG4", "H264"
    ff.constant_rate_factor, ff.ffmpeg_preset = "HIGH", "GOOD"
    ff.gopsize = 12
    scene.render.filepath = str(out_path)
    with bpy.context.temp_override(scene=scene):
        bpy.ops.render.render(animation=True, scene=scene.name)
    bpy.data.scenes.remove(scene)
