"""Render preview.mp4: the virtual content composited over the footage (Cycles on the CPU).

Each frame is rendered as a still inside a render border around what the virtual content can change
(its objects and the shadows they cast on the catchers, `core.render_region`); outside it the
transparent film composites to the footage unchanged, so those pixels are not path-traced. The
composited frames are then encoded to H.264 by Blender's own FFmpeg through a temporary sequencer scene.
"""
from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector

from ..core import render_region
from ..core.atomic import atomic_path
from ..core.progress import ProgressFn, no_progress
from . import compositing

RENDERED_TYPES = {"MESH", "CURVE", "CURVES", "SURFACE", "META", "FONT", "VOLUME", "POINTCLOUD", "GREASEPENCIL"}
MAX_BOXES = 256  # more separate things than this (particles, scattered instances): render the whole frame


def _renderable(obj: bpy.types.Object) -> bool:
    """Whether an object may show in the render. Viewport hiding is ignored on purpose: an object hidden
    in the viewport still renders, and counting one too many only widens the border."""
    return not obj.hide_render and obj.type in RENDERED_TYPES


def _box(bound_box, matrix) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([matrix @ Vector(c) for c in bound_box])
    return corners.min(axis=0), corners.max(axis=0)


def _content_boxes(scene: bpy.types.Scene, depsgraph) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """World boxes of everything virtual the render may show (not holdouts or catchers): the depsgraph's
    instances (collection, particle and geometry-node instances included), plus objects hidden in the
    viewport, which the viewport depsgraph leaves out. None when there are too many to bound usefully."""
    boxes, seen = [], set()
    for inst in depsgraph.object_instances:
        original = inst.object.original
        seen.add(original.name)
        if inst.is_instance and inst.parent is not None and inst.parent.original.hide_render:
            continue
        if _renderable(original) and not original.is_holdout and not original.is_shadow_catcher:
            boxes.append(_box(inst.object.bound_box, inst.matrix_world))
    for obj in scene.objects:
        if obj.name not in seen and _renderable(obj) and not obj.is_holdout and not obj.is_shadow_catcher:
            boxes.append(_box(obj.bound_box, obj.matrix_world))
    return boxes if len(boxes) <= MAX_BOXES else None


def _catcher(obj: bpy.types.Object, depsgraph) -> render_region.Catcher | None:
    """The catcher a shadow-catching object makes in world coordinates, modifiers applied (None when it is
    not a flat mesh)."""
    if obj.type != "MESH":
        return None
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.data
    verts = np.array([evaluated.matrix_world @ v.co for v in mesh.vertices]).reshape(-1, 3)
    return render_region.catcher_from_mesh(verts, [list(p.vertices) for p in mesh.polygons])


def _lights(scene: bpy.types.Scene, boxes) -> list[render_region.Light]:
    centres = np.array([(lo + hi) / 2 for lo, hi in boxes]) if boxes else np.zeros((1, 3))
    lights = []
    for obj in scene.objects:
        if obj.type != "LIGHT" or obj.hide_render:
            continue
        if obj.data.type == "SUN":
            down = np.array(obj.matrix_world.to_3x3() @ Vector((0.0, 0.0, -1.0)))
            lights.append(render_region.Light(direction=down / np.linalg.norm(down), spread_rad=obj.data.angle))
        else:
            pos = np.array(obj.matrix_world.translation)
            radius = getattr(obj.data, "shadow_soft_size", 0.0) or max(getattr(obj.data, "size", 0.0), 0.0)
            nearest = max(float(np.linalg.norm(centres - pos, axis=1).min()), 1e-6)
            lights.append(render_region.Light(position=pos, spread_rad=2 * math.atan2(radius, nearest)))
    return lights


