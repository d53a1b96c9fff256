"""The AR scene in Blender: holdouts, shadow catchers, rigid bodies, physics and the composite preview."""
import json
from importlib import import_module
from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"
ORBIT = DATA / "clips" / "orbit_320" / "clip.mp4"
PKG = "bl_ext.user_default.ar_scene_author"


@pytest.fixture
def processed(bpy, tmp_path):
    jobs = import_module(f"{PKG}.addon.jobs")
    pipeline = import_module(f"{PKG}.core.pipeline")
    bpy.ops.wm.read_homefile(use_empty=True)
    report = jobs.process(str(ORBIT), str(tmp_path / "out"), pipeline.ProcessOptions())
    return bpy, report, tmp_path / "out"


def test_planes_occluders_and_rigid_bodies_are_set_up(processed):
    bpy, report, _ = processed
    labels = {p["label"] for p in report["planes"]}
    assert {"floor", "table"} <= labels
    planes = [o for o in bpy.data.objects if "ar_label" in o]
    for obj in planes:
        catcher = obj["ar_label"] in ("floor", "table")
        assert obj.is_shadow_catcher == catcher and obj.is_holdout == (not catcher)
    occluders = [o for o in bpy.data.objects if o.get("ar_kind")]
    assert occluders and all(o.is_holdout for o in occluders)
    assert all(o["closed"] for o in report["occluders"])
    scene = bpy.context.scene
    assert scene.rigidbody_world is not None
    passive = [o for o in bpy.data.objects if o.rigid_body and o.rigid_body.type == "PASSIVE"]
    assert len(passive) >= 2 and all(o.hide_render for o in passive)
    assert scene.render.engine == "CYCLES" and scene.render.film_transparent
    tree = scene.compositing_node_group if hasattr(scene, "compositing_node_group") else scene.node_tree
    kinds = {n.bl_idname for n in tree.nodes}
    assert {"CompositorNodeMovieClip", "CompositorNodeRLayers", "CompositorNodeAlphaOver"} <= kinds


def test_a_dropped_virtual_object_rests_on_the_table(processed):
    bpy, report, _ = processed
    table = next(p for p in report["planes"] if p["label"] == "table")
    normal, offset = np.array(table["normal"]), table["offset"]
    centre = import_module(f"{PKG}.core.planes").interior_point(np.array(table["polygon"]), normal)
    virtual = import_module(f"{PKG}.addon.virtual")
    rigid = import_module(f"{PKG}.addon.rigid_bodies")
    scene = bpy.context.scene
    monkey, ball = virtual.add_demo_samples(scene, centre + [0.05, 0, 0], centre)
    bpy.data.objects.remove(monkey)
    planes_objs = [o for o in bpy.data.objects if o.get("ar_label") == "table"]
    assert planes_objs
    pipeline = import_module(f"{PKG}.core.pipeline")
    core = pipeline.run_core(str(ORBIT), pipeline.ProcessOptions())
    passive = rigid.build_passive_proxies(scene, core.planes, core.objects, core.gallery)
    assert rigid.simulate(scene, passive) == "pybullet"
    scene.frame_set(scene.frame_end)
    radius = ball.dimensions[2] / 2
    centre_now = np.array(ball.matrix_world.translation)
    gap = float(normal @ centre_now + offset) - radius  # ball surface to table plane, along its normal
    assert abs(gap) < 0.005
    assert ball.rigid_body.kinematic


