"""Every operator through bpy: execute paths, poll failures, undo-safe re-runs, cancel, panel draws."""
import shutil
from importlib import import_module
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"
ORBIT = DATA / "clips" / "orbit_320" / "clip.mp4"
PKG = "bl_ext.user_default.ar_scene_author"


def _import(bpy, path=ORBIT):
    assert bpy.ops.ar_scene.import_footage(filepath=str(path)) == {"FINISHED"}


def test_steps_poll_explains_missing_footage(bpy):
    for op in ("track", "orient", "fit_gallery", "build_occluders", "run_all"):
        assert not getattr(bpy.ops.ar_scene, op).poll()
        with pytest.raises(RuntimeError, match="Import footage first"):
            getattr(bpy.ops.ar_scene, op)()
    with pytest.raises(RuntimeError, match="Track the camera first"):
        bpy.ops.ar_scene.set_floor()
    bpy.ops.object.select_all(action="DESELECT")
    with pytest.raises(RuntimeError, match="mesh objects"):
        bpy.ops.ar_scene.gallery_add()


def test_track_then_orient_builds_on_it(bpy):
    _import(bpy)
    assert bpy.ops.ar_scene.track() == {"FINISHED"}
    s = bpy.context.scene.ar_scene
    assert s.frames_registered == 40 and 0 < s.solve_error_px < 1.0 and s.solve_mode == "full"
    cam = bpy.context.scene.camera
    assert cam.animation_data and cam.animation_data.action
    scene = bpy.context.scene
    assert scene.frame_start <= s.worst_frame <= scene.frame_end and s.worst_frame_error_px > s.solve_error_px
    assert bpy.ops.ar_scene.go_to_worst_frame() == {"FINISHED"}
    assert scene.frame_current == s.worst_frame
    assert cam["ar_reprojection_error_px"] == pytest.approx(s.worst_frame_error_px, rel=1e-5)  # its keyed value
    assert any(t.startswith(f"Frame {s.worst_frame}: ") for t in _draw_all(bpy))
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    assert s.scale_source  # some scale source was recorded
    assert "planes" in s.status


def test_phone_data_from_a_capture_folder_or_a_pose_file(bpy):
    stray = DATA / "sidecars" / "orbit_320" / "stray"
    s = bpy.context.scene.ar_scene
    _import(bpy, stray / "odometry.csv")  # any file of the capture (or its folder) imports the capture
    assert Path(s.footage_path) == (stray / "rgb.mp4").resolve() and Path(s.sidecar_path) == stray.resolve()
    assert "phone's capture data" in s.status
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    assert s.scale_source == "sidecar_poses"
    s.sidecar_path = str(stray / "odometry.csv")  # a file of the capture picked as Phone Data: the capture
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    assert s.scale_source == "sidecar_poses"
    _import(bpy)  # another clip: the capture's data would not align with it
    assert s.sidecar_path == ""
    s.sidecar_path = str(DATA / "sidecars" / "orbit_320" / "poses.csv")
    with pytest.raises(RuntimeError, match="name the camera convention"):
        bpy.ops.ar_scene.orient()
    s.sidecar_convention = "arkit"
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    assert s.scale_source == "sidecar_poses"
    s.sidecar_columns = "time"  # not ROLE=NAMES
    with pytest.raises(RuntimeError, match="'time' is not ROLE=NAME"):
        bpy.ops.ar_scene.orient()
    s.sidecar_columns = "time=nope"
    with pytest.raises(RuntimeError, match="no column 'nope'"):
        bpy.ops.ar_scene.orient()
    s.sidecar_columns = "time=time; position=pos_x,pos_y,pos_z"  # the file's own names, given
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    assert s.scale_source == "sidecar_poses"
    s.sidecar_columns = ""
    s.sidecar_path = ""
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    assert s.scale_source != "sidecar_poses"


def test_phone_data_units_reach_the_log_loader(bpy):
    _import(bpy)
    s = bpy.context.scene.ar_scene
    s.sidecar_path, s.sidecar_convention = str(DATA / "sidecars" / "orbit_320" / "poses.csv"), "arkit"
    s.sidecar_accel_unit = "g"  # an IMU log's unit, for a pose file
    with pytest.raises(RuntimeError, match="is a pose file: its accel unit cannot be given"):
        bpy.ops.ar_scene.orient()
    s.sidecar_accel_unit = "AUTO"
    s.sidecar_time_unit = "ms"  # its seconds read as milliseconds: a log that spans 1.3 ms
    with pytest.raises(RuntimeError, match=r"only 2% of the footage.s frames fall within the sidecar "
                                           r"\(sidecar 0.094..0.095 s"):
        bpy.ops.ar_scene.orient()
    s.sidecar_time_unit = "s"
    assert bpy.ops.ar_scene.orient() == {"FINISHED"} and s.scale_source == "sidecar_poses"


