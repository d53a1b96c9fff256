"""Plane detection on synthetic clouds with known planes."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import Cancelled
from core.planes import PlaneOptions, _tilted_slab, detect_planes, interior_point, plane_outline, planes_to_json
from core.pointio import write_ply

UP = np.array([0.0, 0.0, 1.0])


def rectangle(rng, n, origin, u, v, noise):
    """n points uniformly on the parallelogram origin + a·u + b·v, with Gaussian noise along its normal."""
    origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
    normal = np.cross(u, v) / np.linalg.norm(np.cross(u, v))
    ab = rng.random((n, 2))
    return origin + ab[:, :1] * u + ab[:, 1:] * v + rng.normal(0.0, noise, (n, 1)) * normal


def spheres(rng, n, centres, radii, noise):
    which = rng.integers(0, len(centres), n)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(centres)[which] + d * np.asarray(radii)[which, None] + rng.normal(0, noise, (n, 3))


def room(rng, noise=0.0, outliers=0, clutter=0, scale=1.0):
    """Floor 4x4 m (z = 0), wall x = 0 (4 x 2.5 m), table top 1.2 x 0.8 m at z = 0.72.

    Returns points and the true planes as (normal, label, centre of the surface) in the same units.
    """
    parts = [
        rectangle(rng, 8000, [0, 0, 0], [4, 0, 0], [0, 4, 0], noise),
        rectangle(rng, 5000, [0, 0, 0], [0, 4, 0], [0, 0, 2.5], noise),
        rectangle(rng, 1200, [1.5, 1.5, 0.72], [1.2, 0, 0], [0, 0.8, 0], noise),
    ]
    if clutter:
        parts.append(spheres(rng, clutter, [[1, 3, 0.12], [3, 3.4, 0.15], [2.0, 1.9, 0.8]], [0.12, 0.15, 0.08], noise))
    if outliers:
        parts.append(rng.random((outliers, 3)) * [4, 4, 2.5])
    truth = [(np.array([0, 0, 1.0]), "floor", [2, 2, 0]),
             (np.array([1.0, 0, 0]), "wall", [0, 2, 1.25]),
             (np.array([0, 0, 1.0]), "table", [2.1, 1.9, 0.72])]
    truth = [(n, label, np.asarray(c) * scale) for n, label, c in truth]
    return np.concatenate(parts) * scale, truth


def match(planes, normal, centre):
    """The detected plane closest to a true one: (plane, normal error deg, distance of the true
    surface's centre from the detected plane)."""
    best = None
    for p in planes:
        angle = np.degrees(np.arccos(min(1.0, abs(p.normal @ normal))))
        err = abs(p.normal @ centre + p.offset)
        if angle < 5 and (best is None or err < best[2]):
            best = (p, angle, err)
    return best


def test_exact_planes_found_exactly_and_labelled():
    rng = np.random.default_rng(0)
    pts, truth = room(rng)
    result = detect_planes(pts, up=UP)
    assert len(result) == 3, [p.to_report()["inliers"] for p in result]
    for normal, label, centre in truth:
        plane, angle, err = match(result, normal, centre)
        assert angle < 1e-4 and err < 1e-6
        assert plane.label == label
    floor = next(p for p in result if p.label == "floor")
    assert floor.normal @ UP > 0.999  # horizontal normals point up
    assert abs(floor.area_m2 - 16.0) < 0.4
    assert len(floor.inlier_indices) >= 7900


def test_noisy_planes_with_outliers_and_clutter_in_arbitrary_units():
    rng = np.random.default_rng(1)
    scale = 0.037  # cloud units are not metres: thresholds must follow the cloud
    pts, truth = room(rng, noise=0.003, outliers=1000, clutter=3000, scale=scale)
    rotation = Rotation.random(random_state=5).as_matrix()
    shift = np.array([3.0, -1.0, 0.2])
    pts = pts @ rotation.T + shift
    result = detect_planes(pts, up=rotation @ UP)
    assert len(result) == 3, [(p.label, len(p.inlier_indices)) for p in result]
    for normal, label, centre in truth:
        plane, angle, err = match(result, rotation @ normal, rotation @ centre + shift)
        assert angle < 1.0
        assert err / scale < 0.01  # offset within 1 cm in metres
        assert plane.label == label
    assert result.distance_threshold / scale < 0.02


def test_near_parallel_planes_stay_apart():
    rng = np.random.default_rng(2)
    floor = rectangle(rng, 6000, [0, 0, 0], [3, 0, 0], [0, 3, 0], 0.001)
    under_board = (floor[:, 0] > 1) & (floor[:, 0] < 1.6) & (floor[:, 1] > 1) & (floor[:, 1] < 1.6)
    board = rectangle(rng, 400, [1, 1, 0.01], [0.6, 0, 0], [0, 0.6, 0], 0.001)  # a mat 1 cm high
    shelf = rectangle(rng, 400, [2, 2, 0.3], [0.6, 0, 0], [0, 0.6, 0], 0.001)
    result = detect_planes(np.concatenate([floor[~under_board], board, shelf]), up=UP)
    heights = sorted(-p.offset for p in result)
    assert len(result) == 3
    np.testing.assert_allclose(heights, [0.0, 0.01, 0.3], atol=0.002)
    assert sorted(p.label for p in result) == ["floor", "table", "table"]


def test_curved_clutter_and_scattered_points_give_no_plane():
    rng = np.random.default_rng(3)
    blob = spheres(rng, 4000, [[0, 0, 0], [1, 0, 0]], [0.3, 0.2], 0.002)
    scattered = rng.random((1000, 3))
    result = detect_planes(np.concatenate([blob, scattered]))
    assert list(result) == []
    assert result.warnings and "no plane" in result.warnings[0]


def test_one_wall_only_and_too_few_points():
    rng = np.random.default_rng(4)
    wall = rectangle(rng, 2000, [0, 0, 0], [0, 3, 0], [0, 0, 2], 0.002)
    result = detect_planes(wall, up=UP)
    assert [p.label for p in result] == ["wall"]
    assert abs(abs(result[0].normal[0]) - 1) < 1e-4

    few = detect_planes(wall[:12])
    assert list(few) == [] and "only 12 points" in few.warnings[0]
    assert list(detect_planes(np.zeros((0, 3)))) == []
    # 40 points on a plane are enough with the default minimum support of 30, but not with 50
    assert len(detect_planes(rectangle(rng, 40, [0, 0, 0], [1, 0, 0], [0, 1, 0], 0.0))) == 1
    assert len(detect_planes(rectangle(rng, 40, [0, 0, 0], [1, 0, 0], [0, 1, 0], 0.0),
                             PlaneOptions(min_support=50))) == 0


def test_metric_threshold_option_and_cancel():
    rng = np.random.default_rng(5)
    pts, _ = room(rng, noise=0.002)
    result = detect_planes(pts, PlaneOptions(m_per_unit=0.5, distance_threshold_m=0.004))
    assert result.distance_threshold == pytest.approx(0.008)
    assert len(result) == 3
    with pytest.raises(Cancelled):
        detect_planes(pts, should_cancel=lambda: True)


def test_outline_is_tight_and_area_matches():
    rng = np.random.default_rng(6)
    # an L-shaped floor: the concave corner must not be filled in as a convex hull would
    a = rectangle(rng, 4000, [0, 0, 0], [2, 0, 0], [0, 1, 0], 0.0)
    b = rectangle(rng, 2000, [0, 1, 0], [1, 0, 0], [0, 1, 0], 0.0)
    pts = np.concatenate([a, b])
    polygon, area = plane_outline(pts, UP, 0.0)
    assert abs(area - 3.0) / 3.0 < 0.03
    assert np.all(np.abs(polygon[:, 2]) < 1e-9)
    assert polygon[:, 0].min() > -0.05 and polygon[:, 0].max() < 2.05
    assert polygon[:, 1].min() > -0.05 and polygon[:, 1].max() < 2.05


def test_planes_to_json_guesses_up_and_is_json_ready(tmp_path):
    rng = np.random.default_rng(7)
    pts, _ = room(rng, noise=0.002)
    rotation = Rotation.random(random_state=8).as_matrix()
    write_ply(tmp_path / "room.ply", pts @ rotation.T)
    report = planes_to_json(tmp_path / "room.ply")
    json.dumps(report)
    labels = sorted(p["label"] for p in report["planes"])
    assert labels == ["floor", "table", "wall"]
    assert np.degrees(np.arccos(np.dot(report["up"], rotation @ UP))) < 0.5
    floor = next(p for p in report["planes"] if p["label"] == "floor")
    assert floor["inliers"] > 7000 and len(floor["polygon"]) >= 4


def test_stray_points_spread_under_the_floor_are_no_floor():
    """A few points scattered widely just below the floor (mis-triangulated ones, reflections) can form a
    plane with a large outline; the floor is the lowest horizontal plane that is large in area and support."""
    from dataclasses import replace

    from core.planes import label_planes

    rng = np.random.default_rng(7)
    pts, _ = room(rng)
    planes = detect_planes(pts, up=UP)
    floor = next(p for p in planes if p.label == "floor")
    stray_pts = rectangle(rng, 60, [0.2, 0.2, -0.06], [3.6, 0, 0], [0, 3.6, 0], 0.001)
    stray = replace(floor, offset=0.06, inlier_indices=np.arange(60), polygon=stray_pts[[0, 1, 2]],
                    area_m2=13.0, label="other")
    labels = [p.label for p in label_planes(list(planes) + [stray], UP)]
    assert labels.count("floor") == 1 and labels[planes.index(floor)] == "floor"
    assert labels[-1] != "floor"


def test_a_floor_bent_by_less_than_the_band_is_one_plane():
    """A tracked floor bends by about the detection band: the points beyond one piece's band then form a
    parallel 'plane' right next to it. Pieces closer than the band are one surface (a mat several bands high is
    not: see test_near_parallel_planes_stay_apart)."""
    rng = np.random.default_rng(11)
    flat = rectangle(rng, 6000, [0, 0, 0], [3, 0, 0], [0, 3, 0], 0.003)
    band = detect_planes(flat, up=UP).distance_threshold
    step = 0.9 * band
    left = rectangle(rng, 3000, [0, 0, 0], [1.5, 0, 0], [0, 3, 0], 0.003)
    right = rectangle(rng, 3000, [1.5, 0, step], [1.5, 0, 0], [0, 3, 0], 0.003)
    result = detect_planes(np.concatenate([left, right]), up=UP)
    assert len(result) == 1 and result[0].label == "floor"
    assert len(result[0].inlier_indices) > 0.8 * 6000
    n, d = result[0].normal, result[0].offset
    assert abs(-(n[:2] @ [1.5, 1.5] + d) / n[2] - step / 2) < 0.25 * band  # through the middle of the step


def test_up_guess_follows_measured_surface_not_outline_area():
    """Without an up vector, up is the normal of the plane family with the most inliers: a sparsely tracked
    wall spans a larger outline than the floor but carries fewer points."""
    rng = np.random.default_rng(12)
    floor = rectangle(rng, 3000, [0, 0, 0], [4, 0, 0], [0, 4, 0], 0.002)
    table = rectangle(rng, 600, [1.5, 1.5, 0.72], [1.2, 0, 0], [0, 0.8, 0], 0.002)
    wall = rectangle(rng, 1500, [0, 0, 0], [0, 6, 0], [0, 0, 3.5], 0.002)  # 21 m² of outline, half the points
    result = detect_planes(np.concatenate([floor, table, wall]))
    assert result.up is not None and abs(result.up @ UP) > 0.999
    assert sorted(p.label for p in result) == ["floor", "table", "wall"]


def test_interior_point_of_an_l_shaped_tilted_outline_is_deep_inside():
    # an L whose vertex mean lies in its notch (outside the shape), in a tilted plane
    l_uv = np.array([[0, 0], [3, 0], [3, 0.6], [0.6, 0.6], [0.6, 3], [0, 3]], float)
    normal = np.array([0.0, 0.6, 0.8])
    u = np.cross([1.0, 0, 0], normal)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    polygon = np.array([2.0, 1.0, -0.5]) + l_uv[:, :1] * u + l_uv[:, 1:] * v
    point = interior_point(polygon, normal)
    uv = np.array([(point - polygon[0]) @ u, (point - polygon[0]) @ v])
    assert abs((point - polygon[0]) @ normal) < 1e-9
    inside = (0 <= uv[0] <= 3 and 0 <= uv[1] <= 0.6) or (0 <= uv[0] <= 0.6 and 0 <= uv[1] <= 3)
    a, b = l_uv, np.roll(l_uv, -1, axis=0)
    along = np.clip(np.sum((uv - a) * (b - a), axis=1) / np.sum((b - a) ** 2, axis=1), 0, 1)
    clearance = np.min(np.linalg.norm(a + along[:, None] * (b - a) - uv, axis=1))
    assert inside and clearance > 0.3  # the largest circle in the L has a radius of 0.35
    mean_uv = l_uv.mean(axis=0)
    assert mean_uv[0] > 0.6 and mean_uv[1] > 0.6  # the naive centre is outside the L


def test_a_real_ramp_is_kept_but_a_slab_through_clutter_is_not():
    rng = np.random.default_rng(12)
    points, truth = room(rng, noise=0.003)
    slope = np.radians(25.0)  # a ramp leaning on the wall: parallel to no plane, perpendicular to none
    ramp = rectangle(rng, 900, [1.0, 2.6, 0.0], [0.0, 1.0, 0.0], [-0.8 * np.cos(slope), 0.0, 0.8 * np.sin(slope)], 0.003)
    planes = detect_planes(np.vstack([points, ramp]))
    ramp_normal = np.array([np.sin(slope), 0.0, np.cos(slope)])
    assert match(planes, ramp_normal, ramp.mean(axis=0)) is not None
    for normal, _, centre in truth:
        assert match(planes, normal, centre) is not None

    # A slab's own points face elsewhere (an object's foot: table points facing up, side points facing out).
    tilted = np.array([0.0, np.sin(np.radians(50)), np.cos(np.radians(50))])
    families = [np.array([0, 0, 1.0]), np.array([1.0, 0, 0])]
    mixed = np.vstack([np.tile([0, 0, 1.0], (30, 1)), np.tile([0, 1.0, 0], (30, 1))])
    assert _tilted_slab(mixed, tilted, families, families[0])
    assert not _tilted_slab(np.tile(tilted, (60, 1)), tilted, families, families[0])  # a real slope
    assert not _tilted_slab(mixed, np.array([0, 1.0, 0]), families, families[0])  # upright: perpendicular to the floor
    assert not _tilted_slab(mixed, tilted, [families[0], tilted], families[0])  # parallel to a plane found


def test_a_plane_the_cameras_saw_only_edge_on_is_dropped():
    """Points lined up in a plane that contains their own lines of sight are a far surface's depth noise smeared
    along them (walk_960's far floor), not a surface: with the points' directions of sight given, such a plane is
    dropped with a warning, while the floor, wall and table the cameras faced (60-75° off their normals) stay."""
    rng = np.random.default_rng(0)
    pts, truth = room(rng, noise=0.002)
    u, v = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.8, 0.3])  # a ramp-like patch, 20° from level
    patch = rectangle(rng, 400, [2.4, 2.9, 0.15], u, v, 0.002)
    cloud = np.concatenate([pts, patch])
    camera = np.array([2.0, -0.5, 1.5])
    sight = cloud - camera
    sight /= np.linalg.norm(sight, axis=1, keepdims=True)
    along = v / np.linalg.norm(v) + rng.normal(0.0, 0.02, (len(patch), 3))  # the patch's sight lines lie in it
    sight[len(pts):] = along / np.linalg.norm(along, axis=1, keepdims=True)

    blind = detect_planes(cloud)
    tilted = np.cross(u, v) / np.linalg.norm(np.cross(u, v))
    assert any(abs(p.normal @ tilted) > 0.99 for p in blind)  # without directions it is taken for a surface
    seen = detect_planes(cloud, view_dirs=sight)
    assert not any(abs(p.normal @ tilted) > 0.99 for p in seen)
    assert any("edge-on" in w for w in seen.warnings)
    for normal, label, centre in truth:
        assert match(seen, normal, centre) is not None, label
    with pytest.raises(ValueError, match="one direction per point"):
        detect_planes(cloud, view_dirs=sight[:-1])