def frame_border(scene: bpy.types.Scene, margin: float) -> tuple[float, float, float, float] | None:
    """The render border of the current frame (normalised, bottom left origin), or None: the whole frame."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    boxes = _content_boxes(scene, depsgraph)
    catchers = [_catcher(o, depsgraph) for o in scene.objects if _renderable(o) and o.is_shadow_catcher]
    if boxes is None or any(c is None for c in catchers) or scene.camera is None:
        return None
    eye = np.array(scene.camera.matrix_world.translation)
    points = render_region.influence_points(boxes, _lights(scene, boxes), catchers, eye)
    if points is None:
        return None
    view = np.array([world_to_camera_view(scene, scene.camera, Vector(p)) for p in points]).reshape(-1, 3)
    return render_region.border_from_view(view, margin)


def _encode(scene: bpy.types.Scene, frames: list[Path], out_path: Path) -> None:
    """The composited PNG frames as an H.264 MP4, by Blender's FFmpeg through a temporary sequencer scene."""
    enc = bpy.data.scenes.new("AR Preview Encode")
    try:
        enc.render.resolution_x, enc.render.resolution_y = scene.render.resolution_x, scene.render.resolution_y
        enc.render.resolution_percentage = scene.render.resolution_percentage
        enc.render.fps, enc.render.fps_base = scene.render.fps, scene.render.fps_base
        enc.frame_start, enc.frame_end = 1, len(frames)
        enc.view_settings.view_transform = "Standard"  # the PNGs are display-referred already
        enc.view_settings.look = "None"
        editor = enc.sequence_editor_create()
        strips = editor.strips if hasattr(editor, "strips") else editor.sequences  # 5.0 renamed them
        strip = strips.new_image("frames", str(frames[0]), channel=1, frame_start=1)
        for f in frames[1:]:
            strip.elements.append(f.name)
        strip.colorspace_settings.name = "sRGB"
        enc.render.use_sequencer = True
        compositing.setup_video_output(enc, str(out_path))
        bpy.ops.render.render(animation=True, scene=enc.name)
    finally:
        bpy.data.scenes.remove(enc)


def render_frames(scene: bpy.types.Scene, clip: bpy.types.MovieClip, folder: str | Path, distorted: bool,
                  samples: int = 4, progress: ProgressFn = no_progress, use_region: bool = True) -> list[Path]:
    """Render the scene's frame range composited over the footage as PNGs in `folder`; returns their paths.

    `use_region` renders each frame only inside the border around the virtual content; off, every
    pixel is rendered (for effects the border cannot bound, e.g. a virtual volume lighting the room).
    The scene's render settings are restored afterwards; the compositor tree stays for the artist.
    """
    compositing.setup_render(scene, samples)
    compositing.setup_compositor(scene, clip, distorted)
    render, image = scene.render, scene.render.image_settings
    saved = {k: getattr(render, k) for k in ("use_compositing", "use_border", "use_crop_to_border", "border_min_x",
                                             "border_max_x", "border_min_y", "border_max_y", "filepath")}
    saved_image = {k: getattr(image, k) for k in ("media_type", "file_format", "color_mode", "compression")
                   if hasattr(image, k)}
    saved_frame = scene.frame_current
    margin = 0.06 if distorted else 0.02  # the Movie Distortion node moves the render by a few per cent
    frames = []
    try:
        render.use_compositing = True  # the footage comes in through the compositor
        render.use_crop_to_border = False
        if hasattr(image, "media_type"):
            image.media_type = "IMAGE"
        image.file_format, image.color_mode, image.compression = "PNG", "RGB", 15
        total = scene.frame_end - scene.frame_start + 1
        for i, frame in enumerate(range(scene.frame_start, scene.frame_end + 1)):
            scene.frame_set(frame)
            border = frame_border(scene, margin) if use_region else None
            render.use_border = border is not None
            if border is not None:
                render.border_min_x, render.border_max_x, render.border_min_y, render.border_max_y = border
            frames.append(Path(folder) / f"frame_{frame:06d}.png")
            render.filepath = str(frames[-1])
            bpy.ops.render.render(write_still=True, scene=scene.name)
            if not frames[-1].exists():
                raise RuntimeError(f"Blender wrote no image for frame {frame}")
            progress((i + 1) / total, f"rendered frame {frame}")
    finally:
        for k, v in saved.items():
            setattr(render, k, v)
        for k, v in saved_image.items():  # media_type first: it decides which formats are valid
            setattr(image, k, v)
        scene.frame_set(saved_frame)
    return frames


def render_preview(scene: bpy.types.Scene, clip: bpy.types.MovieClip, out_path: str | Path,
                   distorted: bool, samples: int = 4, progress: ProgressFn = no_progress,
                   use_region: bool = True) -> float:
    """Render the scene's frame range to an H.264 MP4 atomically (see `render_frames`); returns seconds taken."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ar_preview_") as folder:
        frames = render_frames(scene, clip, folder, distorted, samples, progress, use_region)
        with atomic_path(out_path, suffix=".mp4") as tmp:
            tmp.unlink()
            _encode(scene, frames, tmp)
            if not tmp.exists() or tmp.stat().st_size == 0:
                raise RuntimeError(f"Blender wrote no video to {tmp}")
    return time.perf_counter() - t0