def test_a_ball_dropped_past_the_measured_floor_still_lands_on_the_floor(processed):
    """The sparse cloud outlines only the floor it saw; the floor's physics slab runs on past it."""
    bpy, report, _ = processed
    floor = next(p for p in report["planes"] if p["label"] == "floor")
    normal, offset, polygon = np.array(floor["normal"]), floor["offset"], np.array(floor["polygon"])
    beyond = polygon[np.argmax(polygon[:, 0])] + [1.0, 0.0, 0.5]  # a metre past its outline, half a metre up
    virtual = import_module(f"{PKG}.addon.virtual")
    rigid = import_module(f"{PKG}.addon.rigid_bodies")
    scene = bpy.context.scene
    monkey, ball = virtual.add_demo_samples(scene, beyond + [0.3, 0, 0], beyond)
    bpy.data.objects.remove(monkey)
    pipeline = import_module(f"{PKG}.core.pipeline")
    core = pipeline.run_core(str(ORBIT), pipeline.ProcessOptions())
    assert rigid.simulate(scene, rigid.build_passive_proxies(scene, core.planes, core.objects, core.gallery)) == "pybullet"
    scene.frame_set(scene.frame_end)
    gap = float(normal @ np.array(ball.matrix_world.translation) + offset) - ball.dimensions[2] / 2
    assert abs(gap) < 0.005


