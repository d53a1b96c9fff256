"""The focal that squares a room: recovered on a synthetic room solved with the wrong focal, left alone otherwise."""
import numpy as np
import pytest

from core.camera import Intrinsics, invert_rigid
from core.focal_from_planes import square_room_focal
from core.planes import Plane, fit_plane
from core.reconstruction import Reconstruction
from core.tracking.bundle import CameraModel, bundle_adjust
from tests.core.test_depth_fusion import _look_at

F_TRUE, W, H = 300.0, 320, 240


def _room(rng):
    """Floor z = 0 and walls x = 2, y = 2, seen from a 40° arc of a 1.5 m orbit about the room's corner area."""
    n = 600
    floor = np.column_stack([rng.uniform(-1.0, 2.0, n), rng.uniform(-1.0, 2.0, n), np.zeros(n)])
    wall_x = np.column_stack([np.full(n, 2.0), rng.uniform(-1.0, 2.0, n), rng.uniform(0.0, 2.0, n)])
    wall_y = np.column_stack([rng.uniform(-1.0, 2.0, n), np.full(n, 2.0), rng.uniform(0.0, 2.0, n)])
    points = np.concatenate([floor, wall_x, wall_y])
    labels = np.repeat([0, 1, 2], n)
    centre = np.array([1.0, 1.0, 0.6])
    eyes = [centre + 2.2 * np.array([-np.cos(a), -np.sin(a), 0.0]) + [0.0, 0.0, 0.8]
            for a in np.radians(np.linspace(25.0, 65.0, 24))]
    return points, labels, [_look_at(e, centre) for e in eyes]


def _observe(points, world_from_cams, rng):
    rows = []
    for i, m in enumerate(world_from_cams):
        c = points @ invert_rigid(m)[:3, :3].T + invert_rigid(m)[:3, 3]
        uv = F_TRUE * c[:, :2] / c[:, 2:3] + [W / 2 - 0.5, H / 2 - 0.5]
        ok = (c[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        for p in np.flatnonzero(ok):
            rows.append([p, i + 1, *(uv[p] + rng.normal(0.0, 0.3, 2))])
    return np.array(rows)


def _solve(points, world_from_cams, obs, focal_px):
    """The room bundle-adjusted with the focal held at focal_px (as a self-calibration that settled there would)."""
    cam_from_world = np.stack([invert_rigid(m) for m in world_from_cams])
    cam = CameraModel(focal_px, W / 2 - 0.5, H / 2 - 0.5, 0.0, W, H)
    cam, R, t, X = bundle_adjust(cam, cam_from_world[:, :3, :3], cam_from_world[:, :3, 3], points,
                                 (obs[:, 1] - 1).astype(int), obs[:, 0].astype(int), obs[:, 2:], max_iterations=50)
    cam_from_world[:, :3, :3], cam_from_world[:, :3, 3] = R, t
    world = invert_rigid(cam_from_world)
    n = len(X)
    return Reconstruction(Intrinsics(focal_px, focal_px, W / 2 - 0.5, H / 2 - 0.5, W, H), np.arange(1, len(R) + 1),
                          world, np.zeros(len(R)), np.zeros(len(R)), X, np.zeros((n, 3)), np.zeros(n), obs,
                          quality={"focal_refined": True})


def _planes(rec, labels):
    out = []
    for k in range(3):
        idx = np.flatnonzero(labels == k)
        normal, offset = fit_plane(rec.points_xyz[idx])
        out.append(Plane(normal, offset, idx, np.zeros((0, 3)), 1.0))
    return out


@pytest.fixture(scope="module")
def room():
    rng = np.random.default_rng(3)
    points, labels, cams = _room(rng)
    obs = _observe(points, cams, rng)
    seen = np.flatnonzero(np.bincount(obs[:, 0].astype(int), minlength=len(points)) >= 2)
    index = np.full(len(points), -1)
    index[seen] = np.arange(len(seen))
    obs = obs[np.isin(obs[:, 0], seen)]
    obs[:, 0] = index[obs[:, 0].astype(int)]
    return points[seen], labels[seen], cams, obs  # a solve's points are all seen twice or more


def test_a_room_solved_with_a_short_focal_is_squared_back_to_the_true_one(room):
    points, labels, cams, obs = room
    rec = _solve(points, cams, obs, 0.96 * F_TRUE)
    squared, info = square_room_focal(rec, _planes(rec, labels))
    assert info is not None and info.applied, info
    assert info.worst_deg_before > 1.5 and info.worst_deg_after < 0.5 * info.worst_deg_before
    assert squared.intrinsics.fx == pytest.approx(F_TRUE, rel=0.01)
    assert rec.intrinsics.fx == pytest.approx(0.96 * F_TRUE)  # the input is left as it was


def test_a_square_room_is_left_alone(room):
    points, labels, cams, obs = room
    rec = _solve(points, cams, obs, F_TRUE)
    squared, info = square_room_focal(rec, _planes(rec, labels))
    assert info is None and squared is rec


def test_no_perpendicular_planes_no_evidence(room):
    points, labels, cams, obs = room
    rec = _solve(points, cams, obs, 0.96 * F_TRUE)
    floor_only = [p for p in _planes(rec, labels)[:1]]
    assert square_room_focal(rec, floor_only) == (rec, None)