def test_a_pose_convention_left_set_does_not_refuse_a_capture(bpy):
    """A pose file's convention, left set, made the steps refuse a capture imported or picked after it ('is a
    capture folder: its convention cannot be given')."""
    stray = DATA / "sidecars" / "orbit_320" / "stray"
    s = bpy.context.scene.ar_scene
    _import(bpy)
    s.sidecar_path, s.sidecar_convention = str(DATA / "sidecars" / "orbit_320" / "poses.csv"), "arkit"
    _import(bpy, stray)
    _draw_all(bpy)
    assert bpy.ops.ar_scene.orient() == {"FINISHED"} and s.scale_source == "sidecar_poses"
    s.sidecar_path = str(stray / "odometry.csv")
    assert bpy.ops.ar_scene.orient() == {"FINISHED"} and s.scale_source == "sidecar_poses"


def test_rerun_is_undo_safe_and_keeps_user_objects(bpy):
    _import(bpy)
    bpy.ops.mesh.primitive_cube_add(location=(0.5, 0.25, 2.0))
    cube = bpy.context.active_object
    cube.name = "UserCube"
    for _ in range(2):
        assert bpy.ops.ar_scene.run_all() == {"FINISHED"}
    assert bpy.data.objects["UserCube"].location[:] == pytest.approx((0.5, 0.25, 2.0))
    cams = [o for o in bpy.data.objects if o.get("ar_scene_generated") and o.type == "CAMERA"]
    points = [o for o in bpy.data.objects if o.get("ar_scene_generated") == "points"]
    assert len(cams) == 1 and len(points) == 1
    # nor orphans: the last run's cloud mesh and camera action go with the objects that used them
    assert [m.name for m in bpy.data.meshes if m.name.startswith("AR Points")] == [points[0].data.name]
    assert not [a.name for a in bpy.data.actions if a.users == 0]


def test_cancel_leaves_the_file_unchanged(bpy):
    _import(bpy)
    jobs = import_module(f"{PKG}.addon.jobs")
    session = import_module(f"{PKG}.addon.session")
    errors = import_module(f"{PKG}.core.errors")
    before = {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "collections", "actions")}
    scene = bpy.context.scene
    calls = []

    def cancel_after_some_progress():
        calls.append(1)
        return len(calls) > 5

    options = session.options_from_scene(scene, cache_dir=None)
    with pytest.raises(errors.Cancelled):
        jobs.compute_steps(str(ORBIT), options, "occluders", should_cancel=cancel_after_some_progress)
    after = {k: len(getattr(bpy.data, k)) for k in before}
    assert after == before
    assert scene.ar_scene.frames_registered == 0


def test_tracking_error_is_reported_not_raised_silently(bpy):
    _import(bpy, DATA / "static_textured.mp4")
    with pytest.raises(RuntimeError, match="camera does not move"):
        bpy.ops.ar_scene.track()
    assert "camera does not move" in bpy.context.scene.ar_scene.last_error


def test_set_scale_from_two_points(bpy):
    _import(bpy)
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    points = next(o for o in bpy.data.objects if o.get("ar_scene_generated") == "points")
    co = np.array([v.co[:] for v in points.data.vertices])
    for v in points.data.vertices:
        v.select = v.index in (0, 1)
    current = float(np.linalg.norm(co[1] - co[0]))
    assert bpy.ops.ar_scene.set_scale(distance_m=2.0 * current) == {"FINISHED"}
    points = next(o for o in bpy.data.objects if o.get("ar_scene_generated") == "points")
    co2 = np.array([v.co[:] for v in points.data.vertices])
    assert np.linalg.norm(co2[1] - co2[0]) == pytest.approx(2.0 * current, rel=1e-4)
    assert bpy.context.scene.ar_scene.scale_source == "user_distance"