def test_view_directions_are_the_mean_lines_of_sight():
    from core.camera import Intrinsics
    from core.reconstruction import Reconstruction

    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    poses[1, :3, 3] = [2.0, 0.0, 0.0]
    points = np.array([[1.0, 0.0, 1.0], [0.0, 0.0, 5.0], [3.0, 3.0, 3.0]])
    obs = np.array([[0, 1, 0, 0], [0, 2, 0, 0], [1, 1, 0, 0], [2, 7, 0, 0]], float)  # frame 7 is not registered
    rec = Reconstruction(Intrinsics.phone_default(64, 48), [1, 2], poses, np.zeros(2), np.zeros(2), points,
                         np.zeros((3, 3), np.uint8), np.zeros(3), obs)
    dirs = rec.view_directions()
    assert np.allclose(dirs[0], [0.0, 0.0, 1.0])  # seen from either side: the two sight lines average to +z
    assert np.allclose(dirs[1], [0.0, 0.0, 1.0])
    assert np.isnan(dirs[2]).all()


def _room_with_a_noisy_wall(seed: int) -> np.ndarray:
    """A floor, a table top and a wall whose points scatter heavy-tailed (60 % at 6 mm, 40 % at 5 cm), as a far
    wall's triangulated points do."""
    rng = np.random.default_rng(seed)
    floor = np.column_stack([rng.uniform(-2, 2, 900), rng.uniform(-2, 2, 900), rng.normal(0, 0.005, 900)])
    depth = np.where(rng.random(600) < 0.6, rng.normal(0, 0.006, 600), rng.normal(0, 0.05, 600))
    wall = np.column_stack([rng.uniform(-2, 2, 600), 2.0 + depth, rng.uniform(0.05, 2.5, 600)])
    table = np.column_stack([rng.uniform(-0.5, 0.5, 250), rng.uniform(-0.5, 0.3, 250),
                             0.75 + rng.normal(0, 0.004, 250)])
    return np.concatenate([floor, wall, table])


