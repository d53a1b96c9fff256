"""Tracking-benchmark metrics on exact synthetic trajectories."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.metrics import (align_rotations, apply_similarity, ar_sliding, ate, evaluate, pinned_points,
                           relative_rotation_error_deg, umeyama)
from core.camera import Intrinsics


def _orbit(n=30, radius=2.0, height=1.4):
    """OpenCV world_from_cam poses on an arc, looking at the origin."""
    poses = []
    for a in np.linspace(0.0, 1.2, n):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        m = np.eye(4)
        m[:3, :3] = np.column_stack([x, y, z])
        m[:3, 3] = eye
        poses.append(m)
    return np.array(poses)


def _similarity(scale=2.5, seed=0):
    m = np.eye(4)
    m[:3, :3] = scale * Rotation.random(random_state=seed).as_matrix()
    m[:3, 3] = [0.3, -1.2, 4.0]
    return m


INTR = Intrinsics.phone_default(960, 540)
POINTS = np.array([[0.1, 0.2, 0.0], [-0.3, 0.1, 0.0], [0.0, -0.2, 0.0]])


def test_umeyama_recovers_a_known_similarity():
    src = np.random.default_rng(0).normal(size=(50, 3))
    m = _similarity()
    dst = src @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(umeyama(src, dst), m, atol=1e-10)


def test_identity_alignment_gives_zero_error():
    true = _orbit()
    res = evaluate(np.arange(1, 31), true, INTR, np.arange(1, 31), true, INTR, POINTS, tripod=False)
    assert res["ate_pct"] == pytest.approx(0.0, abs=1e-9)
    assert res["drift_px"] == pytest.approx(0.0, abs=1e-9) and res["jitter_px"] == pytest.approx(0.0, abs=1e-9)
    assert res["frames_registered_pct"] == 100.0 and res["focal_error_pct"] == 0.0


def test_similarity_of_the_estimate_is_undone():
    true = _orbit()
    est = apply_similarity(_similarity(), true)  # the same track in arbitrary units and axes
    a = ate(est, true)
    assert a["rmse_m"] == pytest.approx(0.0, abs=1e-9)
    res = evaluate(np.arange(1, 31), est, INTR, np.arange(1, 31), true, INTR, POINTS, tripod=False)
    assert res["drift_px"] == pytest.approx(0.0, abs=1e-6)


def _straight_shake(n=40):
    """Cameras on a straight line looking along +y with a small shake in orientation (centres exactly collinear)."""
    rng = np.random.default_rng(5)
    poses = []
    for i, x in enumerate(np.linspace(-0.5, 0.5, n)):
        m = np.eye(4)
        base = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # cam x, y, z columns: looking along +y
        m[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ base
        m[:3, 3] = [x, -2.0, 1.2]
        poses.append(m)
    return np.array(poses)


STRAIGHT_POINTS = np.array([[0.2, 0.0, 0.7], [-0.3, 0.3, 0.7], [0.0, -0.2, 0.7]])


def test_pinned_points_are_where_the_estimate_puts_the_surface():
    true = _straight_shake()
    np.testing.assert_allclose(pinned_points(STRAIGHT_POINTS, INTR, true, INTR, true), STRAIGHT_POINTS, atol=1e-9)
    m = _similarity()
    est = apply_similarity(m, true)
    expected = STRAIGHT_POINTS @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(pinned_points(STRAIGHT_POINTS, INTR, true, INTR, est), expected, atol=1e-6)
    far = np.array([[0.0, 50.0, -40.0]])  # never in view: not pinned
    assert np.isnan(pinned_points(far, INTR, true, INTR, true)).all()


def test_sliding_needs_no_alignment_on_a_straight_path():
    """Collinear centres leave a Sim(3) on them free to turn about the line; an exact similarity of the
    truth must still show no sliding."""
    true = _straight_shake()
    est = apply_similarity(_similarity(seed=4), true)
    res = evaluate(np.arange(1, 41), est, INTR, np.arange(1, 41), true, INTR, STRAIGHT_POINTS, tripod=False)
    assert res["drift_px"] == pytest.approx(0.0, abs=1e-6) and res["jitter_px"] == pytest.approx(0.0, abs=1e-6)
    wobble = est.copy()
    wobble[::2, :3, :3] = wobble[::2, :3, :3] @ Rotation.from_rotvec([0.0, 0.002, 0.0]).as_matrix()
    res = evaluate(np.arange(1, 41), wobble, INTR, np.arange(1, 41), true, INTR, STRAIGHT_POINTS, tripod=False)
    assert res["jitter_px"] > 0.5 * INTR.fx * 0.002


def test_ate_is_a_fraction_of_path_length():
    true = _orbit()
    est = true.copy()
    est[::2, 0, 3] += 0.01  # ±5 mm zig-zag cannot be aligned away
    a = ate(est, true)
    assert 0.003 < a["rmse_m"] < 0.006
    assert a["ate_pct"] == pytest.approx(100 * a["rmse_m"] / a["path_m"])
    assert a["path_m"] == pytest.approx(2.0 * 1.2, rel=1e-3)


def test_constant_offset_gives_zero_drift_but_a_wobble_does_not():
    true = _orbit()
    # A constant pixel offset: shift the principal point of the estimate.
    shifted = Intrinsics(INTR.fx, INTR.fy, INTR.cx + 7.0, INTR.cy - 3.0, INTR.width, INTR.height)
    s = ar_sliding(POINTS, shifted, true, POINTS, INTR, true)
    assert s["drift_px"] == pytest.approx(0.0, abs=1e-9) and s["jitter_px"] == pytest.approx(0.0, abs=1e-9)
    wobble = true.copy()
    for i in range(len(wobble)):
        wobble[i, :3, :3] = wobble[i, :3, :3] @ Rotation.from_rotvec([0.0, 0.002 * (-1) ** i, 0.0]).as_matrix()
    s = ar_sliding(POINTS, INTR, wobble, POINTS, INTR, true)
    expected_px = INTR.fx * 0.002  # a 2 mrad yaw moves the image by about fx · angle
    assert s["drift_px"] == pytest.approx(expected_px, rel=0.1)
    assert s["jitter_px"] == pytest.approx(2 * expected_px, rel=0.1)


def test_tripod_rotation_error_and_alignment():
    rots = Rotation.from_euler("zyx", np.column_stack([np.linspace(0, 0.5, 20), np.zeros(20), np.zeros(20)]))
    true = np.repeat(np.eye(4)[None], 20, axis=0)
    true[:, :3, :3] = rots.as_matrix()
    true[:, :3, 3] = [1.0, 2.0, 1.4]
    frame_rot = Rotation.random(random_state=3).as_matrix()
    est = true.copy()
    est[:, :3, :3] = frame_rot @ true[:, :3, :3]  # another world frame: no error relative to frame 1
    est[:, :3, 3] = 0.0
    np.testing.assert_allclose(align_rotations(est, true), frame_rot.T, atol=1e-9)
    assert relative_rotation_error_deg(est, true)["max_deg"] == pytest.approx(0.0, abs=1e-6)
    est[10:, :3, :3] = est[10:, :3, :3] @ Rotation.from_rotvec([0.0, np.radians(1.0), 0.0]).as_matrix()
    err = relative_rotation_error_deg(est, true)
    assert err["max_deg"] == pytest.approx(1.0, abs=1e-6)
    pts = np.array([[1.2, 2.1, 3.4], [0.8, 2.2, 3.0]])  # in view: these cameras look along world +z
    res = evaluate(np.arange(1, 21), est, INTR, np.arange(1, 21), true, INTR, pts, tripod=True)
    assert res["ate_pct"] is None and res["rotation_max_deg"] == pytest.approx(1.0, abs=1e-6)
    assert res["drift_px"] > 1.0


def test_missing_frames_lower_the_registered_fraction():
    true = _orbit()
    keep = np.arange(0, 30, 3)
    res = evaluate(keep + 1, true[keep], INTR, np.arange(1, 31), true, INTR, POINTS, tripod=False)
    assert res["frames_registered_pct"] == pytest.approx(100 * 10 / 30)
    assert res["ate_pct"] == pytest.approx(0.0, abs=1e-9)


def test_a_wrong_solve_is_scored_not_refused():
    """An estimate whose cameras face away from the points (a failed solve) still gives numbers."""
    true = _straight_shake()
    wrong = true.copy()
    wrong[:, :3, :3] = wrong[:, :3, :3] @ Rotation.from_rotvec([0.0, np.pi, 0.0]).as_matrix()
    wrong[20:, :3, :3] = true[20:, :3, :3]
    res = evaluate(np.arange(1, 41), wrong, INTR, np.arange(1, 41), true, INTR, STRAIGHT_POINTS, tripod=False)
    assert res["ate_pct"] is not None


def _tracked(true_cv: np.ndarray, points: np.ndarray, noise_px: float, seed: int = 0):
    """A solve that is the truth itself, its tracks the true projections with noise; and its ground truth dict."""
    from core.camera import blender_from_opencv_cam, invert_rigid, project
    from core.reconstruction import Reconstruction

    rng = np.random.default_rng(seed)
    obs = []
    for f, pose in enumerate(true_cv, start=1):
        uv = project(INTR, invert_rigid(pose), points) + rng.normal(0.0, noise_px, (len(points), 2))
        obs += [[i, f, u, v] for i, (u, v) in enumerate(uv)]
    frames = np.arange(1, len(true_cv) + 1)
    rec = Reconstruction(INTR, frames, true_cv.copy(), np.zeros(len(frames)), np.full(len(frames), len(points)),
                         points.copy(), np.zeros((len(points), 3), np.uint8), np.zeros(len(points)), np.array(obs))
    gt = {"intrinsics": INTR.to_dict(),
          "frames": [{"frame": int(f), "world_from_cam": blender_from_opencv_cam(p).tolist()}
                     for f, p in zip(frames, true_cv)]}
    return rec, gt


def test_track_reprojection_tells_a_solve_the_tracks_prefer_from_one_they_do_not():
    """Exact tracks: truth and solve both reproject at ~0. A solve with one camera turned by 0.3 degrees reprojects
    worse than the true cameras on the same tracks. On tracks with 0.5 px noise the true cameras reproject at about
    the noise: their DLT points absorb a little of it, so they beat a solve that keeps the noise-free points."""
    from bench.metrics import track_reprojection_px, true_track_points

    true_cv = _orbit(12)
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-0.5, 0.5, (60, 2)), rng.uniform(0.0, 0.4, 60)])
    rec, gt = _tracked(true_cv, points, 0.0)
    assert np.allclose(true_track_points(rec, gt), points, atol=1e-6)
    solve, truth = track_reprojection_px(rec, gt)
    assert solve < 1e-6 and truth < 1e-6
    turned = rec.world_from_cv_cam.copy()
    turned[5, :3, :3] = turned[5, :3, :3] @ Rotation.from_euler("y", 0.3, degrees=True).as_matrix()
    rec.world_from_cv_cam = turned
    solve, truth = track_reprojection_px(rec, gt)
    assert solve > 0.2 and truth < 1e-6
    noisy, gt = _tracked(true_cv, points, 0.5)
    solve, truth = track_reprojection_px(noisy, gt)
    assert 0.3 < truth < 0.7  # the points triangulated from the noisy tracks absorb a little of the noise
    assert solve > truth  # the solve's points are the noise-free ones, its cameras the true ones