def test_set_floor_from_selected_points(bpy):
    _import(bpy)
    assert bpy.ops.ar_scene.track() == {"FINISHED"}
    points = next(o for o in bpy.data.objects if o.get("ar_scene_generated") == "points")
    co = np.array([v.co[:] for v in points.data.vertices])
    # pick three points and declare their plane the floor: afterwards they sit at z = 0
    idx = [0, len(co) // 2, len(co) - 1]
    for v in points.data.vertices:
        v.select = v.index in idx
    assert bpy.ops.ar_scene.set_floor() == {"FINISHED"}
    points = next(o for o in bpy.data.objects if o.get("ar_scene_generated") == "points")
    z = np.array([points.data.vertices[i].co.z for i in idx])
    assert np.abs(z).max() < 1e-4
    cam_z = np.array(bpy.context.scene.camera.matrix_world.translation)[2]
    assert cam_z > 0  # the cameras are above the new floor


def test_place_on_plane_rests_an_object_on_the_floor(bpy):
    bpy.ops.mesh.primitive_plane_add(size=4.0)
    floor = bpy.context.active_object
    floor["ar_normal"], floor["ar_offset"], floor["ar_label"] = [0.0, 0.0, 1.0], -0.25, "floor"
    bpy.ops.mesh.primitive_cube_add(size=0.2, location=(0.0, 0.0, 1.0))
    cube = bpy.context.active_object
    assert bpy.ops.ar_scene.place_on_plane() == {"FINISHED"}
    assert cube.location.z == pytest.approx(0.25 + 0.1, abs=1e-5)


def test_gallery_add_from_blender_objects(bpy, tmp_path):
    bpy.ops.object.select_all(action="DESELECT")
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    cube = bpy.context.active_object
    cube.scale = (0.1, 0.05, 0.2)
    cube.modifiers.new("bevel", "BEVEL").width = 0.05
    cube.name = "TestBox"
    gallery_dir = tmp_path / "gallery"
    assert bpy.ops.ar_scene.gallery_add(gallery_dir=str(gallery_dir)) == {"FINISHED"}
    gallery = import_module(f"{PKG}.core.gallery").Gallery.open(gallery_dir)
    (entry,) = gallery.entries
    assert entry.name == "TestBox"
    assert sorted(entry.extents_m) == pytest.approx(sorted([0.1, 0.05, 0.2]), abs=1e-3)
    assert len(bpy.context.scene.ar_scene_gallery) == 1
    with pytest.raises(RuntimeError, match="already has an entry 'testbox' .TestBox.: tick Replace") as err:
        bpy.ops.ar_scene.gallery_add(gallery_dir=str(gallery_dir))
    assert "--" not in str(err.value)  # the operator's own options, not the command line's


def test_gallery_add_honours_the_scene_unit_scale(bpy, tmp_path):
    """In a scene modelled in millimetres (Unit Scale 0.001) a 21 cm box is 210 units: it is added at 21 cm, Real Size
    is read in the scene's units too, and a size no object has is explained with the operator's own options."""
    bpy.context.scene.unit_settings.scale_length = 0.001
    bpy.ops.object.select_all(action="DESELECT")
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    box = bpy.context.active_object
    box.name = "MmBox"
    box.scale = (20000.0, 100.0, 50.0)  # 20 m
    gallery_dir = tmp_path / "gallery"
    with pytest.raises(RuntimeError, match=r"MmBox is 20 m across at the scene's Unit Scale \(0\.001\), not a "
                                           r"plausible object size: set Real Size .*, or correct the Unit Scale") as err:
        bpy.ops.ar_scene.gallery_add(gallery_dir=str(gallery_dir))
    assert "--" not in str(err.value) and not gallery_dir.exists()
    box.scale = (210.0, 100.0, 50.0)
    assert bpy.ops.ar_scene.gallery_add(gallery_dir=str(gallery_dir)) == {"FINISHED"}
    gallery = import_module(f"{PKG}.core.gallery").Gallery
    (entry,) = gallery.open(gallery_dir).entries
    assert sorted(entry.extents_m) == pytest.approx([0.05, 0.1, 0.21])
    assert bpy.ops.ar_scene.gallery_add(gallery_dir=str(gallery_dir), name="Sized", size_m=300.0) == {"FINISHED"}
    assert gallery.open(gallery_dir).get("sized").size_m == pytest.approx(0.3)


class _Layout:
    """Stands in for UILayout: checks every prop and operator a panel asks for exists."""

    def __init__(self, bpy):
        self.bpy = bpy
        self.labels = []

    def _sub(self, *a, **k):
        return self

    row = column = box = split = _sub

    def prop(self, data, name, **kwargs):
        assert hasattr(data, name), name

    def operator(self, idname, **kwargs):
        group, name = idname.split(".")
        assert hasattr(getattr(self.bpy.ops, group), name), idname

    def label(self, text="", **kwargs):
        self.labels.append(text)

    def template_list(self, listtype, list_id, data, prop, active_data, active_prop, **kwargs):
        assert hasattr(self.bpy.types, listtype) and hasattr(data, prop) and hasattr(active_data, active_prop)


def _draw_all(bpy):
    panels = import_module(f"{PKG}.panels.main")
    layout = _Layout(bpy)
    for _, _, draw in panels.STEPS:
        draw(layout, bpy.context)
    return layout.labels


def test_panels_draw_in_every_state(bpy):
    labels = _draw_all(bpy)  # no footage
    assert any("No footage" in t for t in labels)
    _import(bpy, DATA / "static_textured.mp4")
    with pytest.raises(RuntimeError):
        bpy.ops.ar_scene.track()  # failed track
    assert any("camera does not move" in t for t in _draw_all(bpy))
    _import(bpy)
    bpy.ops.ar_scene.track()
    assert any("40 frames registered" in t for t in _draw_all(bpy))
    gallery = Path(import_module(f"{PKG}.addon.jobs").SAMPLE_GALLERY)
    bpy.context.scene.ar_scene.gallery_dir = str(gallery)
    bpy.ops.ar_scene.gallery_refresh()
    assert len(bpy.context.scene.ar_scene_gallery) == 3
    bpy.ops.ar_scene.fit_gallery()
    _draw_all(bpy)  # fitted (or not: the draw must not fail either way)
    panel_classes = import_module(f"{PKG}.panels.main").CLASSES
    assert {c.bl_space_type for c in panel_classes} == {"VIEW_3D", "CLIP_EDITOR"}
    assert len(panel_classes) == 12


def test_verify_a_nudged_fitted_object(bpy):
    """A fitted object nudged by hand is re-scored against its points; the session result follows."""
    jobs = import_module(f"{PKG}.addon.jobs")
    session = import_module(f"{PKG}.addon.session")
    pipeline = import_module(f"{PKG}.core.pipeline")
    fitting = import_module(f"{PKG}.core.fitting")
    _import(bpy)
    scene = bpy.context.scene
    scene.ar_scene.gallery_dir = str(jobs.SAMPLE_GALLERY)
    result = jobs.compute_steps(str(ORBIT), session.options_from_scene(scene), "orient")
    gallery = import_module(f"{PKG}.core.gallery").Gallery.open(jobs.SAMPLE_GALLERY)
    model = gallery.load_model("ycbcrackerbox")
    pose = np.eye(4)
    pose[:3, 3] = (0.2, 0.1, 0.5)
    surface = model.points[::5] @ pose[:3, :3].T + pose[:3, 3]
    rec = result.reconstruction
    start = len(rec.points_xyz)
    rec.points_xyz = np.vstack([rec.points_xyz, surface])
    rec.points_rgb = np.vstack([rec.points_rgb, np.zeros((len(surface), 3), np.uint8)])
    rec.points_error_px = np.concatenate([rec.points_error_px, np.zeros(len(surface))])
    result.gallery = gallery
    result.objects = [fitting.FittedObject("ycbcrackerbox", pose, 1.0, 1.0, 0.0,
                                           np.arange(start, start + len(surface)))]
    pipeline.run_occluders(result, session.options_from_scene(scene))
    session.put(scene, result)
    jobs.apply_to_scene(scene, result)
    obj = next(o for o in scene.objects if o.get("ar_gallery_id") == "ycbcrackerbox")
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.ar_scene.verify_object() == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active  # rewritten, and active again
    assert obj["ar_gallery_id"] == "ycbcrackerbox" and obj["ar_score"] > 0.99
    holdout_x = _occluder_centre(bpy, "Cracker")[0]
    obj.location.x += 0.02
    bpy.context.view_layer.update()
    assert _occluder_centre(bpy, "Cracker")[0] == pytest.approx(holdout_x + 0.02, abs=1e-4)  # parented: it follows
    assert bpy.ops.ar_scene.verify_object() == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert obj["ar_score"] < 0.5
    assert session.get(scene).objects[0].world_from_object[0, 3] == pytest.approx(0.22)
    assert _occluder_centre(bpy, "Cracker")[0] == pytest.approx(holdout_x + 0.02, abs=1e-4)  # rebuilt where it is
    assert isinstance(session.get(scene), pipeline.CoreResult)
    assert any("ycbcrackerbox: score" in t for t in _draw_all(bpy))  # the panels' "fitted" state


def _occluder_centre(bpy, name_part: str) -> np.ndarray:
    """Bounding-box centre (world) of the one occluder whose name holds name_part."""
    occ, = (o for o in bpy.context.scene.objects if o.get("ar_kind") and name_part in o.name)
    co = np.array([occ.matrix_world @ v.co for v in occ.data.vertices])
    return (co.min(axis=0) + co.max(axis=0)) / 2.0


def test_occluders_simulate_and_preview_operators(bpy, tmp_path):
    _import(bpy)
    scene = bpy.context.scene
    with pytest.raises(RuntimeError, match="Virtual"):
        bpy.ops.ar_scene.simulate()
    assert bpy.ops.ar_scene.build_occluders() == {"FINISHED"}
    assert scene.ar_scene.occluders_built == len([o for o in bpy.data.objects if o.get("ar_kind")]) > 0
    table = next(o for o in bpy.data.objects if o.get("ar_label") == "table")
    centre = np.mean([table.matrix_world @ v.co for v in table.data.vertices], axis=0)
    virtual = import_module(f"{PKG}.addon.virtual")
    virtual.add_demo_samples(scene, centre + np.array([0.1, 0.0, 0.0]), centre)
    assert bpy.ops.ar_scene.simulate() == {"FINISHED"}
    ball = bpy.data.objects["Sample Ball"]
    assert ball.animation_data is not None and ball.rigid_body.kinematic
    scene.ar_scene.output_dir = str(tmp_path)
    scene.frame_end = 2
    assert bpy.ops.ar_scene.render_preview() == {"FINISHED"}
    assert (tmp_path / "preview.mp4").stat().st_size > 0
    labels = _draw_all(bpy)  # occluders built, objects simulated
    assert any("occluders" in t for t in labels)


def _oriented(bpy):
    """(jobs, session, fitting modules, scene, the orbit clip's result oriented, not applied to the scene)."""
    jobs, session, fitting = (import_module(f"{PKG}.{m}") for m in ("addon.jobs", "addon.session", "core.fitting"))
    _import(bpy)
    scene = bpy.context.scene
    return jobs, session, fitting, scene, jobs.compute_steps(str(ORBIT), session.options_from_scene(scene), "orient")


def _cracker_box_on_the_table(bpy, fitted_as: str, offset_x_m: float = 0.0):
    """The orbit clip oriented, with a cracker box's surface (the part above the table) added to its cloud where
    it would rest on the table, fitted as `fitted_as` (at the box's pose, moved by offset_x_m), occluders built,
    applied to the scene. Returns (jobs, session, scene, result, the box's true world_from_object)."""
    jobs, session, fitting, scene, result = _oriented(bpy)
    table = next(p for p in result.planes if p.label == "table")
    gallery = import_module(f"{PKG}.core.gallery").Gallery.open(jobs.SAMPLE_GALLERY)
    model = gallery.load_model("ycbcrackerbox")
    rest_from_mesh = model.stable_transforms[int(np.argmax(model.stable_probs))]
    centre = import_module(f"{PKG}.core.planes").interior_point(table.polygon, table.normal)
    height = -(table.offset + table.normal[0] * centre[0] + table.normal[1] * centre[1]) / table.normal[2]
    world_from_rest = np.eye(4)
    world_from_rest[:3, 3] = (centre[0], centre[1], height)
    truth = world_from_rest @ rest_from_mesh
    rng = np.random.default_rng(0)
    sparse = model.points[::40]  # fewer points than the cloud's: the planes' inliers index past them
    surface = sparse @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0, 0.001, (len(sparse), 3))
    surface = surface[surface[:, 2] > height + 0.005]  # the part above the table, as a camera would see it
    rec = result.reconstruction
    start = len(rec.points_xyz)
    assert max(int(p.inlier_indices.max()) for p in result.planes) >= len(surface)
    rec.points_xyz = np.vstack([rec.points_xyz, surface])
    rec.points_rgb = np.vstack([rec.points_rgb, np.zeros((len(surface), 3), np.uint8)])
    rec.points_error_px = np.concatenate([rec.points_error_px, np.zeros(len(surface))])
    result.gallery = gallery
    pose = truth.copy()
    pose[0, 3] += offset_x_m
    result.objects = [fitting.FittedObject(fitted_as, pose, 0.3, 0.3, 0.01, np.arange(start, start + len(surface)))]
    import_module(f"{PKG}.core.pipeline").run_occluders(result, session.options_from_scene(scene))
    session.put(scene, result)
    jobs.apply_to_scene(scene, result)
    obj = next(o for o in scene.objects if o.get("ar_gallery_id") == fitted_as)
    bpy.context.view_layer.objects.active = obj
    return jobs, session, scene, result, truth


