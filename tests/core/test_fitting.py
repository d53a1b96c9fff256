"""Gallery fitting on synthetic sparse clouds with known poses: identity, pose, scale, symmetry, rejection."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import trimesh

from core.camera import Intrinsics
from core.errors import Cancelled
from core.fitting import (NEIGHBOUR_REST_DEG, FitOptions, _fewer_blocked_z, _neighbour_rests, fit_gallery,
                          refit_object, scene_scale_m_per_unit)
from core.fitting_cluster import cluster_radius, find_clusters, object_points
from core.fitting_search import _distinct_starts, plane_from_object, surface_coverage, surface_noise_sigma
from core.fitting_verify import free_space_violations
from core.gallery import Gallery
from core.gallery_symmetry import rotation_error_deg


@dataclass
class _Plane:  # the fields fitting reads from core.planes.Plane
    normal: np.ndarray
    offset: float
    inlier_indices: np.ndarray
    polygon: np.ndarray
    label: str = "floor"


@pytest.fixture(scope="module")
def gallery(ycb_dir, tmp_path_factory) -> Gallery:
    g = Gallery.create(tmp_path_factory.mktemp("fit") / "g")
    for name, sym in (("YcbTomatoSoupCan", "rotational:Z"), ("YcbPowerDrill", "none"), ("YcbGelatinBox", "none"),
                      ("YcbBanana", "none")):
        g.add(ycb_dir / name / "model.obj", name=name, symmetry=sym, proxy="hull")
    return g


def _pose(model, stable: int, yaw_deg: float, xy) -> np.ndarray:
    rz = trimesh.transformations.rotation_matrix(np.radians(yaw_deg), [0, 0, 1])
    rz[:2, 3] = xy
    return rz @ model.stable_transforms[stable]


def _object_points(rng, surface_pts, world_from_object, n, sigma, outlier_fraction):
    pts = trimesh.transform_points(surface_pts, world_from_object)
    pts = pts[pts[:, 2] > 0.004]  # the underside is not seen
    surf = pts[rng.choice(len(pts), n, replace=False)] + rng.normal(0, sigma, (n, 3))
    lo, hi = pts.min(axis=0) - 0.01, pts.max(axis=0) + 0.01
    lo[2] = 0.0
    n_out = int(n * outlier_fraction / (1 - outlier_fraction))
    return np.concatenate([surf, rng.uniform(lo, hi, (n_out, 3))])


def _scene(objects, rng, units_per_m=1.0, floor_points=800, sigma=0.002):
    """objects: list of (surface points in object frame, world_from_object, n surface points)."""
    floor = np.column_stack([rng.uniform(-0.6, 0.6, (floor_points, 2)), rng.normal(0, 0.001, floor_points)])
    clouds = [_object_points(rng, p, tf, n, sigma, 0.35) for p, tf, n in objects]
    points = np.concatenate([floor] + clouds) * units_per_m
    plane = _Plane(np.array([0.0, 0.0, 1.0]), 0.0, np.arange(floor_points), np.zeros((0, 3)))
    return points, [plane]


def _errors(model, est, truth, units_per_m=1.0, symmetry="none"):
    s = np.cbrt(np.linalg.det(est[:3, :3]))
    rot = rotation_error_deg(est[:3, :3] / s, truth[:3, :3], symmetry)
    c_est = trimesh.transform_points(model.center[None], est)[0] / units_per_m
    c_true = trimesh.transform_points(model.center[None], truth)[0]
    return rot, float(np.linalg.norm(c_est - c_true))


def _assert_pose(model, fit, truth, units_per_m=1.0, rot_deg=3.0, trans_m=0.005):
    """Pose within tolerance, up to the entry's symmetry; a 90°/180° turn only if the fit said it is ambiguous."""
    rot, trans = _errors(model, fit.world_from_object, truth, units_per_m, model.entry.detected_symmetry)
    if rot > rot_deg:
        assert any("yaw ambiguous" in w for w in fit.warnings), (rot, fit.warnings)
        centre = trimesh.transform_points(model.center[None], truth)[0]
        turns = [trimesh.transformations.rotation_matrix(np.radians(a), [0, 0, 1], centre) @ truth for a in (90, 180, 270)]
        rot, trans = min(_errors(model, fit.world_from_object, t, units_per_m, model.entry.detected_symmetry)
                         for t in turns)
    assert rot < rot_deg and trans < trans_m


def test_known_scale_fits_exact_poses_with_noise_and_outliers(gallery):
    rng = np.random.default_rng(1)
    drill, box = gallery.load_model("ycbpowerdrill"), gallery.load_model("ycbgelatinbox")
    t_drill, t_box = _pose(drill, 0, 37.0, (0.25, 0.1)), _pose(box, 0, -64.0, (-0.2, -0.15))
    points, planes = _scene([(drill.points, t_drill, 200), (box.points, t_box, 120)], rng)
    fits = fit_gallery(points, planes, gallery, scale_known=True)
    by_id = {f.gallery_id: f for f in fits}
    assert set(by_id) == {"ycbpowerdrill", "ycbgelatinbox"}
    for model, truth in ((drill, t_drill), (box, t_box)):
        f = by_id[model.entry.id]
        _assert_pose(model, f, truth)
        assert f.inlier_ratio > 0.5 and f.residual_m < 0.004 and f.scale_m_per_unit is None
        assert f.support_plane == "floor" and not f.moving
        # The points reported are on the fitted object, not on the floor or the other object.
        on = trimesh.transform_points(points[f.point_indices], np.linalg.inv(f.world_from_object))
        assert np.median(model.tree.query(on)[0]) < 0.004
    report = by_id["ycbpowerdrill"].to_report()
    assert set(report) >= {"gallery_id", "world_from_object", "score", "inlier_ratio", "residual_m", "points", "bbox"}
    assert np.array(report["world_from_object"]).shape == (4, 4) and report["bbox"] is None


