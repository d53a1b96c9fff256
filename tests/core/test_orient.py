"""World frame: up, floor at z = 0, origin, and the order of metric scale sources."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.orient import (DEFAULT_CAMERA_HEIGHT_M, ScaleHint, camera_up_vectors, estimate_up, orient_scene,
                         relabel_planes, transform_plane)
from core.planes import Plane, detect_planes

from test_planes import rectangle, room  # tests/core is on sys.path (pytest rootdir-less import)

SCALE = 0.25  # metres are 4 units in the "old" reconstruction frame
ROTATION = Rotation.from_euler("xyz", [100, -30, 40], degrees=True).as_matrix()
SHIFT = np.array([2.0, -3.0, 1.0])


def old_from_metric(points):
    return (points / SCALE) @ ROTATION.T + SHIFT


def look_at(centre, target):
    """OpenCV world_from_cam of a level camera at `centre` looking at `target` (metric, Z up)."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = centre
    return pose


def poses_old(poses_metric):
    out = poses_metric.copy()
    out[:, :3, :3] = ROTATION @ poses_metric[:, :3, :3]
    out[:, :3, 3] = old_from_metric(poses_metric[:, :3, 3])
    return out


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    pts_m, _ = room(rng, noise=0.003, outliers=500, clutter=1500)
    cams_m = np.array([look_at(np.array([3.5, 0.5 + 0.2 * i, 1.3 + 0.05 * i]), [2.0, 2.0, 0.0]) for i in range(5)])
    pts = old_from_metric(pts_m)
    planes = detect_planes(pts)
    return pts, planes, poses_old(cams_m), cams_m


def test_floor_at_zero_up_and_origin(scene):
    pts, planes, poses, cams_m = scene
    o = orient_scene(pts, planes, poses, ScaleHint(gallery_m_per_unit=SCALE))
    up_true = ROTATION @ [0, 0, 1.0]
    assert np.degrees(np.arccos(o.up @ up_true)) < 0.5
    assert o.up_source == "planes+camera"
    m = o.new_from_old
    new_planes = relabel_planes([transform_plane(p, m) for p in planes])
    floor = new_planes[o.floor_plane]
    assert floor.label == "floor"
    assert np.degrees(np.arccos(floor.normal[2])) < 0.5 and abs(floor.offset) < 1e-4
    floor_z = pts[floor.inlier_indices] @ m[:3, :3].T[:, 2] + m[2, 3]
    assert abs(np.median(floor_z)) < 0.002
    assert sorted(p.label for p in new_planes) == ["floor", "table", "wall"]
    table = next(p for p in new_planes if p.label == "table")
    assert abs(-table.offset - 0.72) < 0.01
    # origin: where the first camera's optical axis meets the floor; that camera looks along +Y
    new_poses = m @ poses
    c0, axis = new_poses[0, :3, 3], new_poses[0, :3, 2] / SCALE
    hit = c0 - c0[2] / axis[2] * axis
    np.testing.assert_allclose(hit, 0.0, atol=0.01)
    assert axis[0] == pytest.approx(0.0, abs=1e-6) and axis[1] > 0
    assert o.to_report()["scale"] == {"value": SCALE, "source": "gallery_object"}


def test_scale_sources_in_order(scene):
    pts, planes, poses, cams_m = scene
    a, b = pts[10], pts[2000]
    true_distance = np.linalg.norm(a - b) * SCALE
    noisy = true_distance * 1.01
    floor = next(i for i, p in enumerate(planes) if p.label == "floor")
    hint = ScaleHint(gallery_m_per_unit=SCALE, point_a=a, point_b=b, distance_m=noisy,
                     plane_index=floor, plane_area_m2=16.0, sidecar_cam_centres_m=cams_m[:, :3, 3],
                     camera_height_m=1.1)
    expected = [("gallery_object", 1e-12), ("user_distance", 0.011), ("plane_size", 0.02),
                ("sidecar_poses", 1e-9), ("camera_height", None)]
    for source, tol in expected:
        o = orient_scene(pts, planes, poses, hint)
        assert o.scale_source == source
        if tol is not None:
            assert abs(o.scale_m_per_unit / SCALE - 1) < tol, (source, o.scale_m_per_unit)
        if source == "gallery_object":
            hint.gallery_m_per_unit = None
        elif source == "user_distance":
            hint.distance_m = None
        elif source == "plane_size":
            hint.plane_index = None
        elif source == "sidecar_poses":
            hint.sidecar_cam_centres_m = None
    new_centres = poses[:, :3, 3] @ o.new_from_old[:3, :3].T + o.new_from_old[:3, 3]
    assert np.mean(new_centres[:, 2]) == pytest.approx(1.1, rel=0.01)  # the given camera height
    o = orient_scene(pts, planes, poses, ScaleHint())
    assert o.scale_source == "default_camera_height"
    new_centres = poses[:, :3, 3] @ o.new_from_old[:3, :3].T + o.new_from_old[:3, 3]
    assert np.mean(new_centres[:, 2]) == pytest.approx(DEFAULT_CAMERA_HEIGHT_M, rel=0.01)