def _holdout_centre(gallery, entry_id: str, world_from_object: np.ndarray) -> np.ndarray:
    """Bounding-box centre of the entry's occluder mesh at a pose."""
    v = gallery.load_model(entry_id).occluder.vertices
    v = v @ world_from_object[:3, :3].T + world_from_object[:3, 3]
    return (v.min(axis=0) + v.max(axis=0)) / 2.0


def test_fit_another_entry_to_a_wrongly_fitted_object(bpy):
    """An object fitted as the wrong entry is refitted as the right one, resting on the table; the wrong entry's
    holdout goes with it."""
    jobs, session, scene, result, truth = _cracker_box_on_the_table(bpy, "ycbmustardbottle", offset_x_m=0.05)
    assert _occluder_centre(bpy, "Mustard") is not None
    assert bpy.ops.ar_scene.refit_object(entry="ycbcrackerbox") == {"FINISHED"}
    fitted = session.get(scene).objects[0]
    assert fitted.gallery_id == "ycbcrackerbox"
    assert np.linalg.norm(fitted.world_from_object[:3, 3] - truth[:3, 3]) < 0.01
    assert bpy.context.view_layer.objects.active.get("ar_gallery_id") == "ycbcrackerbox"
    assert not [o for o in scene.objects if o.get("ar_kind") and "Mustard" in o.name]
    expected = _holdout_centre(result.gallery, "ycbcrackerbox", fitted.world_from_object)
    np.testing.assert_allclose(_occluder_centre(bpy, "Cracker"), expected, atol=1e-4)