def test_refinement_starts_skip_quarter_turns_of_a_better_start():
    """The winner's quarter turns are refitted anyway: a start a quarter or half turn (± a yaw step) from a better
    one on the same rest and scale is skipped; another rest, another scale or an eighth turn is not."""
    step = np.radians(15.0)
    yaw = np.radians([105.0, 285.0, 195.0, 120.0, 150.0, 105.0, 105.0, 80.0])
    k = np.array([1, 1, 1, 1, 1, 0, 1, 1])
    scale = np.array([1.1, 1.1, 1.1, 1.1, 1.1, 1.1, 1.3, 1.1])
    order = np.arange(8)
    assert _distinct_starts(order, k, yaw, scale, 4, step).tolist() == [0, 4, 5, 6]
    assert _distinct_starts(order, k, yaw, scale, 8, step).tolist() == [0, 4, 5, 6, 7]
    assert _distinct_starts(order[::-1], k, yaw, scale, 2, step).tolist() == [7, 6]


def test_an_object_split_into_two_clusters_is_fitted_whole(gallery):
    """A sparsely seen object falls apart into neighbouring clusters that fit nothing on their own: their union
    is fitted, and reported as one object."""
    rng = np.random.default_rng(4)
    drill = gallery.load_model("ycbpowerdrill")
    t_drill = _pose(drill, 0, 20.0, (0.1, 0.0))
    points, planes = _scene([(drill.points, t_drill, 160)], rng)
    cand = object_points(points, planes, np.array([0.0, 0.0, 1.0]), True)[0]
    link = cluster_radius(points[cand], metric=True)
    # Cut a slab a little wider than the linking distance across the drill's longest side.
    axis = t_drill[:3, :3] @ np.eye(3)[np.argmax(drill.extents)]
    centre = trimesh.transform_points(drill.center[None], t_drill)[0]
    along = (points - centre) @ axis
    keep = (np.abs(along) > 0.6 * link) | (np.arange(len(points)) < 800)  # floor points stay
    points = points[keep]
    parts = find_clusters(points, planes, np.array([0.0, 0.0, 1.0]), True, 20)
    assert len(parts) == 2  # the cut really splits it
    fits = fit_gallery(points, planes, gallery, scale_known=True)
    assert [f.gallery_id for f in fits] == ["ycbpowerdrill"]
    _assert_pose(drill, fits[0], t_drill)
    assert len(fits[0].point_indices) > 0.8 * 160 * 0.9


def test_two_objects_chained_by_stray_points_are_split_and_fitted(gallery):
    """Stray points between two nearby objects chain them into one cluster that no entry fits; the cluster parts
    at a shorter linking distance, and each part is fitted by itself."""
    rng = np.random.default_rng(5)
    can, box = gallery.load_model("ycbtomatosoupcan"), gallery.load_model("ycbgelatinbox")
    t_can, t_box = _pose(can, 0, 0.0, (0.0, 0.0)), _pose(box, 0, 30.0, (0.0, 0.0))
    # the box beside the can: 7 cm between their footprints, 5 cm between their stray points
    box_lo = trimesh.transform_points(box.points, t_box).min(axis=0)
    can_hi = trimesh.transform_points(can.points, t_can).max(axis=0)
    t_box[0, 3] += can_hi[0] - box_lo[0] + 0.07
    points, planes = _scene([(can.points, t_can, 150), (box.points, t_box, 150)], rng)
    cand = object_points(points, planes, np.array([0.0, 0.0, 1.0]), True)[0]
    link = cluster_radius(points[cand], metric=True)
    # a chain of strays across the gap, each just within the linking distance of the next
    start = np.array([can_hi[0] - 0.004, 0.0, 0.03])
    end = np.array([can_hi[0] + 0.074, 0.0, 0.03])
    steps = int(np.ceil(np.linalg.norm(end - start) / (0.9 * link)))
    bridge = start + np.linspace(0.0, 1.0, steps + 1)[:, None] * (end - start)
    points = np.concatenate([points, bridge])
    chained = find_clusters(points, planes, np.array([0.0, 0.0, 1.0]), True, 20)
    assert len(chained) == 1  # one cluster holds both objects
    fits = fit_gallery(points, planes, gallery, scale_known=True)
    by_id = {f.gallery_id: f for f in fits}
    assert set(by_id) == {"ycbtomatosoupcan", "ycbgelatinbox"}
    _assert_pose(can, by_id["ycbtomatosoupcan"], t_can, rot_deg=360.0)  # the can's yaw is arbitrary
    _assert_pose(box, by_id["ycbgelatinbox"], t_box)


