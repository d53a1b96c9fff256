"""Check that the generator's Blender camera matches its OpenCV intrinsics to a fraction of a pixel.

Renders small emissive spheres at known world points with the clip camera set-up and compares their
brightness-weighted image centroids with `core.camera.project` of their centres. Prints JSON
{"width", "height", "errors_px": [...]}.   Usage: python tools/clipgen/check_projection.py [W H]
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

TOOLS = Path(__file__).resolve().parents[1]
for p in (str(TOOLS.parent), str(TOOLS)):
    if p not in sys.path:
        sys.path.insert(0, p)

import bpy  # noqa: E402

from clipgen import blender_scene as bs  # noqa: E402
from clipgen.motion import look_at  # noqa: E402
from core.camera import Intrinsics, invert_rigid, opencv_from_blender_cam, project  # noqa: E402


def main(width: int, height: int) -> dict:
    bs.reset()
    pose = look_at(np.array([1.1, -1.3, 1.4]), np.array([0.05, 0.1, 0.8]), roll_rad=0.2)
    bs.add_camera(width, height, 26.0, pose[None])
    bs.configure_render(width, height, 1, 30, 64, False, 0)
    s = bpy.context.scene
    s.cycles.use_denoising = False
    s.cycles.use_adaptive_sampling = False
    world = bpy.data.worlds.new("black")
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    s.world = world
    mat = bpy.data.materials.new("glow")
    nodes = mat.node_tree.nodes
    nodes.clear()
    emit = nodes.new("ShaderNodeEmission")
    emit.inputs["Strength"].default_value = 20.0
    mat.node_tree.links.new(emit.outputs[0], nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    intr = Intrinsics.phone_default(width, height, 26.0)
    cam_from_world = invert_rigid(opencv_from_blender_cam(pose))
    rng = np.random.default_rng(1)
    points, expected = [], []
    while len(points) < 6:  # random points well inside the view and apart from each other
        p = np.array([0.05, 0.1, 0.8]) + rng.uniform(-0.4, 0.4, 3)
        uv = project(intr, cam_from_world, p[None])[0]
        if 15 < uv[0] < width - 15 and 15 < uv[1] < height - 15 and all(np.linalg.norm(uv - e) > 14 for e in expected):
            points.append(p)
            expected.append(uv)
    for p in points:
        bpy.ops.mesh.primitive_uv_sphere_add(radius=0.006, location=tuple(p), segments=32, ring_count=16)
        bpy.context.object.data.materials.append(mat)
    out = Path(tempfile.mkdtemp()) / "spots.png"
    s.render.filepath = str(out)
    s.render.image_settings.color_depth = "16"
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(out))
    px = np.empty(width * height * img.channels, np.float32)
    img.pixels.foreach_get(px)
    lum = px.reshape(height, width, -1)[::-1, :, :3].sum(axis=2)
    vs, us = np.mgrid[0:height, 0:width]
    errors = []
    for uv in expected:
        win = (np.abs(us - uv[0]) < 7) & (np.abs(vs - uv[1]) < 7)
        w = lum * win
        centroid = np.array([(w * us).sum(), (w * vs).sum()]) / w.sum()
        errors.append(float(np.linalg.norm(centroid - uv)))
    return {"width": width, "height": height, "errors_px": errors}


if __name__ == "__main__":
    w, h = (int(sys.argv[1]), int(sys.argv[2])) if len(sys.argv) == 3 else (320, 180)
    print(json.dumps(main(w, h)))
