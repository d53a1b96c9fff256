"""Render preview.mp4: the virtual content composited over the footage (Cycles on the CPU)."""
from __future__ import annotations

import time
from pathlib import Path

import bpy

from ..core.atomic import atomic_path
from ..core.progress import ProgressFn, no_progress
from . import compositing


def render_preview(scene: bpy.types.Scene, clip: bpy.types.MovieClip, out_path: str | Path,
                   distorted: bool, samples: int = 4, progress: ProgressFn = no_progress) -> float:
    """Render the scene's frame range to an H.264 MP4 atomically; returns seconds taken."""
    compositing.setup_render(scene, samples)
    compositing.setup_compositor(scene, clip, distorted)
    scene.render.use_compositing = True  # the footage comes in through the compositor
    t0 = time.perf_counter()
    total = scene.frame_end - scene.frame_start + 1

    def on_frame(scene_, *_):
        progress((scene_.frame_current - scene.frame_start + 1) / total, f"rendered frame {scene_.frame_current}")

    bpy.app.handlers.render_post.append(on_frame)
    old_path = scene.render.filepath
    try:
        with atomic_path(out_path, suffix=".mp4") as tmp:
            tmp.unlink()
            compositing.setup_video_output(scene, str(tmp))
            bpy.ops.render.render(animation=True, scene=scene.name)
            if not tmp.exists() or tmp.stat().st_size == 0:
                raise RuntimeError(f"Blender wrote no video to {tmp}")
    finally:
        bpy.app.handlers.render_post.remove(on_frame)
        scene.render.filepath = old_path
    return time.perf_counter() - t0