def test_unknown_scale_recovers_the_scene_scale(gallery):
    rng = np.random.default_rng(2)
    drill, banana = gallery.load_model("ycbpowerdrill"), gallery.load_model("ycbbanana")
    t_drill, t_banana = _pose(drill, 1, 120.0, (0.2, -0.2)), _pose(banana, 0, 10.0, (-0.25, 0.1))
    units = 3.7  # the SfM cloud is 3.7 units per metre
    points, planes = _scene([(drill.points, t_drill, 200), (banana.points, t_banana, 150)], rng, units)
    fits = fit_gallery(points, planes, gallery, scale_known=False)
    by_id = {f.gallery_id: f for f in fits}
    assert set(by_id) == {"ycbpowerdrill", "ycbbanana"}
    for model, truth in ((drill, t_drill), (banana, t_banana)):
        f = by_id[model.entry.id]
        assert f.scale_m_per_unit == pytest.approx(1 / units, rel=0.05)  # a flat banana pins its scale less
        _assert_pose(model, f, truth, units, trans_m=0.006)
    scene = scene_scale_m_per_unit(fits)
    assert scene == pytest.approx(1 / units, rel=0.02)
    for f in fits:  # every object at the scene's one scale, so the rescale makes each its real size
        assert np.cbrt(np.linalg.det(f.world_from_object[:3, :3])) * scene == pytest.approx(1.0, rel=1e-9)


def test_a_look_alike_of_another_size_is_not_fitted_outside_the_scale_range(gallery):
    """A box shaped like the gelatin box but 2.4x its size, in a scene in metres: a free scale fits the gelatin
    box to it (and would rescale the scene by 2.4); with the oriented scene's plausible range it stays unknown."""
    rng = np.random.default_rng(4)
    gel = gallery.load_model("ycbgelatinbox")
    big = _pose(gel, 0, 30.0, (0.05, 0.05))
    big[:3] *= 2.4  # about the floor's origin: it still rests on the floor
    points, planes = _scene([(gel.points, big, 300)], rng)
    options = FitOptions(entries=["ycbgelatinbox"])
    free = fit_gallery(points, planes, gallery, scale_known=False, options=options)
    assert [f.gallery_id for f in free] == ["ycbgelatinbox"]
    assert free[0].scale_m_per_unit == pytest.approx(1 / 2.4, rel=0.03)  # the look-alike sets the scene 2.4x off
    options.scale_range = (1 / 1.6, 1.6)
    bounded = fit_gallery(points, planes, gallery, scale_known=False, options=options)
    assert [f.gallery_id for f in bounded] == [None]


def test_a_lone_object_cannot_settle_its_own_scale_ambiguity(ycb_dir, tmp_path):
    """A gallery holding the gelatin box twice, at 1x and 1.5x: with the scale unknown, a lone box fits either
    equally (at 1 and at 1/1.5 units per metre), and at the scale each implies, that entry wins. Nothing but the box
    votes for either, so it stays unknown and ambiguous; a drill beside it that fixes the scene's scale settles it."""
    g = Gallery.create(tmp_path / "g")
    g.add(ycb_dir / "YcbGelatinBox" / "model.obj", name="gel", proxy="hull")
    size = g.get("gel").size_m
    g.add(ycb_dir / "YcbGelatinBox" / "model.obj", name="gel_big", size_m=1.5 * size, proxy="hull")
    g.add(ycb_dir / "YcbPowerDrill" / "model.obj", name="drill", proxy="hull")
    rng = np.random.default_rng(7)
    gel, drill = g.load_model("gel"), g.load_model("drill")
    t_gel = _pose(gel, 0, 25.0, (-0.15, 0.05))
    alone, planes = _scene([(gel.points, t_gel, 200)], rng)
    options = FitOptions(scale_range=(0.5, 2.0))  # as the pipeline fits an oriented scene in metres
    (obj,) = fit_gallery(alone, planes, g, scale_known=False, options=options)
    assert obj.gallery_id is None and "ambiguous" in obj.warnings[0]
    t_drill = _pose(drill, 0, -40.0, (0.2, -0.1))
    points, planes = _scene([(gel.points, t_gel, 200), (drill.points, t_drill, 200)], rng)
    by_id = {f.gallery_id: f for f in fit_gallery(points, planes, g, scale_known=False, options=options)}
    assert set(by_id) == {"gel", "drill"}
    _assert_pose(gel, by_id["gel"], t_gel, trans_m=0.006)
    assert scene_scale_m_per_unit(list(by_id.values())) == pytest.approx(1.0, rel=0.03)