def test_set_scale_refits_gallery_objects_at_their_real_size(bpy):
    """Scaled with the scene, a fitted object would be 3 % too large; Set Scale fits it again at its real size and
    its holdout follows. At a scale its entry cannot fit (twice as large) it stays scaled with the scene."""
    jobs, session, scene, result, truth = _cracker_box_on_the_table(bpy, "ycbcrackerbox")
    co = _points(bpy)
    _select_points(bpy, [0, 1])
    current = float(np.linalg.norm(co[1] - co[0]))
    assert bpy.ops.ar_scene.set_scale(distance_m=1.03 * current) == {"FINISHED"}
    fitted = session.get(scene).objects[0]
    assert fitted.gallery_id == "ycbcrackerbox"
    assert np.cbrt(np.linalg.det(fitted.world_from_object[:3, :3])) == pytest.approx(1.0, abs=1e-6)
    scaled_truth = np.diag([1.03, 1.03, 1.03, 1.0]) @ truth  # where the points went
    assert np.linalg.norm(fitted.world_from_object[:3, 3] - scaled_truth[:3, 3]) < 0.01
    expected = _holdout_centre(result.gallery, "ycbcrackerbox", fitted.world_from_object)
    np.testing.assert_allclose(_occluder_centre(bpy, "Cracker"), expected, atol=1e-4)
    _select_points(bpy, [0, 1])
    assert bpy.ops.ar_scene.set_scale(distance_m=2.0 * 1.03 * current) == {"FINISHED"}
    fitted = session.get(scene).objects[0]
    assert np.cbrt(np.linalg.det(fitted.world_from_object[:3, :3])) == pytest.approx(2.0, rel=1e-4)


