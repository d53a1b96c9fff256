"""The one OpenCV ↔ Blender camera conversion, intrinsics and projection."""
import numpy as np
import pytest

from core.camera import Intrinsics, blender_from_opencv_cam, invert_rigid, opencv_from_blender_cam, project


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _pose(r, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def test_conversion_is_its_own_inverse_and_keeps_the_centre():
    pose = _pose(_rot([1, 2, 3], 0.7), [1, -2, 3])
    blender = blender_from_opencv_cam(pose)
    assert np.allclose(opencv_from_blender_cam(blender), pose)
    assert np.allclose(blender[:3, 3], pose[:3, 3])
    assert np.allclose(blender[:3, :3] @ blender[:3, :3].T, np.eye(3))
    assert np.linalg.det(blender[:3, :3]) == pytest.approx(1.0)


def test_blender_camera_looks_down_minus_z_with_y_up():
    # An OpenCV camera at the origin looking along world +X with image-down = world −Z.
    cv_axes = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])  # x right, y down, z forward
    blender = blender_from_opencv_cam(_pose(cv_axes, [0, 0, 0]))
    forward = -blender[:3, 2]
    up = blender[:3, 1]
    assert np.allclose(forward, [1, 0, 0]) and np.allclose(up, [0, 0, 1])


def test_batched_conversion():
    poses = np.stack([_pose(_rot([0, 0, 1], a), [a, 0, 0]) for a in (0.1, 0.2, 0.3)])
    out = blender_from_opencv_cam(poses)
    assert out.shape == (3, 4, 4)
    assert np.allclose(out[1], blender_from_opencv_cam(poses[1]))


def test_invert_rigid_and_similarity():
    m = _pose(2.5 * _rot([0, 1, 1], 0.4), [0.3, 0.2, -1])
    assert np.allclose(invert_rigid(m) @ m, np.eye(4))


def test_phone_default_intrinsics():
    intr = Intrinsics.phone_default(1920, 1080)
    assert intr.fx == pytest.approx(26 / 36 * 1920)
    assert (intr.cx, intr.cy) == (959.5, 539.5)
    portrait = Intrinsics.phone_default(1080, 1920)
    assert portrait.fx == pytest.approx(intr.fx)
    assert intr.focal_mm() == pytest.approx(26.0)
    assert Intrinsics.phone_default(1920, 1080, focal_mm=30).focal_mm() == pytest.approx(30.0)


def test_scaled_intrinsics_keep_pixel_centres():
    intr = Intrinsics.phone_default(1920, 1080)
    half = intr.scaled(0.5)
    assert (half.width, half.height) == (960, 540)
    assert (half.cx, half.cy) == (479.5, 269.5)


def test_unknown_distortion_model_is_refused():
    with pytest.raises(ValueError, match="distortion model"):
        Intrinsics(1, 1, 0, 0, 2, 2, "fisheye")


def test_projection_matches_opencv():
    import cv2

    intr = Intrinsics(500, 500, 319.5, 239.5, 640, 480, "radial_k1k2", [-0.1, 0.02])
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -1, 3], [1, 1, 6], (50, 3))
    rvec = np.array([0.1, -0.2, 0.05])
    tvec = np.array([0.2, 0.1, 0.5])
    r, _ = cv2.Rodrigues(rvec)
    uv = project(intr, _pose(r, tvec), pts)
    ref, _ = cv2.projectPoints(pts, rvec, tvec, intr.K, intr.opencv_dist())
    assert np.allclose(uv, ref[:, 0], atol=1e-6)
    behind = project(intr, np.eye(4), np.array([[0.0, 0.0, -1.0]]))
    assert np.isnan(behind).all()