def test_free_scale_fits_in_a_range_measure_residuals_at_its_nominal_scale(gallery):
    """With a scale range (an oriented scene, in metres up to its guess) every free-scale fit's residuals are read
    at the range's centre: a look-alike grown to a larger scale must not see the same noise as smaller distances."""
    rng = np.random.default_rng(5)
    can = gallery.load_model("ycbtomatosoupcan")
    points, planes = _scene([(can.points, _pose(can, 0, 0.0, (0.05, 0.0)), 150)], rng, units_per_m=1.2)
    options = FitOptions(entries=["ycbtomatosoupcan"], scale_range=(1.2 / 1.5, 1.2 * 1.5))
    fit = fit_gallery(points, planes, gallery, scale_known=False, options=options)[0]
    assert fit.gallery_id == "ycbtomatosoupcan" and fit.scale_m_per_unit == pytest.approx(1 / 1.2, rel=0.05)
    cluster = [c for c in find_clusters(points, planes, np.array([0.0, 0.0, 1.0]), False, 20) if c.support][0]
    from core.fitting import _ClusterFitter
    view, found = _ClusterFitter(points, gallery, ["ycbtomatosoupcan"], options, None, None).candidates(
        cluster, None, lambda: False)
    assert np.allclose(found[0].fit.dist_m, found[0].fit.dist_units / 1.2)


def test_symmetric_can_reports_undetermined_yaw(gallery):
    rng = np.random.default_rng(3)
    can = gallery.load_model("ycbtomatosoupcan")
    upright = int(np.argmax([abs((tf[:3, :3].T @ [0, 0, 1])[2]) for tf in can.stable_transforms]))
    truth = _pose(can, upright, 71.0, (0.1, 0.1))
    points, planes = _scene([(can.points, truth, 120)], rng)
    (fit,) = fit_gallery(points, planes, gallery, scale_known=True)
    assert fit.gallery_id == "ycbtomatosoupcan"
    rot, trans = _errors(can, fit.world_from_object, truth, symmetry="rotational:Z,n-fold:X:2")
    assert rot < 3.0 and trans < 0.004
    assert any("yaw not determined" in w for w in fit.warnings)


@pytest.mark.parametrize("radius_m, length_m, n_stray", [(0.034, 0.163, 35), (0.032, 0.2, 150)])
def test_a_capsule_is_not_taken_for_a_can_lying_on_its_side(gallery, radius_m, length_m, n_stray):
    """A capsule about as wide as the soup can and longer by its rounded ends, densely sampled as the densified
    cloud samples the real one (σ = 3 mm): the can fits its middle well, but the ends stand outside the can in
    dense groups, which stray points do not make. With a capsule a little thinner than the can and many stray
    points (as in tracked clouds: orbit_960d's capsule), the capsule's side lies inside the can and strays are as
    dense inside as outside, so only the sheet of points far outside the can gives it away."""
    rng = np.random.default_rng(6)
    capsule = trimesh.creation.capsule(height=length_m - 2 * radius_m, radius=radius_m)  # along z
    capsule.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    capsule.apply_translation([0.05, 0.02, radius_m])
    surface = trimesh.sample.sample_surface(capsule, 20000, seed=1)[0]
    surface = surface[surface[:, 2] > 0.004]
    seen = surface[rng.choice(len(surface), 400, replace=False)] + rng.normal(0.0, 0.003, (400, 3))
    stray = rng.uniform(capsule.bounds[0] - 0.02, capsule.bounds[1] + 0.02, (n_stray, 3))
    stray[:, 2] = np.abs(stray[:, 2])
    floor, planes = _scene([], rng)
    points = np.concatenate([floor, seen, stray])
    lenient = FitOptions(entries=["ycbtomatosoupcan"], max_outside_ratio=1.0)
    assert [f.gallery_id for f in fit_gallery(points, planes, gallery, scale_known=True, options=lenient)] == \
        ["ycbtomatosoupcan"]  # every other test passes it
    (obj,) = fit_gallery(points, planes, gallery, scale_known=True, options=FitOptions(entries=["ycbtomatosoupcan"]))
    assert obj.gallery_id is None and "stand outside it in groups" in obj.warnings[0]


def test_distractor_is_kept_as_unknown_object(gallery):
    rng = np.random.default_rng(4)
    cone = trimesh.creation.cone(0.06, 0.12, sections=48)
    pts, _ = trimesh.sample.sample_surface(cone, 20000, seed=1)
    tf = np.eye(4)
    tf[:2, 3] = (-0.1, 0.2)
    points, planes = _scene([(pts, tf, 200)], rng)
    (obj,) = fit_gallery(points, planes, gallery, scale_known=True)
    assert obj.gallery_id is None and obj.warnings
    lo, hi = obj.bbox_world
    np.testing.assert_allclose(lo[:2], [-0.16, 0.14], atol=0.015)
    np.testing.assert_allclose(hi, [-0.04, 0.26, 0.12], atol=0.015)
    assert obj.to_report()["bbox"]["max"] == pytest.approx(list(hi))


