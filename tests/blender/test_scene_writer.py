"""Core results → Blender data: animated camera, intrinsics, points and 2D tracks, in the right conventions."""
from importlib import import_module
from pathlib import Path

import numpy as np
import pytest

from core.camera import Intrinsics, blender_from_opencv_cam, invert_rigid, project
from core.reconstruction import Reconstruction

DATA = Path(__file__).resolve().parents[1] / "data"
PKG = "bl_ext.user_default.ar_scene_author"


def _look_at(centre, target):
    """OpenCV world_from_cam looking from centre to target, image-down = world −Z."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([x, y, z])
    m[:3, 3] = centre
    return m


def _synthetic_reconstruction(n_frames=12):
    intr = Intrinsics(80.0, 80.0, 47.5, 31.5, 96, 64, "radial_k1", [-0.05])
    frames = np.arange(1, n_frames + 1)
    poses = np.stack([_look_at(np.array([3 * np.cos(a), 3 * np.sin(a), 1.5]), [0, 0, 0.5])
                      for a in np.linspace(0, 0.6, n_frames)])
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (40, 3)) + [0, 0, 0.5]
    obs = []
    for f, pose in zip(frames, poses):
        uv = project(intr, invert_rigid(pose), pts)
        for i, (u, v) in enumerate(uv):
            if 0 <= u < 96 and 0 <= v < 64:
                obs.append([i, f, u, v])
    return Reconstruction(intr, frames, poses, np.full(n_frames, 0.3), np.full(n_frames, 40), pts,
                          rng.integers(0, 255, (40, 3)), np.full(40, 0.2), np.array(obs))


def _result_in_extension():
    """The synthetic reconstruction as the installed extension's own CoreResult (its classes, not ours)."""
    pipeline = import_module(f"{PKG}.core.pipeline")
    ext_rec = import_module(f"{PKG}.core.reconstruction")
    ext_cam = import_module(f"{PKG}.core.camera")
    r = _synthetic_reconstruction()
    rec = ext_rec.Reconstruction(ext_cam.Intrinsics(**r.intrinsics.to_dict()), r.frames, r.world_from_cv_cam,
                                 r.frame_error_px, r.frame_track_count, r.points_xyz, r.points_rgb,
                                 r.points_error_px, r.observations)
    info = import_module(f"{PKG}.core.footage").open_footage(str(DATA / "h264.mp4"))
    return pipeline.CoreResult(info, rec.intrinsics, "solved", (1, 12), reconstruction=rec)


def test_apply_to_scene_writes_camera_points_and_tracks(bpy):
    jobs = import_module(f"{PKG}.addon.jobs")
    result = _result_in_extension()
    rec = result.reconstruction
    scene = bpy.context.scene
    applied = jobs.apply_to_scene(scene, result)

    cam = applied.camera
    assert cam.data.lens == pytest.approx(80.0 * 36 / 96)
    assert cam.data.shift_x == pytest.approx(0.0, abs=1e-9) and cam.data.shift_y == pytest.approx(0.0, abs=1e-9)
    expected = blender_from_opencv_cam(rec.world_from_cv_cam)
    for frame in (1, 6, 12):
        scene.frame_set(frame)
        got = np.array(cam.matrix_world)
        assert np.allclose(got, expected[frame - 1], atol=1e-5), frame
    assert cam["ar_reprojection_error_px"] == pytest.approx(0.3)

    points = next(o for o in scene.objects if o.get("ar_scene_generated") == "points")
    co = np.array([v.co[:] for v in points.data.vertices])
    assert np.allclose(co, rec.points_xyz, atol=1e-6)
    assert points.hide_render

    clip = applied.clip
    tcam = clip.tracking.camera
    assert tcam.k1 == pytest.approx(-0.05)
    tracks = [t for t in clip.tracking.tracks if t.name.startswith("AR_")]
    assert applied.track_count == len(tracks) > 10
    # a marker's normalised position maps back to the observation's OpenCV pixel
    obs = rec.observations
    t = tracks[0]
    point = int(t.name[3:])
    row = obs[(obs[:, 0] == point)][0]
    marker = t.markers.find_frame(int(row[1]))
    assert marker.co[0] * 96 - 0.5 == pytest.approx(row[2], abs=1e-4)
    assert (1 - marker.co[1]) * 64 - 0.5 == pytest.approx(row[3], abs=1e-4)


def test_rerun_replaces_generated_tracks_but_keeps_the_artists(bpy):
    jobs = import_module(f"{PKG}.addon.jobs")
    result = _result_in_extension()
    applied = jobs.apply_to_scene(bpy.context.scene, result)
    mine = applied.clip.tracking.tracks.new(name="artist_track", frame=1)
    n_generated = applied.track_count
    jobs.apply_to_scene(bpy.context.scene, result)
    names = [t.name for t in applied.clip.tracking.tracks]
    assert "artist_track" in names
    assert sum(n.startswith("AR_") for n in names) == n_generated
    assert len([o for o in bpy.data.objects if o.get("ar_scene_generated") == "points"]) == 1
    assert mine.name == "artist_track"
