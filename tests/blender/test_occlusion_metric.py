"""The occlusion benchmark's metric on a tiny scene: a probe sphere rendered by Cycles with a holdout box."""
import math
import sys
from importlib import import_module
from pathlib import Path

import numpy as np
import pytest
import trimesh

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from bench.occlusion_metric import Solid, alpha_mask, iou, score_frames, sphere_mask, winding_number  # noqa: E402
from core.camera import Intrinsics, invert_rigid, opencv_from_blender_cam  # noqa: E402

PKG = "bl_ext.user_default.ar_scene_author"
INTR = Intrinsics(80.0, 80.0, 47.5, 31.5, 96, 64)
#: A camera at the origin looking along +Y (Blender convention: −Z forward, +Y up → world +Z up).
WORLD_FROM_CAM = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
CAM_FROM_WORLD = invert_rigid(opencv_from_blender_cam(WORLD_FROM_CAM))
CENTRE, RADIUS = np.array([0.0, 1.5, 0.0]), 0.2


@pytest.fixture
def tiny(bpy):
    """An empty file with the bench's camera, a probe sphere and Cycles set up as the product does."""
    from bench import occlusion

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    mods = {n: import_module(f"{PKG}.addon.{n}") for n in ("scene_writer", "compositing")}
    scene.render.resolution_x, scene.render.resolution_y = INTR.width, INTR.height
    scene.render.resolution_percentage = 100
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    mods["scene_writer"].apply_intrinsics(cam, None, INTR)
    from mathutils import Matrix

    cam.matrix_world = Matrix(WORLD_FROM_CAM.tolist())
    scene.camera = cam
    mods["compositing"].setup_render(scene, 4)
    occlusion.add_sphere(bpy, "Probe", CENTRE, RADIUS, scene.collection,
                         occlusion.emission_material(bpy, "Probe", (1.0, 0.2, 0.1)))
    return bpy, scene, mods, occlusion


def render_mask(tiny, tmp_path) -> np.ndarray:
    bpy, scene, _, occlusion = tiny
    return alpha_mask(occlusion.render_frames(bpy, scene, [1], tmp_path)[1])


def test_a_probe_in_front_matches_its_exact_silhouette(tiny, tmp_path):
    rendered = render_mask(tiny, tmp_path)
    exact = sphere_mask(INTR, CAM_FROM_WORLD, CENTRE, RADIUS)
    assert abs(exact.sum() - math.pi * (80 * RADIUS / math.sqrt(1.5**2 - RADIUS**2)) ** 2) < 0.05 * exact.sum()
    assert iou(rendered, exact) > 0.97


def test_a_holdout_hides_the_probe_behind_it(tiny, tmp_path):
    bpy, scene, mods, occlusion = tiny
    box = trimesh.creation.box(bounds=[[0.0, 0.8, -1.0], [1.0, 1.0, 1.0]])  # covers x ≥ 0 in front of the probe
    occlusion.add_holdout(bpy, mods, "Holdout", box.vertices, box.faces, scene.collection)
    rendered = render_mask(tiny, tmp_path)
    exact = sphere_mask(INTR, CAM_FROM_WORLD, CENTRE, RADIUS)
    left_half = exact & (np.arange(INTR.width)[None, :] < INTR.cx)
    assert abs(rendered.sum() / exact.sum() - left_half.sum() / exact.sum()) < 0.04
    assert abs(left_half.sum() / exact.sum() - 0.5) < 0.05
    assert iou(rendered, left_half) > 0.93
    assert not rendered[:, int(INTR.cx) + 2:].any()
    # the metric: GT-empty frames are skipped, a probe showing where the truth hides it is a leak
    scores = score_frames({1: rendered, 2: rendered}, {1: left_half, 2: np.zeros_like(left_half)})
    assert list(scores["iou"]) == [1] and scores["leak_frames"] == [2]


def test_penetration_depth_of_points_in_a_closed_mesh():
    box = trimesh.creation.box(extents=[0.2, 0.2, 0.2])
    w = winding_number(np.array([[0.0, 0, 0], [0.3, 0, 0], [0.09, 0.05, 0.0]]), box.vertices, box.faces)
    assert np.allclose(w, [1.0, 0.0, 1.0], atol=1e-6)
    solid = Solid(box.vertices, box.faces, spacing_m=0.002)
    assert solid.penetration_m(np.array([[0.3, 0.3, 0.3], [0.0, 0.0, 0.2]])) == 0.0
    assert solid.penetration_m(np.array([[0.0, 0.0, 0.07], [0.5, 0, 0]])) == pytest.approx(0.03, abs=0.002)