def test_free_space_violation_rejects_a_fit(gallery):
    """A box-shaped cluster that the cameras saw straight through (e.g. a reflection) is not a gallery box."""
    rng = np.random.default_rng(5)
    box = gallery.load_model("ycbgelatinbox")
    truth = _pose(box, 0, 20.0, (0.0, 0.0))
    points, planes = _scene([(box.points, truth, 150)], rng)
    # A wall of points behind the box at y = 0.3 that a camera at y = -0.5 saw through the box.
    wall = np.column_stack([rng.uniform(-0.03, 0.03, 60), np.full(60, 0.3), rng.uniform(0.01, 0.06, 60)])
    points = np.concatenate([points, wall])
    first_wall = len(points) - len(wall)
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # OpenCV camera looking along +y
    world_from_cam[:3, 3] = (0.0, -0.5, 0.04)
    cameras = [(world_from_cam, Intrinsics.phone_default(1920, 1080))]
    observations = np.array([[first_wall + i, 1, 0.0, 0.0] for i in range(len(wall))], dtype=float)
    accepted = fit_gallery(points, planes, gallery, scale_known=True)
    assert [f.gallery_id for f in accepted if f.gallery_id] == ["ycbgelatinbox"]
    checked = fit_gallery(points, planes, gallery, cameras=cameras, observations=observations, scale_known=True)
    box_obj = min(checked, key=lambda f: np.linalg.norm(f.world_from_object[:2, 3]))
    assert box_obj.gallery_id is None and "free-space" in box_obj.warnings[0]


def test_cancel_and_restricted_entries(gallery):
    rng = np.random.default_rng(6)
    drill = gallery.load_model("ycbpowerdrill")
    points, planes = _scene([(drill.points, _pose(drill, 0, 0.0, (0.0, 0.0)), 150)], rng)
    with pytest.raises(Cancelled):
        fit_gallery(points, planes, gallery, should_cancel=lambda: True)
    (only,) = fit_gallery(points, planes, gallery, options=FitOptions(entries=["ycbgelatinbox", "ycbbanana"]))
    assert only.gallery_id is None  # the drill is not among the allowed entries
    (floating,) = fit_gallery(points + [0, 0, 0.3], planes, gallery)
    assert floating.gallery_id is None and "no detected plane" in floating.warnings[0]


def test_dense_noisy_cloud_fits_with_noise_scaled_tolerance(gallery):
    """Dense matching at ~1 px leaves σ ≈ 6 mm: the surface tests widen τ to the measured spread and still accept."""
    rng = np.random.default_rng(7)
    drill, box = gallery.load_model("ycbpowerdrill"), gallery.load_model("ycbgelatinbox")
    t_drill, t_box = _pose(drill, 0, 37.0, (0.25, 0.1)), _pose(box, 0, -64.0, (-0.2, -0.15))
    points, planes = _scene([(drill.points, t_drill, 600), (box.points, t_box, 400)], rng, sigma=0.006)
    by_id = {f.gallery_id: f for f in fit_gallery(points, planes, gallery, scale_known=True)}
    assert set(by_id) == {"ycbpowerdrill", "ycbgelatinbox"}
    for model, truth in ((drill, t_drill), (box, t_box)):
        _assert_pose(model, by_id[model.entry.id], truth, rot_deg=5.0, trans_m=0.008)


def _camera_looking_along_y(y: float, z: float):
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # OpenCV camera looking along +y
    world_from_cam[:3, 3] = (0.0, y, z)
    return world_from_cam, Intrinsics.phone_default(1920, 1080)


def test_coverage_counts_only_the_surface_the_cameras_saw(gallery):
    """Points on the half of a box a camera saw cover all the surface it saw, and only part of the whole surface."""
    box = gallery.load_model("ycbgelatinbox")
    rest = box.stable_transforms[0]
    p_from_o = plane_from_object(rest, 0.0, np.zeros(2), 1.0)
    q = box.points @ p_from_o[:3, :3].T + p_from_o[:3, 3]
    near_half = box.points[q[:, 1] < np.median(q[:, 1])]  # the half towards the camera at y = −0.5
    low = 0.5 * float(q[:, 2].max())  # camera below the top: the top and the far sides face away or graze
    cam = _camera_looking_along_y(-0.5, low)
    cams_plane = [(np.linalg.inv(cam[0]), cam[1])]
    seen_only = surface_coverage(box, rest, near_half, p_from_o, cams_plane)
    everything = surface_coverage(box, rest, near_half)
    assert seen_only > 0.95 and everything < 0.65


def test_free_space_ignores_points_on_or_in_the_object(gallery):
    """Noisy points of the object itself (not in its cluster) are no evidence of free space; points behind it are."""
    rng = np.random.default_rng(8)
    box = gallery.load_model("ycbgelatinbox")
    world_from_object = _pose(box, 0, 0.0, (0.0, 0.0))
    centre = trimesh.transform_points(box.center[None], world_from_object)[0]
    cameras = [_camera_looking_along_y(-0.5, centre[2])]
    inside = centre + rng.uniform(-0.005, 0.005, (40, 3))
    behind = np.column_stack([rng.uniform(-0.01, 0.01, 40), np.full(40, 0.3), np.full(40, centre[2])])
    points = np.concatenate([inside, behind])
    observations = np.array([[i, 1, 0.0, 0.0] for i in range(len(points))], dtype=float)
    passing, blocked = free_space_violations(box, world_from_object, points, np.array([], dtype=int), cameras,
                                             observations, 0.012)
    assert passing == 40 and blocked == 40