def test_background_job_runs_reports_progress_and_cancels(bpy):
    """The operators' modal path: the worker thread, its progress, ESC (cancel) and error hand-over."""
    import time

    background = import_module(f"{PKG}.addon.background")
    errors = import_module(f"{PKG}.core.errors")

    work = _slow_job(errors)
    job = background.BackgroundJob(work)
    assert job.wait(10) and job.result() == "done" and job.fraction > 0.9
    job = background.BackgroundJob(work)
    time.sleep(0.05)
    assert not job.done and 0 < job.fraction < 1 and job.message.startswith("Step")
    job.cancel()
    assert job.wait(10)
    with pytest.raises(errors.Cancelled):
        job.result()

    def fails(progress, should_cancel):
        raise errors.TrackingError("camera does not move")

    job = background.BackgroundJob(fails)
    job.wait(10)
    with pytest.raises(errors.TrackingError, match="camera does not move"):
        job.result()


def test_cancelling_a_background_step_leaves_the_scene_unchanged(bpy):
    background = import_module(f"{PKG}.addon.background")
    jobs = import_module(f"{PKG}.addon.jobs")
    session = import_module(f"{PKG}.addon.session")
    errors = import_module(f"{PKG}.core.errors")
    _import(bpy)
    scene = bpy.context.scene
    before = {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "actions")}
    options = session.options_from_scene(scene, cache_dir=None)
    job = background.BackgroundJob(lambda p, c: jobs.compute_steps(str(ORBIT), options, "occluders", p, c))
    job.cancel()  # ESC right away
    assert job.wait(60)
    with pytest.raises(errors.Cancelled):
        job.result()
    assert {k: len(getattr(bpy.data, k)) for k in before} == before


class _FakeWindowManager:
    """Records what the modal driver asks of Blender's window manager."""

    def __init__(self):
        self.calls = []

    def event_timer_add(self, interval, window=None):
        self.calls.append(("timer_add", interval))
        return "timer"

    def event_timer_remove(self, timer):
        self.calls.append(("timer_remove", timer))

    def progress_begin(self, lo, hi):
        self.calls.append(("begin", lo, hi))

    def progress_update(self, value):
        self.calls.append(("update", value))

    def progress_end(self):
        self.calls.append(("end",))


class _FakeWorkspace:
    def __init__(self):
        self.status = []

    def status_text_set(self, text):
        self.status.append(text)


def _slow_job(errors):
    import time

    def work(progress, should_cancel):
        for i in range(400):
            progress(i / 400, f"Step {i}")
            if should_cancel():
                raise errors.Cancelled("cancelled by the user")
            time.sleep(0.005)
        return "done"
    return work