def test_bad_hints_fall_through_with_warnings(scene):
    pts, planes, poses, _ = scene
    hint = ScaleHint(gallery_m_per_unit=-1.0, point_a=pts[0], point_b=pts[0], distance_m=2.0,
                     plane_index=99, plane_area_m2=1.0, sidecar_cam_centres_m=np.zeros((2, 3)),
                     camera_height_m=float("nan"))
    o = orient_scene(pts, planes, poses, hint)
    assert o.scale_source == "default_camera_height"
    text = " ".join(o.warnings)
    for word in ("gallery", "coincide", "no plane 99", "sidecar", "camera height"):
        assert word in text


def test_estimate_up_sources():
    rng = np.random.default_rng(1)
    tilt = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    floor = detect_planes(rectangle(rng, 3000, [0, 0, 0], [3, 0, 0], [0, 3, 0], 0.002) @ tilt.T)
    wall_a = Plane(tilt @ [1.0, 0, 0], 0.0, np.arange(50), np.zeros((3, 3)), 5.0)
    wall_b = Plane(tilt @ [0, 1.0, 0], 0.0, np.arange(50), np.zeros((3, 3)), 5.0)
    cams_up = np.array([[0.1, 0.0, 1.0], [-0.1, 0.2, 0.9]])  # roughly up, 10-20 degrees off
    up_true = tilt @ [0, 0, 1.0]
    up, source = estimate_up(floor, cams_up)
    assert source == "planes+camera" and np.degrees(np.arccos(up @ up_true)) < 0.5
    up, source = estimate_up(floor, -cams_up)  # an upside-down camera average flips the sign
    assert up @ up_true < -0.999
    up, source = estimate_up([wall_a, wall_b], cams_up)
    assert source == "walls+camera" and np.degrees(np.arccos(up @ up_true)) < 1e-6
    up, source = estimate_up([wall_a], cams_up)
    assert source == "walls+camera" and abs(up @ wall_a.normal) < 1e-9
    up, source = estimate_up(floor, cams_up, gravity=[0, 0, -9.8])
    assert source == "gravity" and np.allclose(up, [0, 0, 1])
    up, source = estimate_up([], cams_up)
    assert source == "camera" and np.allclose(up, cams_up.mean(axis=0) / np.linalg.norm(cams_up.mean(axis=0)))
    assert estimate_up([], None)[1] == "default"
    # cameras' Blender +Y is the OpenCV -Y axis
    pose = look_at(np.array([0.0, -2.0, 1.5]), [0.0, 0.0, 1.5])
    np.testing.assert_allclose(camera_up_vectors(pose[None])[0], [0, 0, 1], atol=1e-12)


def test_camera_looking_away_from_floor_puts_origin_below_it():
    rng = np.random.default_rng(2)
    floor_pts = rectangle(rng, 3000, [-2, -2, 0], [4, 0, 0], [0, 4, 0], 0.001)
    planes = detect_planes(floor_pts)
    cam = look_at(np.array([0.5, 0.3, 2.0]), [0.5, 5.0, 3.0])  # looking slightly upwards
    o = orient_scene(floor_pts, planes, cam[None], None)
    new_c = o.new_from_old[:3, :3] @ cam[:3, 3] + o.new_from_old[:3, 3]
    np.testing.assert_allclose(new_c, [0, 0, DEFAULT_CAMERA_HEIGHT_M], atol=1e-6)
    assert any("does not look at the floor" in w for w in o.warnings)


def test_no_planes_uses_lowest_points():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(500, 3)) + [0, 0, 5]
    o = orient_scene(pts, [], np.zeros((0, 4, 4)), None)
    assert o.floor_plane is None and o.up_source == "default"
    z = pts @ o.new_from_old[:3, :3].T[:, 2] + o.new_from_old[2, 3]
    assert np.percentile(z, 1) == pytest.approx(0.0, abs=1e-9)
    assert o.warnings


def test_transform_plane_keeps_points_on_it():
    rng = np.random.default_rng(4)
    pts = rectangle(rng, 500, [0, 0, 1], [1, 0, 0.2], [0, 1, 0], 0.0)
    plane = detect_planes(pts)[0]
    m = np.eye(4)
    m[:3, :3] = 3.0 * ROTATION
    m[:3, 3] = SHIFT
    moved = transform_plane(plane, m)
    new_pts = pts @ m[:3, :3].T + m[:3, 3]
    assert np.abs(new_pts @ moved.normal + moved.offset).max() < 1e-9
    assert moved.area_m2 == pytest.approx(9.0 * plane.area_m2)
    assert np.abs(moved.polygon @ moved.normal + moved.offset).max() < 1e-9