def _candidate(entry, scale, rank, dist_units=None):
    from core.fitting import _Candidate
    from core.fitting_search import PlaneFit
    d = np.zeros(10) if dist_units is None else np.asarray(dist_units, float)
    fit = PlaneFit(0, 0.0, np.zeros(2), scale, score=rank, inlier_ratio=1.0, residual_m=0.0, coverage=1.0,
                   concentration=10.0, above_ratio=0.0, outside_ratio=0.0, dist_m=d / scale, dist_units=d,
                   plane_from_object=np.eye(4), noise_tau_m=0.006)
    return _Candidate(entry, fit)


def test_consensus_offers_every_well_supported_scale_best_first():
    from core.fitting import _consensus_scales
    opts = FitOptions()
    # three clusters agree on 2.0 units/m; four weaker look-alikes agree on 3.0 (more votes, similar support)
    per_cluster = [[_candidate("a", 2.0, 0.5), _candidate("x", 3.0, 0.4)],
                   [_candidate("b", 2.02, 0.5), _candidate("y", 3.03, 0.38)],
                   [_candidate("c", 1.98, 0.45), _candidate("z", 2.97, 0.35)],
                   [_candidate("w", 3.01, 0.45), _candidate("v", 5.0, 0.3)]]
    scales = _consensus_scales(per_cluster, opts)
    assert len(scales) == 2
    assert scales[0] == pytest.approx(3.0, rel=0.02) and scales[1] == pytest.approx(2.0, rel=0.02)
    # a lone weak vote far from both is not a candidate
    assert all(abs(np.log(s / 5.0)) > 0.1 for s in scales)
    assert _consensus_scales([[]], opts) == []


@dataclass
class _Decided:  # the field the scale consensus reads from a FittedObject
    gallery_id: str | None


def test_a_lone_scale_vote_counts_once_another_object_fits_at_that_size():
    """Cluster 0's best free-scale match (a look-alike at 1.6) was refuted; its runner-up votes for 1.13, and
    no other cluster does. At 1.13 it keeps its first answer, unless another cluster fits there by itself:
    then it decides among its own candidates of that size (and only those)."""
    from core.fitting import _fits_at_scale, _votes
    first = {0: ("view0", [_candidate("soup", 1.6, 0.6), _candidate("chef", 1.13, 0.5)], _Decided(None)),
             1: ("view1", [_candidate("brick", 1.22, 0.5)], _Decided(None))}
    votes = _votes([found for _, found, _ in first.values()], FitOptions())
    decided = []

    def decide(i, view, found):
        decided.append((i, view, [c.entry_id for c in found]))
        return _Decided(found[0].entry_id)

    def run_at(brick_fits):
        def run(skip):
            assert skip == {0}  # the lone voter is not fitted again at the size its runner-up implies
            return {1: ("view1", [], _Decided("brick" if brick_fits else None))}
        return run

    alone = _fits_at_scale(first, 1.13, votes, run_at(False), decide)
    assert alone[0] is first[0] and not decided
    backed = _fits_at_scale(first, 1.13, votes, run_at(True), decide)
    assert decided == [(0, "view0", ["chef"])]
    assert backed[0][2].gallery_id == "chef" and backed[1][2].gallery_id == "brick"


def test_fits_at_different_scales_are_ranked_by_residuals_in_scene_units():
    from core.fitting import _rank_at
    tau = 0.006
    # the same 3 mm-per-unit residuals look like 1.5 mm at a doubled scale: only a common scale is fair
    small = _candidate("a", 1.0, 0.0, dist_units=np.full(10, 0.003)).fit
    large = _candidate("b", 2.0, 0.0, dist_units=np.full(10, 0.006)).fit
    assert _rank_at(small, 1.0, tau) > _rank_at(large, 1.0, tau)
    assert _rank_at(large, 1.0, tau) == pytest.approx(0.0)


def _world_from_cam_looking_at(eye, target=(0.0, 0.0, 0.05)) -> np.ndarray:
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([x, np.cross(z, x), z])  # OpenCV axes: x right, y down, z forward
    m[:3, 3] = eye
    return m


def test_an_object_covered_by_moving_tracks_is_marked_moving(gallery):
    rng = np.random.default_rng(12)
    drill, box = gallery.load_model("ycbpowerdrill"), gallery.load_model("ycbgelatinbox")
    t_drill, t_box = _pose(drill, 0, 37.0, (0.25, 0.1)), _pose(box, 0, -64.0, (-0.2, -0.15))
    points, planes = _scene([(drill.points, t_drill, 200), (box.points, t_box, 120)], rng)
    intr = Intrinsics.phone_default(1920, 1080)
    cameras = [(_world_from_cam_looking_at(np.array([1.2 * np.cos(a), 1.2 * np.sin(a), 0.6])), intr)
               for a in np.linspace(0, 2 * np.pi, 10, endpoint=False)]
    drill_centre = trimesh.transform_points(drill.center[None], t_drill)[0]
    rows = []
    for f in range(3, 9):  # eight tracks on the drill that move by themselves in frames 3–8
        cam_from_world = np.linalg.inv(cameras[f - 1][0])
        c = cam_from_world[:3, :3] @ drill_centre + cam_from_world[:3, 3]
        u, v = intr.fx * c[0] / c[2] + intr.cx, intr.fy * c[1] / c[2] + intr.cy
        rows += [[k, f, u + rng.uniform(-10, 10), v + rng.uniform(-10, 10)] for k in range(8)]
    moving = np.array(rows)
    fits = fit_gallery(points, planes, gallery, cameras=cameras, scale_known=True, moving_observations=moving)
    by_id = {f.gallery_id: f for f in fits}
    assert by_id["ycbpowerdrill"].moving and any("moved by themselves" in w for w in by_id["ycbpowerdrill"].warnings)
    assert not by_id["ycbgelatinbox"].moving
    assert by_id["ycbpowerdrill"].to_report()["moving"] is True
    # two frames are not enough to call it moving
    few = moving[moving[:, 1] < 5]
    fits = fit_gallery(points, planes, gallery, cameras=cameras, scale_known=True, moving_observations=few)
    assert not any(f.moving for f in fits)


