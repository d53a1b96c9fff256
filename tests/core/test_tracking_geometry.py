"""Tracker back end on exact synthetic correspondences (known cameras, noise and outliers)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.tracking import geometry
from core.tracking.bundle import CameraModel, bundle_adjust, reprojection_errors
from core.tracking.keyframes import select_keyframes
from core.tracking.mapper import Map, MapperSettings, final_adjust, find_init_pair
from core.tracking.observations import Observations
from core.tracking.tripod import solve_tripod
from core.progress import never_cancel, no_progress

CAM = CameraModel(700.0, 479.5, 269.5, 0.0, 960, 540)


def _scene(rng, n=400):
    return rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (n, 3))


def _orbit(n_frames, step_deg=1.0, radius=6.5):
    """cam_from_world (R, t) of cameras circling the point (0, 0, 6.5) while looking at it."""
    Rs, ts = [], []
    for i in range(n_frames):
        a = np.radians(step_deg * i)
        R = Rotation.from_euler("y", -a).as_matrix()  # cam_from_world
        centre = np.array([radius * np.sin(a), 0.0, radius - radius * np.cos(a)])
        Rs.append(R)
        ts.append(-R @ centre)
    return np.array(Rs), np.array(ts)


def _observe(cam, R, t, X, rng, noise_px=0.3):
    n_f, n_p = len(R), len(X)
    oc, op = np.repeat(np.arange(n_f), n_p), np.tile(np.arange(n_p), n_f)
    uv = cam.project(R[oc], t[oc], X[op])
    inside = np.isfinite(uv).all(1) & (uv[:, 0] > 0) & (uv[:, 0] < cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height)
    return oc[inside], op[inside], uv[inside] + rng.normal(0, noise_px, (inside.sum(), 2))


def _rotation_deg(Ra, Rb):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(Ra @ Rb.T).as_rotvec()))


def test_two_view_recovers_relative_pose_up_to_scale():
    rng = np.random.default_rng(1)
    X = _scene(rng)
    R, t = _orbit(2, step_deg=8.0)
    oc, op, uv = _observe(CAM, R, t, X, rng)
    xy0, xy1 = uv[oc == 0], uv[oc == 1]
    common = np.intersect1d(op[oc == 0], op[oc == 1])
    xy0 = xy0[np.searchsorted(op[oc == 0], common)]
    xy1 = xy1[np.searchsorted(op[oc == 1], common)].copy()
    xy1[:40] += rng.uniform(-30, 30, (40, 2))  # 10 % gross outliers
    view = geometry.two_view(xy0, xy1, CAM.K)
    R_rel = R[1] @ R[0].T
    t_rel = t[1] - R_rel @ t[0]
    assert _rotation_deg(view.R, R_rel) < 0.3  # minimal-solver accuracy; bundle adjustment follows
    assert np.degrees(np.arccos(view.t @ t_rel / np.linalg.norm(t_rel))) < 2.0
    assert view.inliers[:40].mean() < 0.2 and view.inliers[40:].mean() > 0.9
    assert view.median_angle_deg > 2.0


def test_pnp_recovers_pose_despite_outliers():
    rng = np.random.default_rng(2)
    X = _scene(rng, 300)
    R, t = _orbit(4, step_deg=5.0)
    uv = CAM.project(np.broadcast_to(R[3], (300, 3, 3)), np.broadcast_to(t[3], (300, 3)), X)
    uv = uv + rng.normal(0, 0.3, uv.shape)
    uv[:60] += rng.uniform(20, 60, (60, 2))
    R_est, t_est, inliers = geometry.pnp(X, uv, CAM.K)
    assert _rotation_deg(R_est, R[3]) < 0.05
    assert np.linalg.norm(-R_est.T @ t_est + R[3].T @ t[3]) < 0.01
    assert not inliers[:60].any() and inliers[60:].mean() > 0.95


def test_triangulation_rejects_small_angles_and_bad_observations():
    rng = np.random.default_rng(3)
    near = _scene(rng, 100)
    far = np.column_stack([rng.uniform(-50, 50, (30, 2)), rng.uniform(400, 600, 30)])  # < 1 deg of parallax
    X = np.vstack([near, far])
    R, t = _orbit(2, step_deg=6.0)
    oc, op, uv = _observe(CAM, R, t, X, rng, noise_px=0.2)
    moved = (oc == 1) & (op < 10)
    uv[moved] += [0.0, 15.0]  # broken tracks: the second view is off its epipolar line
    obs = Observations(op, oc + 1, uv, len(X))
    m = Map(CAM, obs, MapperSettings(min_triangulation_angle_deg=1.0))
    m.poses = {1: (R[0], t[0]), 2: (R[1], t[1])}
    m.triangulate_new(2, [1])
    made = set(m.point_track.tolist())
    seen_twice = set(op[oc == 0].tolist()) & set(op[oc == 1].tolist())
    assert not made & set(range(10)), "tracks with a 15 px error must be rejected"
    assert not made & set(range(100, 130)), "tracks with < 1 deg parallax must be rejected"
    assert len(made) >= 0.95 * len(seen_twice & set(range(10, 100)))
    err = np.linalg.norm(m.X - X[m.point_track], axis=1)
    assert np.median(err) < 0.02


def test_bundle_adjustment_reduces_error_and_recovers_focal():
    rng = np.random.default_rng(4)
    true_cam = CameraModel(700.0, 479.5, 269.5, -0.04, 960, 540)
    X = _scene(rng, 500)
    R, t = _orbit(12, step_deg=3.0)
    oc, op, uv = _observe(true_cam, R, t, X, rng)
    uv[::50] += rng.uniform(-40, 40, (len(uv[::50]), 2))  # 2 % outliers
    start = CameraModel(660.0, 479.5, 269.5, 0.0, 960, 540)  # the focal prior is 6 % off
    X0 = X + rng.normal(0, 0.03, X.shape)
    t0 = t + rng.normal(0, 0.01, t.shape)
    before = np.median(reprojection_errors(start, R, t0, X0, oc, op, uv))
    cam, R1, t1, X1 = bundle_adjust(start, R, t0, X0, oc, op, uv, refine_focal=True, refine_k1=True)
    after = np.median(reprojection_errors(cam, R1, t1, X1, oc, op, uv))
    assert after < 0.5 < before
    assert abs(cam.f / 700.0 - 1) < 0.01
    assert abs(cam.k1 + 0.04) < 0.01


def test_structure_refinement_moves_points_onto_their_rays_despite_outliers():
    rng = np.random.default_rng(5)
    X = _scene(rng, 300)
    R, t = _orbit(10, step_deg=2.0)
    oc, op, uv = _observe(CAM, R, t, X, rng, noise_px=0.3)
    uv[::40] += rng.uniform(-30, 30, (len(uv[::40]), 2))  # 2.5 % gross outliers
    X0 = X + rng.normal(0, 0.05, X.shape)
    X1 = geometry.refine_points(CAM.K, R, t, X0, oc, op, uv)
    assert X1.shape == X.shape
    before = np.median(np.linalg.norm(X0 - X, axis=1))
    after = np.linalg.norm(X1 - X, axis=1)
    # 0.3 px over an 18 deg arc at 4-9 m leaves 7 mm median, 28 mm p95 even without outliers; the
    # Cauchy weights keep the outliers from pulling points off (plain least squares: p95 0.2 m)
    assert np.median(after) < 0.1 * before
    assert np.percentile(after, 95) < 0.04
    err = reprojection_errors(CAM, R, t, X1, oc, op, uv)
    assert np.median(err) < 0.35
    # in runs of points (bounded memory), in any row order, to the same result; points without rows (the first,
    # the last, some between) stay where they are
    shuffle = rng.permutation(len(oc))
    for chunk_rows in (1, 97):
        chunked = geometry.refine_points(CAM.K, R, t, X0, oc[shuffle], op[shuffle], uv[shuffle], chunk_rows=chunk_rows)
        assert np.allclose(chunked, X1, atol=1e-9)
    unseen = np.isin(op, [0, 7, 150, len(X) - 1])
    sparse = geometry.refine_points(CAM.K, R, t, X0, oc[~unseen], op[~unseen], uv[~unseen], chunk_rows=50)
    assert np.array_equal(sparse[[0, 7, 150, len(X) - 1]], X0[[0, 7, 150, len(X) - 1]])
    assert np.allclose(np.delete(sparse, [0, 7, 150, len(X) - 1], axis=0), np.delete(X1, [0, 7, 150, len(X) - 1], axis=0),
                       atol=1e-9)


def test_structure_refinement_keeps_points_it_cannot_solve():
    R, t = _orbit(2, step_deg=2.0)
    X0 = np.array([[0.0, 0.0, 6.0], [0.5, 0.2, 7.0]])
    uv = CAM.project(R[[0]], t[[0]], X0[[1]])
    # the first point has no observation, the second only one (a ray, no depth): both stay put
    X1 = geometry.refine_points(CAM.K, R, t, X0, np.array([0]), np.array([1]), uv + 0.5)
    assert np.allclose(X1, X0)


@pytest.mark.parametrize("window", [120, 8])
@pytest.mark.parametrize("thin", [1, 2])
def test_final_adjustment_refines_every_frame_in_one_or_several_windows(window, thin):
    """Also with thinned observations: every other row alone would split the frames into two
    unconnected sets (median error 0.7-1.9 px here), the kept baselines and shared pairs do not."""
    rng = np.random.default_rng(9)
    n_frames = 24
    X = _scene(rng, 1200)
    R, t = _orbit(n_frames, step_deg=0.5)
    oc, op, uv = _observe(CAM, R, t, X, rng, noise_px=0.3)
    first = rng.integers(-5, n_frames, len(X))  # video tracks: each point followed for 6 frames
    seen = (oc >= first[op]) & (oc < first[op] + 6)
    oc, op, uv = oc[seen], op[seen], uv[seen]
    m = Map(CAM, Observations(op, oc + 1, uv, len(X)), MapperSettings(final_window=window, final_thin=thin))
    m.poses = {f + 1: (Rotation.from_rotvec(rng.normal(0, 0.002, 3)).as_matrix() @ R[f], t[f] + rng.normal(0, 0.01, 3))
               for f in range(n_frames)}
    m.add_points(np.arange(len(X)), X + rng.normal(0, 0.02, X.shape))

    def frame_errors():
        Rs = np.stack([m.poses[f + 1][0] for f in range(n_frames)])
        ts = np.stack([m.poses[f + 1][1] for f in range(n_frames)])
        err = reprojection_errors(m.cam, Rs, ts, m.X[m.point_of_track], oc, op, uv)
        return np.array([np.median(err[oc == f]) for f in range(n_frames)])

    before = frame_errors()
    final_adjust(m, m.registered())
    after = frame_errors()
    assert before.min() > 1.0
    # every frame, not just the first window, reaches the 0.3 px noise (thinned: 6-frame tracks cut
    # by 8-frame windows keep few rows, a little above it)
    assert after.max() < (0.45 if thin == 1 else 0.5)


def test_pure_rotation_is_detected_and_solved_as_tripod():
    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(600, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) * 3
    X = dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * rng.uniform(2, 10, (600, 1))
    true_cam = CameraModel(720.0, 479.5, 269.5, 0.0, 960, 540)
    R = np.array([Rotation.from_euler("yx", [0.8 * i, 0.1 * i], degrees=True).as_matrix() for i in range(25)])
    t = np.zeros((25, 3))
    oc, op, uv = _observe(true_cam, R, t, X, rng, noise_px=0.2)
    obs = Observations(op, oc + 1, uv, len(X))
    keys = select_keyframes(obs, list(range(1, 26)), parallax_px=20.0, max_gap=10)
    prior = CameraModel(700.0, 479.5, 269.5, 0.0, 960, 540)
    init, best_angle = find_init_pair(obs, keys, prior.K, min_angle_deg=2.0)
    assert init is None and best_angle < 1.0
    sol = solve_tripod(obs, prior, keys, True, False, no_progress, never_cancel)
    assert sol is not None and len(sol.rotations) == 25
    assert abs(sol.cam.f / 720.0 - 1) < 0.01
    for f, Rf in sol.rotations.items():
        rel_est = Rf @ sol.rotations[1].T
        assert _rotation_deg(rel_est, R[f - 1] @ R[0].T) < 0.05


def test_tripod_solve_is_reproducible_and_recovers_a_wrong_focal():
    rng = np.random.default_rng(8)
    X = rng.normal(size=(500, 3)) + [0, 0, 6]
    true_cam = CameraModel(720.0, 479.5, 269.5, 0.0, 960, 540)
    R = np.array([Rotation.from_euler("yxz", [1.2 * i, 0.3 * i, 0.1 * i], degrees=True).as_matrix() for i in range(20)])
    oc, op, uv = _observe(true_cam, R, np.zeros((20, 3)), X, rng, noise_px=0.3)
    obs = Observations(op, oc + 1, uv, len(X))
    keys = select_keyframes(obs, list(range(1, 21)), parallax_px=25.0, max_gap=10)
    prior = CameraModel(820.0, 479.5, 269.5, 0.0, 960, 540)  # 14 % off
    a = solve_tripod(obs, prior, keys, True, True, no_progress, never_cancel)
    b = solve_tripod(obs, prior, keys, True, True, no_progress, never_cancel)
    assert abs(a.cam.f / 720.0 - 1) < 0.005 and a.cam.k1 == 0.0  # no distortion: k1 is not taken
    assert a.cam.f == b.cam.f and all(np.array_equal(a.rotations[f], b.rotations[f]) for f in a.rotations)
    errors = [_rotation_deg(Rf @ a.rotations[1].T, R[f - 1] @ R[0].T) for f, Rf in a.rotations.items()]
    assert np.median(errors) < 0.02 and max(errors) < 0.05


def test_translation_gives_an_init_pair():
    rng = np.random.default_rng(6)
    X = _scene(rng, 500)
    R, t = _orbit(20, step_deg=1.0)
    oc, op, uv = _observe(CAM, R, t, X, rng)
    obs = Observations(op, oc + 1, uv, len(X))
    keys = select_keyframes(obs, list(range(1, 21)), parallax_px=20.0, max_gap=10)
    init, _ = find_init_pair(obs, keys, CAM.K, min_angle_deg=2.0)
    assert init is not None and init.view.median_angle_deg >= 2.0


@pytest.mark.parametrize("k1", [0.0, -0.08])
def test_undistort_inverts_the_radial_model(k1):
    cam = CameraModel(700.0, 479.5, 269.5, k1, 960, 540)
    pts = np.random.default_rng(7).uniform([0, 0], [960, 540], (200, 2))
    R, t = np.broadcast_to(np.eye(3), (200, 3, 3)), np.zeros((200, 3))
    rays = np.column_stack([(cam.undistort(pts) - [cam.cx, cam.cy]) / cam.f, np.ones(200)])
    assert np.abs(cam.project(R, t, rays) - pts).max() < 1e-6


@pytest.mark.parametrize("n_points, outlier_share, registered", [(400, 0.3, True), (400, 0.6, True), (120, 0.6, False),
                                                                  (400, 0.8, False)])
def test_a_frame_registers_on_enough_agreeing_matches_even_when_half_are_off(n_points, outlier_share, registered):
    """Blurred frames: 60 % of the tracks drifted by a few pixels still leave 160 that fix the pose; 48 of 120
    (or a fifth of the matches) are too few to trust."""
    rng = np.random.default_rng(4)
    X = _scene(rng, n_points)
    R, t = _orbit(2, step_deg=2.0)
    oc, op, uv = _observe(CAM, R, t, X, rng, noise_px=0.3)
    off = (oc == 1) & (rng.random(len(oc)) < outlier_share)
    uv[off] += rng.normal(0, 1.0, (off.sum(), 2)) * 4.0 + np.sign(rng.normal(size=(off.sum(), 2))) * 4.0
    m = Map(CAM, Observations(op, oc + 1, uv, len(X)), MapperSettings())
    m.poses = {1: (R[0], t[0])}
    m.add_points(np.arange(len(X)), X)
    assert m.register(2) == registered
    if registered:
        assert _rotation_deg(m.poses[2][0], R[1]) < 0.05 and np.linalg.norm(m.poses[2][1] - t[1]) < 0.01