def test_a_slice_of_a_noisy_walls_scatter_joins_the_wall(monkeypatch):
    """The search over a sparse cloud found the noisy wall, then slices of its scatter a few centimetres in front
    of and behind it as more 'walls' (seed 4). A plane whose shell is crowded by a parallel found plane's own
    points is that plane's noise, and its points join that plane."""
    import core.planes as planes_module

    for seed in range(10):
        points = _room_with_a_noisy_wall(seed)
        planes = detect_planes(points)
        assert sorted(p.label for p in planes) == ["floor", "table", "wall"], seed
        wall = next(p for p in planes if p.label == "wall")
        assert abs(abs(wall.normal[1]) - 1.0) < 1e-3 and abs(abs(wall.offset) - 2.0) < 0.01
    monkeypatch.setattr(planes_module, "_noise_of", lambda *args: None)
    assert len(detect_planes(_room_with_a_noisy_wall(4))) > 3  # the slices come back as planes


def test_a_phone_refined_320px_cloud_keeps_its_table_apart_from_the_noise():
    """A 320 px orbit's phone-refined cloud (tests/data/clouds: points and directions of sight, phone world, y
    up): the floor's scatter 22 cm over it, once a 'plane' of its own merged back into the floor, and a diffuse
    slab under the table top got merged into the table, which then came out as 'other'."""
    from pathlib import Path

    cloud = np.load(Path(__file__).resolve().parents[1] / "data" / "clouds" / "orbit_320_phone_refined.npz")
    planes = detect_planes(cloud["points_xyz"].astype(np.float64), view_dirs=cloud["view_dirs"].astype(np.float64))
    assert sorted(p.label for p in planes) == ["floor", "table", "wall", "wall"]
    table = next(p for p in planes if p.label == "table")
    heights = cloud["points_xyz"][table.inlier_indices].astype(np.float64) @ table.normal + table.offset
    assert np.std(heights) < 0.03