def test_blocked_sight_lines_compare_as_a_z_statistic():
    assert _fewer_blocked_z((320, 0), (429, 27)) > 4.0  # the demo bottle's two turns: the cameras decide
    assert _fewer_blocked_z((415, 18), (284, 23)) < 3.0  # orbit_960's: too close to call
    assert _fewer_blocked_z((429, 27), (320, 0)) < 0.0
    assert _fewer_blocked_z((0, 0), (100, 10)) == 0.0 and _fewer_blocked_z((50, 0), (60, 0)) == 0.0


def test_camera_views_refute_a_turn_the_surface_cannot(ycb_dir, tmp_path):
    """Points on the near half of a mustard bottle fit it turned by 180° as well; sight lines to a wall
    behind it that pass where the turned bottle would stand, but the true one does not, refute the turn."""
    g = Gallery.create(tmp_path / "g")
    g.add(ycb_dir / "YcbMustardBottle" / "model.obj", name="YcbMustardBottle", symmetry="none", proxy="hull")
    bottle = g.load_model("ycbmustardbottle")
    upright = int(np.argmax([abs((tf[:3, :3].T @ [0, 0, 1])[2]) for tf in bottle.stable_transforms]))
    rng = np.random.default_rng(12)
    truth = _pose(bottle, upright, 120.0, (0.0, 0.0))
    centre = trimesh.transform_points(bottle.center[None], truth)[0]
    eyes = [np.array([x, -0.5, 0.25]) for x in np.linspace(-0.3, 0.3, 7)]
    cameras = [(_world_from_cam_looking_at(e, centre), Intrinsics.phone_default(1920, 1080)) for e in eyes]
    near_half = bottle.points[trimesh.transform_points(bottle.points, truth)[:, 1] < centre[1]]
    points, planes = _scene([(near_half, truth, 150)], rng)
    wall = np.column_stack([rng.uniform(-0.25, 0.25, 4000), np.full(4000, 0.3), rng.uniform(0.0, 0.3, 4000)])
    object_from_world = np.linalg.inv(truth)
    steps = np.linspace(0.02, 0.98, 300)
    observations = []
    for frame, eye in enumerate(eyes, start=1):
        along = (eye + steps[None, :, None] * (wall - eye)[:, None, :]).reshape(-1, 3)
        local = along @ object_from_world[:3, :3].T + object_from_world[:3, 3]
        hidden = bottle.solid.contains(local).reshape(len(wall), -1).any(axis=1)
        observations += [[len(points) + i, frame, 0.0, 0.0] for i in np.flatnonzero(~hidden)]
    points = np.concatenate([points, wall])
    for obs, turn_tied in ((None, True), (np.array(observations, float), False)):
        (fit,) = [f for f in fit_gallery(points, planes, g, cameras=cameras, observations=obs, scale_known=True)
                  if f.gallery_id]
        assert _errors(bottle, fit.world_from_object, truth)[0] < 3.0
        assert any("180°" in w and "yaw ambiguous" in w for w in fit.warnings) == turn_tied


def test_either_of_two_nearby_rests_of_a_domed_base_is_fitted_untilted(ycb_dir, tmp_path):
    """The mustard bottle's slightly domed bottom holds it on two faces about 6° apart. The fit cannot tilt off
    a rest, so both must be rests of their own."""
    g = Gallery.create(tmp_path / "g")
    g.add(ycb_dir / "YcbMustardBottle" / "model.obj", name="YcbMustardBottle", symmetry="none", proxy="hull")
    bottle = g.load_model("ycbmustardbottle")
    ups = np.array([tf[:3, :3].T @ [0, 0, 1] for tf in bottle.stable_transforms])
    base = [k for k in range(len(ups)) if any(0.97 < ups[k] @ ups[j] < 0.999 for j in range(len(ups)) if j != k)]
    assert len(base) == 2
    for k, yaw in zip(base, (40.0, -110.0)):
        truth = _pose(bottle, k, yaw, (0.05, -0.02))
        points, planes = _scene([(bottle.points, truth, 250)], np.random.default_rng(k))
        (fit,) = [f for f in fit_gallery(points, planes, g, scale_known=True) if f.gallery_id]
        _assert_pose(bottle, fit, truth, rot_deg=1.5)