def _decode(path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            return frames
        frames.append(img.astype(int))


def test_preview_composites_over_the_footage(processed):
    bpy, report, out = processed
    preview = import_module(f"{PKG}.addon.preview")
    scene = bpy.context.scene
    scene.frame_end = 3
    path = out / "preview.mp4"
    preview.render_preview(scene, scene.active_clip, path, distorted=False, samples=2)
    frames = _decode(path)
    assert len(frames) == 3 and frames[0].shape == (180, 320, 3)
    src = cv2.VideoCapture(str(ORBIT))
    _, first = src.read()
    # with nothing in the Virtual collection the composite is the footage (up to video coding)
    assert np.abs(frames[0] - first.astype(int)).mean() < 6


def test_preview_rendered_in_a_border_matches_the_full_frame_render(processed):
    """The border bounds a hovering virtual ball and its shadow on the table: outside it the full render
    adds nothing, inside it the two renders agree."""
    bpy, report, out = processed
    table = next(p for p in report["planes"] if p["label"] == "table")
    centre = import_module(f"{PKG}.core.planes").interior_point(np.array(table["polygon"]), np.array(table["normal"]))
    virtual = import_module(f"{PKG}.addon.virtual")
    preview = import_module(f"{PKG}.addon.preview")
    scene = bpy.context.scene
    monkey, ball = virtual.add_demo_samples(scene, centre + [0.05, 0, 0], centre + [0, 0, 0.25])
    bpy.data.objects.remove(monkey)
    scene.frame_start = scene.frame_end = 10
    scene.frame_set(10)
    border = preview.frame_border(scene, margin=0.02)
    assert border is not None
    area = (border[1] - border[0]) * (border[3] - border[2])
    assert 0.01 < area < 0.6
    ball.hide_set(True)  # hidden in the viewport, it still renders: the border still holds it
    assert preview.frame_border(scene, margin=0.02) == pytest.approx(border)
    ball.hide_set(False)
    renders = {}
    for name, region in (("bordered", True), ("full", False), ("empty", False)):
        ball.hide_render = name == "empty"
        (out / name).mkdir(parents=True)
        (png,) = preview.render_frames(scene, scene.active_clip, out / name, distorted=False, samples=8,
                                       use_region=region)
        renders[name] = cv2.imread(str(png)).astype(int)
    assert scene.render.use_border is False  # the user's render settings are restored
    effect = np.abs(renders["full"] - renders["empty"]).max(axis=2)  # the ball, its shadow, its bounce light
    shadow = renders["full"].sum(axis=2) < renders["empty"].sum(axis=2) - 30
    assert (effect > 60).sum() > 80 and shadow.sum() > 30  # the ball (~4 cm) alone covers 100-200 px here
    h, w = effect.shape
    x0, x1 = int(border[0] * w), int(np.ceil(border[1] * w))
    y0, y1 = h - int(np.ceil(border[3] * h)), h - int(border[2] * h)  # the border's y runs from the bottom
    inside = np.zeros(effect.shape, bool)
    inside[y0:y1, x0:x1] = True
    assert shadow[~inside].sum() == 0
    assert effect[~inside].max() <= 12 and effect[~inside].mean() < 0.1  # a faint bounce at most: under 5 %
    diff = np.abs(renders["bordered"] - renders["full"])
    assert diff.mean() < 0.5 and np.percentile(diff, 99.9) < 8


def test_a_virtual_ball_lands_on_an_unknown_object(processed):
    """Unknown objects (no gallery entry) are passive bodies too: their closed occluder mesh."""
    bpy, report, _ = processed
    occluders = import_module(f"{PKG}.core.occluders")
    virtual = import_module(f"{PKG}.addon.virtual")
    rigid = import_module(f"{PKG}.addon.rigid_bodies")
    pipeline = import_module(f"{PKG}.core.pipeline")
    scene = bpy.context.scene
    core = pipeline.run_core(str(ORBIT), pipeline.ProcessOptions())
    table = next(p for p in core.planes if p.label == "table")
    centre = np.mean(table.polygon, axis=0)
    up = table.normal / np.linalg.norm(table.normal)
    up = up if up[2] > 0 else -up
    corners = np.array([[x, y, 0.0] for x in (-0.05, 0.05) for y in (-0.05, 0.05)])
    box_points = np.concatenate([centre + corners, centre + corners + 0.1 * up])  # a 10 cm cube on the table
    v, f = occluders.convex_hull_mesh(box_points)
    unknown = occluders.OccluderMesh("box", "unknown", v, f)
    monkey, ball = virtual.add_demo_samples(scene, centre + [0.3, 0, 0], centre)
    bpy.data.objects.remove(monkey)
    passive = rigid.build_passive_proxies(scene, core.planes, [], None, [unknown])
    assert any(b.name.endswith("box") for b in passive)
    assert rigid.simulate(scene, passive) == "pybullet"
    scene.frame_set(scene.frame_end)
    radius = ball.dimensions[2] / 2
    height = float(up @ (np.array(ball.matrix_world.translation) - centre)) - radius
    assert abs(height - 0.1) < 0.005  # resting on the box's top, not on the table under it


def test_the_demo_monkey_stands_behind_the_object_and_stays_put(bpy, tmp_path):
    """The demo's partly hidden sample must not start inside the real object's proxy or the table (pybullet
    would throw it off the table): it stays where it was put."""
    jobs = import_module(f"{PKG}.addon.jobs")
    pipeline = import_module(f"{PKG}.core.pipeline")
    bpy.ops.wm.read_homefile(use_empty=True)
    options = pipeline.ProcessOptions(gallery_dir=str(jobs.SAMPLE_GALLERY), simulate=True)
    jobs.process(str(jobs.SAMPLE_FOOTAGE), str(tmp_path / "out"), options, demo_samples=True)
    scene = bpy.context.scene
    monkey = bpy.data.objects["Sample Monkey"]
    scene.frame_set(scene.frame_start)
    start = np.array(monkey.matrix_world.translation)
    scene.frame_set(scene.frame_end)
    end = np.array(monkey.matrix_world.translation)
    assert np.linalg.norm((end - start)[:2]) < 0.02  # it may settle onto its side, but it is not thrown
    assert abs(end[2] - start[2]) < 0.04
    fitted = next(o for o in bpy.data.objects if o.name.startswith("AR Physics Ycb"))
    corners = np.array([fitted.matrix_world @ v.co for v in fitted.data.vertices])
    gap = np.linalg.norm(end[:2] - corners[:, :2].mean(axis=0)) - np.max(np.linalg.norm(corners[:, :2] - corners[:, :2].mean(axis=0), axis=1))
    assert gap > 0.0  # clear of the fitted object's proxy
    scale = json.loads((tmp_path / "out" / "report.json").read_text())["scale"]
    # the scene's scale is the cracker box's, and the report says so and what it replaced
    assert scale["source"] == "gallery_object" and scale["objects"] == ["ycbcrackerbox"]
    assert scale["replaced"]["source"] == "default_camera_height" and scale["replaced"]["value"] != scale["value"]