def test_modal_driver_reports_progress_and_finishes(bpy):
    import time

    background = import_module(f"{PKG}.addon.background")
    errors = import_module(f"{PKG}.core.errors")
    wm, ws = _FakeWindowManager(), _FakeWorkspace()
    driver = background.ModalDriver(background.BackgroundJob(_slow_job(errors)), wm, None, ws)
    assert wm.calls[:2] == [("timer_add", 0.1), ("begin", 0, 100)]
    assert driver.handle("MOUSEMOVE") == "PASS_THROUGH"  # the UI stays usable
    states = []
    for _ in range(2000):
        time.sleep(0.01)
        states.append(driver.handle("TIMER"))
        if states[-1] == "DONE":
            break
    assert states[-1] == "DONE" and "RUNNING_MODAL" in states
    updates = [c[1] for c in wm.calls if c[0] == "update"]
    assert updates == sorted(updates) and 0 < updates[len(updates) // 2] < 100
    assert wm.calls[-2:] == [("timer_remove", "timer"), ("end",)]
    assert any("Esc to cancel" in (t or "") for t in ws.status) and ws.status[-1] is None
    assert driver.job.result() == "done"


def test_modal_driver_esc_cancels_the_job(bpy):
    import time

    background = import_module(f"{PKG}.addon.background")
    errors = import_module(f"{PKG}.core.errors")
    wm, ws = _FakeWindowManager(), _FakeWorkspace()
    driver = background.ModalDriver(background.BackgroundJob(_slow_job(errors)), wm, None, ws)
    time.sleep(0.05)
    assert driver.handle("ESC") == "RUNNING_MODAL"  # consumed, not passed to the viewport
    assert "cancelling" in ws.status[-1]
    for _ in range(500):
        time.sleep(0.01)
        if driver.handle("TIMER") == "DONE":
            break
    with pytest.raises(errors.Cancelled):
        driver.job.result()
    assert ("end",) in wm.calls and ws.status[-1] is None


def test_preferences_gallery_list_buttons(bpy):
    prefs = import_module(f"{PKG}.addon.preferences").get(bpy.context)
    assert prefs is not None
    before = len(prefs.galleries)
    assert bpy.ops.ar_scene.prefs_gallery_add() == {"FINISHED"}
    assert bpy.ops.ar_scene.prefs_gallery_add() == {"FINISHED"}
    prefs.galleries[before].path = "/tmp/first"
    prefs.galleries[before + 1].path = "/tmp/second"
    assert bpy.ops.ar_scene.prefs_gallery_remove(index=before) == {"FINISHED"}
    assert [g.path for g in prefs.galleries][before:] == ["/tmp/second"]
    bpy.ops.ar_scene.prefs_gallery_remove(index=before)
    assert len(prefs.galleries) == before


def _points(bpy) -> np.ndarray:
    points = next(o for o in bpy.data.objects if o.get("ar_scene_generated") == "points")
    return np.array([v.co[:] for v in points.data.vertices])


def _select_points(bpy, indices) -> None:
    points = next(o for o in bpy.data.objects if o.get("ar_scene_generated") == "points")
    for v in points.data.vertices:
        v.select = v.index in indices


def test_set_floor_with_nothing_selected_says_so(bpy):
    """A new points object comes with every vertex selected: Set Floor then re-floored the scene on the whole
    cloud. Nothing is selected until the artist selects."""
    _import(bpy)
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    camera_before = np.array(bpy.context.scene.camera.matrix_world)
    with pytest.raises(RuntimeError, match="Select at least 3 points"):
        bpy.ops.ar_scene.set_floor()
    np.testing.assert_allclose(np.array(bpy.context.scene.camera.matrix_world), camera_before)


def test_hand_edits_survive_a_reopen_and_later_steps(bpy):
    """Set Floor and Set Scale are kept in the file: a later step (Build Occluders) and a result recomputed
    after a reopen (the session is empty) keep them, and a second Set Scale measured in the edited scene sets
    exactly its distance (it was applied to the unedited recomputed scene before). Orient drops them."""
    session = import_module(f"{PKG}.addon.session")
    _import(bpy)
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}
    co = _points(bpy)
    floor = [0, len(co) // 3, 2 * len(co) // 3]
    _select_points(bpy, floor)
    assert bpy.ops.ar_scene.set_floor() == {"FINISHED"}
    _select_points(bpy, [1, 2])
    assert bpy.ops.ar_scene.set_scale(distance_m=1.0) == {"FINISHED"}

    def check(distance):
        co = _points(bpy)
        assert np.linalg.norm(co[2] - co[1]) == pytest.approx(distance, rel=1e-4)
        assert np.abs(co[floor, 2]).max() < 1e-4
        assert bpy.context.scene.ar_scene.scale_source == "user_distance"

    check(1.0)
    assert bpy.ops.ar_scene.build_occluders() == {"FINISHED"}
    check(1.0)
    session.clear()  # what reopening the file leaves
    _select_points(bpy, [1, 2])
    assert bpy.ops.ar_scene.set_scale(distance_m=2.0) == {"FINISHED"}
    check(2.0)
    session.clear()
    assert bpy.ops.ar_scene.build_occluders() == {"FINISHED"}
    check(2.0)
    assert bpy.ops.ar_scene.orient() == {"FINISHED"}  # a fresh orientation, asked for
    assert bpy.context.scene.ar_scene.scale_source != "user_distance"


def test_a_retrack_leaves_nothing_of_the_old_world(bpy):
    """Fitted objects and physics proxies of an earlier run go when Track runs again (it has neither), and a
    fitted object left from an earlier fit is not verified against the new fits' list."""
    jobs, session, fitting, scene, result = _oriented(bpy)
    result.gallery = import_module(f"{PKG}.core.gallery").Gallery.open(jobs.SAMPLE_GALLERY)
    result.objects = [fitting.FittedObject("ycbcrackerbox", np.eye(4), 1.0, 1.0, 0.0, np.arange(10))]
    session.put(scene, result)
    jobs.apply_to_scene(scene, result)
    fitted = next(o for o in scene.objects if o.get("ar_gallery_id") == "ycbcrackerbox")
    kept = fitted.copy()  # the artist's own copy of it (Shift+D), beside it in AR Objects
    fitted.users_collection[0].objects.link(kept)
    assert any(o.name.startswith("AR Physics") for o in scene.objects)
    assert bpy.ops.ar_scene.track() == {"FINISHED"}
    generated = [o.name for o in scene.objects if o.get("ar_scene_generated")]
    assert not any(n.startswith(("AR Physics", "AR YcbCrackerBox")) for n in generated if n != kept.name)
    assert kept.name in scene.objects  # a copy is the artist's
    bpy.context.view_layer.objects.active = kept
    assert not bpy.ops.ar_scene.verify_object.poll()


def test_resimulating_starts_from_the_objects_start_pose(bpy):
    """The simulation bakes keys; a second run with the timeline elsewhere starts from the frame_start pose
    (it took the keyed pose of the current frame, so each run started where the last had got to), and the
    unknown objects keep their proxies (the operator built them from the planes and fits alone)."""
    _import(bpy)
    scene = bpy.context.scene
    scene.ar_scene.gallery_dir = str(import_module(f"{PKG}.addon.jobs").SAMPLE_GALLERY)  # objects: unknown ones
    assert bpy.ops.ar_scene.build_occluders() == {"FINISHED"}
    unknown = {o.name for o in scene.objects if o.name.startswith("AR Physics Unknown")}
    assert unknown
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.05, location=(0.0, 0.0, 1.5))
    ball = bpy.context.active_object
    virtual = import_module(f"{PKG}.addon.virtual")
    for c in list(ball.users_collection):
        c.objects.unlink(ball)
    virtual.virtual_collection(scene).objects.link(ball)
    assert bpy.ops.ar_scene.simulate() == {"FINISHED"}
    assert {o.name for o in scene.objects if o.name.startswith("AR Physics Unknown")} == unknown
    scene.frame_set(scene.frame_start + 20)
    assert bpy.ops.ar_scene.simulate() == {"FINISHED"}
    scene.frame_set(scene.frame_start)
    assert ball.matrix_world.translation.z == pytest.approx(1.5, abs=1e-4)