@pytest.mark.parametrize("runner_up_concentration, expected", [(0.5, "ycbgelatinbox"), (0.9, None)])
def test_a_tie_in_rank_goes_to_the_entry_whose_points_pile_up_sharper(gallery, runner_up_concentration, expected):
    """Two entries that explain as many points and cover as much surface (ranks within the ambiguity margin) are
    told apart by how sharply the points gather on each surface: a runner-up at half the best's concentration
    loses (the best is fitted), one at nine tenths of it leaves the cluster ambiguous (unknown)."""
    from dataclasses import replace

    from core.fitting import _Candidate, _ClusterFitter

    rng = np.random.default_rng(3)
    box = gallery.load_model("ycbgelatinbox")
    points, planes = _scene([(box.points, _pose(box, 0, 30.0, (0.0, 0.0)), 200)], rng)
    options = FitOptions(entries=["ycbgelatinbox", "ycbtomatosoupcan"])
    cluster = [c for c in find_clusters(points, planes, np.array([0.0, 0.0, 1.0]), True, 20) if c.support][0]
    fitter = _ClusterFitter(points, gallery, options.entries, options, None, None)
    view, found = fitter.candidates(cluster, 1.0, lambda: False)
    best = next(c for c in found if c.entry_id == "ycbgelatinbox")
    # the can as the box's twin in every score but the concentration, and a hair less of the rank
    twin = replace(best.fit, score=best.fit.score - 0.01,
                   concentration=runner_up_concentration * best.fit.concentration)
    tied = [best, _Candidate("ycbtomatosoupcan", twin)]
    assert tied[0].rank - tied[1].rank < options.ambiguity_margin
    decided = fitter.decide(cluster, view, tied, False)
    assert decided.gallery_id == expected
    if expected is None:
        assert "ambiguous" in decided.warnings[0]
    else:  # the report says the decision was close, and what settled it
        assert any("about equally well" in w and "2.0x as sharply" in w for w in decided.warnings), decided.warnings


def test_refit_object_fits_one_entry_to_one_objects_points(gallery):
    """The artist's "this is that entry" (and Set Scale's refit): the named entry fitted to the object's own points
    with the planes' inliers, its point indices into the whole cloud; an entry that cannot explain them gives None."""
    rng = np.random.default_rng(7)
    drill, box = gallery.load_model("ycbpowerdrill"), gallery.load_model("ycbgelatinbox")
    t_drill, t_box = _pose(drill, 0, 20.0, (0.25, 0.1)), _pose(box, 0, -30.0, (-0.2, -0.15))
    points, planes = _scene([(drill.points, t_drill, 200), (box.points, t_box, 120)], rng)
    n_floor = len(planes[0].inlier_indices)
    drill_rows = np.arange(n_floor, n_floor + 200)  # its surface points (its stray points come after them)
    fit = refit_object(points, planes, gallery, drill_rows, "ycbpowerdrill")
    assert fit.gallery_id == "ycbpowerdrill" and fit.support_plane == "floor"
    _assert_pose(drill, fit, t_drill)
    assert set(fit.point_indices.tolist()) <= set(drill_rows.tolist()) and len(fit.point_indices) > 150
    assert refit_object(points, planes, gallery, drill_rows, "ycbtomatosoupcan") is None


def test_surface_noise_is_measured_apart_from_stray_points():
    """The EM spread of the points on a surface ignores strays spread evenly over the window (the median-based
    tolerance reads them as noise)."""
    rng = np.random.default_rng(0)
    for sigma in (0.0025, 0.006):
        on_surface = np.abs(rng.normal(0.0, sigma, 600))
        strays = rng.uniform(0.0, 0.024, 400)
        got = surface_noise_sigma(np.r_[on_surface, strays], 0.024)
        assert abs(got / sigma - 1.0) < 0.15, (sigma, got)
    assert np.isnan(surface_noise_sigma(np.full(5, 0.001), 0.024))


def test_near_twin_rests_are_those_a_few_degrees_apart(ycb_dir, tmp_path):
    """The rests chosen between again at the cloud's noise are the fitted one (first) and those whose up
    direction lies within NEIGHBOUR_REST_DEG of it, never a rest on another face."""
    g = Gallery.create(tmp_path / "g")
    g.add(ycb_dir / "YcbMustardBottle" / "model.obj", name="YcbMustardBottle", proxy="hull")
    model = g.load_model("ycbmustardbottle")
    up = model.stable_transforms[:, 2, :3] / np.linalg.norm(model.stable_transforms[:, 2, :3], axis=1)[:, None]
    for k in range(len(up)):
        twins = _neighbour_rests(model, k)
        assert twins[0] == k
        angles = np.degrees(np.arccos(np.clip(up[twins] @ up[k], -1, 1)))
        assert np.all(angles <= NEIGHBOUR_REST_DEG + 1e-6)
        others = [j for j in range(len(up)) if j not in twins]
        assert np.all(np.degrees(np.arccos(np.clip(up[others] @ up[k], -1, 1))) > NEIGHBOUR_REST_DEG)
    assert any(len(_neighbour_rests(model, k)) > 1 for k in range(len(up)))  # the lying bottle's two rests