def test_preview_into_a_relative_folder_of_an_unsaved_file_is_refused(bpy, tmp_path):
    """'//ar_scene' in a file never saved resolved to Blender's working folder."""
    _import(bpy)
    assert bpy.context.scene.ar_scene.output_dir.startswith("//") and not bpy.data.filepath
    with pytest.raises(RuntimeError, match="Save the file first"):
        bpy.ops.ar_scene.render_preview()
    bpy.context.scene.ar_scene.output_dir = str(tmp_path)
    assert bpy.ops.ar_scene.render_preview.poll()


def test_fit_gallery_refuses_a_bad_gallery_before_tracking(bpy, tmp_path, monkeypatch):
    """The batch command checked the gallery before the minutes of tracking; the UI's steps found it after."""
    pipeline = import_module(f"{PKG}.core.pipeline")

    def must_not_track(*args, **kwargs):
        raise AssertionError("tracked before the gallery was checked")

    monkeypatch.setattr(pipeline, "run_tracking", must_not_track)
    _import(bpy)
    (tmp_path / "empty").mkdir()
    bpy.context.scene.ar_scene.gallery_dir = str(tmp_path / "empty")
    with pytest.raises(RuntimeError, match="no gallery at"):
        bpy.ops.ar_scene.fit_gallery()
