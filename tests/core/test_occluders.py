"""Closed occluders on known geometry: plane slabs (concave too), unknown objects from noisy points, gallery poses."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from core.occluders import (OccluderMesh, gallery_occluder, plane_basis, plane_occluder, triangulate_polygon,
                            under_outline, unknown_object_occluder)

UP = np.array([0.0, 0.0, 1.0])


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number (solid angles): 1 inside a closed outward mesh, 0 outside; needs no ray casting."""
    out = np.empty(len(points))
    tri = vertices[faces]
    for start in range(0, len(points), 64):
        rel = tri[None] - points[start:start + 64, None, None, :]  # (P, F, 3, 3)
        a, b, c = rel[..., 0, :], rel[..., 1, :], rel[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        denom = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
                 + np.einsum("pfi,pfi->pf", c, a) * lb)
        out[start:start + 64] = np.sum(2.0 * np.arctan2(det, denom), axis=1) / (4.0 * np.pi)
    return out


def inside(occ: OccluderMesh, points: np.ndarray) -> np.ndarray:
    return winding_number(occ.vertices, occ.faces, np.atleast_2d(points)) > 0.5


def assert_closed(occ: OccluderMesh) -> trimesh.Trimesh:
    mesh = trimesh.Trimesh(occ.vertices, occ.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert occ.is_closed() and occ.to_report()["closed"]
    return mesh


# ------------------------------------------------------------------ planes

L_SHAPE = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float)


def polygon_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def test_triangulation_covers_concave_polygons_exactly():
    rng = np.random.default_rng(3)
    for _ in range(20):  # random star-shaped (hence simple, often very concave) outlines
        angles = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(5, 40)))
        xy = np.stack([np.cos(angles), np.sin(angles)], 1) * rng.uniform(0.2, 1.0, (len(angles), 1))
        tris = triangulate_polygon(xy)
        assert len(tris) == len(xy) - 2
        t = xy[tris]
        signed = 0.5 * ((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                        - (t[:, 1, 1] - t[:, 0, 1]) * (t[:, 2, 0] - t[:, 0, 0]))
        assert np.all(signed > -1e-12)  # every triangle counter-clockwise: no overlaps
        assert np.isclose(signed.sum(), polygon_area(xy), rtol=1e-9)


@pytest.mark.parametrize("normal", [[0, 0, 1], [0.0, -1.0, 0.0], [0.3, -0.2, 1.0]])
def test_concave_plane_slab_is_closed_and_covers_the_outline(normal):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    basis = plane_basis(normal)
    origin = np.array([0.5, -0.2, 0.75])
    # Clockwise, with a redundant collinear point on one edge: both must be handled.
    xy = np.insert(L_SHAPE, 1, [1.0, 0.0], axis=0)[::-1]
    polygon = origin + xy @ basis
    occ = plane_occluder(polygon, normal, thickness_m=0.03, name="wall")
    mesh = assert_closed(occ)
    assert np.isclose(mesh.volume, 3.0 * 0.03, rtol=1e-9)
    depth = (occ.vertices - origin) @ normal  # front face on the plane, back face 3 cm behind it
    assert np.all(np.isclose(depth, 0.0, atol=1e-12) | np.isclose(depth, -0.03, atol=1e-12))
    probe = lambda uv, depth: origin + np.asarray(uv, float) @ basis - depth * normal  # noqa: E731
    assert inside(occ, [probe([0.5, 1.5], 0.015), probe([1.5, 0.5], 0.015), probe([0.02, 0.02], 0.001)]).all()
    assert not inside(occ, [probe([1.5, 1.5], 0.015), probe([0.5, 0.5], -0.005), probe([0.5, 0.5], 0.035)]).any()
    assert occ.to_report() | {"name": "wall", "kind": "plane", "faces": len(occ.faces)} == occ.to_report()


def test_degenerate_outline_is_refused():
    with pytest.raises(ValueError, match="no area"):
        plane_occluder(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), UP)


# ------------------------------------------------------------------ unknown objects

BOX_SIZE = np.array([0.2, 0.15, 0.1])
BOX_CENTRE_XY = np.array([0.3, -0.1])


def noisy_box_points(seed: int = 0, outlier_fraction: float = 0.2, count: int = 2500, noise_m: float = 0.002):
    """Surface samples of a box standing on z = 0 (none on its hidden bottom), noise, and uniform strays."""
    rng = np.random.default_rng(seed)
    box = trimesh.creation.box(BOX_SIZE)
    box.apply_translation([*BOX_CENTRE_XY, BOX_SIZE[2] / 2])
    points, _ = trimesh.sample.sample_surface(box, count, seed=seed)
    points = points[points[:, 2] > 1e-6]
    points = points + rng.normal(0.0, noise_m, points.shape)
    stray_count = int(round(outlier_fraction * len(points) / (1.0 - outlier_fraction)))
    strays = rng.uniform([0.0, -0.4, 0.0], [0.6, 0.2, 0.4], (stray_count, 3))
    return np.concatenate([points, strays])


def footprint_iou(occ: OccluderMesh, height: float) -> float:
    """IoU of the occluder's cross-section at `height` with the true box footprint, on a 6 mm grid."""
    g = np.arange(0.17, 0.43, 0.006) + 0.003
    h = np.arange(-0.21, 0.01, 0.006) + 0.003
    gx, gy = np.meshgrid(g, h)
    probes = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)], 1)
    est = inside(occ, probes)
    true = np.all(np.abs(probes[:, :2] - BOX_CENTRE_XY) < BOX_SIZE[:2] / 2, axis=1)
    return float((est & true).sum() / (est | true).sum())


@pytest.mark.parametrize("noise_m", [0.002, 0.005])
def test_unknown_object_on_a_plane_from_noisy_points_with_outliers(noise_m):
    points = noisy_box_points(noise_m=noise_m)
    occ = unknown_object_occluder(points, (UP, 0.0), UP, name="box")
    mesh = assert_closed(occ)
    assert occ.kind == "unknown" and occ.source["method"] == "height_field"
    assert occ.source["cluster_points"] == len(points)
    assert np.isclose(occ.source["noise_m"], noise_m, rtol=0.25)
    # Measured: IoU 0.98 / 0.95 and volume -2 % / -2 % at 2 / 5 mm noise (without noise compensation the
    # footprint grew by two sigma on every side: IoU 0.90 / 0.80).
    assert footprint_iou(occ, 0.05) >= 0.9
    assert np.isclose(mesh.volume, np.prod(BOX_SIZE), rtol=0.1)
    assert abs(mesh.bounds[1, 2] - BOX_SIZE[2]) < 2.0 * noise_m  # no spikes from strays
    assert abs(mesh.bounds[0, 2]) < 1e-9  # closed down onto the support plane, not below it


def test_unknown_object_on_a_tilted_support_plane():
    rot = trimesh.transformations.rotation_matrix(0.4, [1, 2, 0])
    up = rot[:3, :3] @ UP
    points = trimesh.transform_points(noisy_box_points(seed=1), rot) + 0.1 * up
    occ = unknown_object_occluder(points, (-up, 0.1), up)  # normal given pointing down: flipped to up
    mesh = assert_closed(occ)
    assert np.isclose(mesh.volume, np.prod(BOX_SIZE), rtol=0.15)
    assert np.all(occ.vertices @ up - 0.1 > -1e-9)


def test_unknown_object_without_support_plane_is_its_convex_hull():
    occ = unknown_object_occluder(noisy_box_points(seed=2), None, UP)
    mesh = assert_closed(occ)
    assert occ.source["method"] == "convex_hull"
    # The hull reaches the outermost noisy points (about 3 sigma out on every side), so it is a little larger.
    assert np.prod(BOX_SIZE) < mesh.volume < 1.3 * np.prod(BOX_SIZE)
    assert inside(occ, [[*BOX_CENTRE_XY, 0.05]]).all() and not inside(occ, [[*BOX_CENTRE_XY, 0.12]]).any()


def test_dilation_grows_sides_and_top_by_the_given_amount():
    points = noisy_box_points(seed=4)
    plain = unknown_object_occluder(points, (UP, 0.0), UP)
    grown = unknown_object_occluder(points, (UP, 0.0), UP, dilation_m=0.01)
    assert_closed(grown)
    assert grown.to_report()["dilation_mm"] == pytest.approx(10.0)
    lo0, hi0 = plain.to_trimesh().bounds
    lo1, hi1 = grown.to_trimesh().bounds
    np.testing.assert_allclose(lo1[:2], lo0[:2] - 0.01, atol=0.001)
    np.testing.assert_allclose(hi1, hi0 + 0.01, atol=0.001)
    assert abs(lo1[2]) < 1e-9  # the bottom stays on the plane

    hull = unknown_object_occluder(points, None, UP)
    grown_hull = unknown_object_occluder(points, None, UP, dilation_m=0.005)
    assert_closed(grown_hull)
    expected = hull.to_trimesh().bounds + [[-0.005] * 3, [0.005] * 3]
    np.testing.assert_allclose(grown_hull.to_trimesh().bounds, expected, atol=0.002)


def test_too_few_or_flat_points_give_none_with_a_reason():
    reasons: list[str] = []
    assert unknown_object_occluder(np.random.default_rng(0).normal(size=(5, 3)), None, UP, name="speck",
                                   reasons=reasons) is None
    assert reasons and "speck" in reasons[0] and "5 points" in reasons[0]
    flat = np.random.default_rng(1).uniform(-0.1, 0.1, (300, 3)) * [1, 1, 0]
    reasons.clear()
    assert unknown_object_occluder(flat, None, UP, reasons=reasons) is None
    assert "enclose no volume" in reasons[0]
    reasons.clear()
    assert unknown_object_occluder(flat, (UP, 0.0), UP, reasons=reasons) is None  # all of it lies on the plane
    assert "above the support plane" in reasons[0]


# ------------------------------------------------------------------ gallery objects

def test_gallery_occluder_posed_and_dilated():
    box = trimesh.creation.box([0.2, 0.1, 0.05])
    world_from_object = trimesh.transformations.rotation_matrix(0.6, [0.2, 1, 0.3])
    world_from_object[:3, 3] = [1.0, 2.0, 0.3]
    occ = gallery_occluder(box.vertices, box.faces, world_from_object, name="cracker", gallery_id="ycb-cracker")
    mesh = assert_closed(occ)
    assert occ.source == {"gallery_id": "ycb-cracker"} and occ.kind == "gallery"
    np.testing.assert_allclose(mesh.center_mass, [1.0, 2.0, 0.3], atol=1e-12)
    grown = gallery_occluder(box.vertices, box.faces, world_from_object, dilation_m=0.005)
    assert np.isclose(grown.to_trimesh().volume, 0.21 * 0.11 * 0.06, rtol=1e-6)  # every face moved out 5 mm

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    grown = gallery_occluder(sphere.vertices, sphere.faces, np.eye(4), dilation_m=0.003)
    np.testing.assert_allclose(np.linalg.norm(grown.vertices, axis=1), 0.103, atol=2e-4)

    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    assert_closed(gallery_occluder(box.vertices, box.faces, mirror))  # winding follows a mirroring pose


def test_broken_gallery_mesh_falls_back_to_its_hull():
    box = trimesh.creation.box([0.2, 0.1, 0.05])
    occ = gallery_occluder(box.vertices, box.faces[:-2], np.eye(4))  # a missing face: not closed
    mesh = assert_closed(occ)
    assert occ.source["fallback"] == "convex_hull"
    assert np.isclose(mesh.volume, 0.2 * 0.1 * 0.05)


def silhouette_from_front(occ: OccluderMesh, res_m: float = 0.001) -> tuple[np.ndarray, float, float]:
    """Orthographic silhouette of an occluder seen along +y: a mask over (z, x) and its x, z origin."""
    x0, z0 = occ.vertices[:, 0].min(), occ.vertices[:, 2].min()
    uv = np.stack([(occ.vertices[:, 0] - x0) / res_m, (occ.vertices[:, 2] - z0) / res_m], axis=1)
    shape = (int(np.ceil(uv[:, 1].max())) + 2, int(np.ceil(uv[:, 0].max())) + 2)
    mask = np.zeros(shape, np.uint8)
    for tri in np.round(uv[occ.faces] * 16).astype(np.int32):  # one by one: fillPoly is even-odd over a list
        cv2.fillConvexPoly(mask, tri, 1, shift=4)
    return mask.astype(bool), x0, z0


def test_unknown_object_seen_from_one_side_covers_its_silhouette():
    """A can whose points lie on the arc a narrow orbit sees (±60° about the view direction, no top): its
    footprint is a band a few millimetres wide. Eroded for noise like a filled footprint, the band fell
    apart into slivers covering 0.23 of the seen silhouette; kept whole it covers 0.92."""
    rng = np.random.default_rng(3)
    radius, height = 0.05, 0.12
    angle = rng.uniform(-np.pi / 3, np.pi / 3, 300)
    points = np.stack([radius * np.sin(angle), -radius * np.cos(angle), rng.uniform(0.0, height, 300)], axis=1)
    points += rng.normal(0.0, 0.002, points.shape)
    occ = unknown_object_occluder(points, (UP, 0.0), UP, name="can")
    assert_closed(occ)
    mask, x0, z0 = silhouette_from_front(occ)
    zz, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]] * 0.001 + np.array([z0, x0])[:, None, None]
    seen = (np.abs(xx) <= radius * np.sin(np.pi / 3)) & (zz >= 0.0) & (zz <= height)
    can = (np.abs(xx) <= radius) & (zz <= height + 0.005)
    assert (mask & seen).sum() / seen.sum() >= 0.8
    assert (mask & ~can).sum() / mask.sum() <= 0.05


def test_points_under_a_plane_outline_are_found():
    square = np.array([[0, 0, 0.75], [1, 0, 0.75], [1, 1, 0.75], [0, 1, 0.75]], float)
    points = np.array([[0.5, 0.5, 0.74],    # inside the slab
                       [0.5, 0.5, 0.70],    # deeper than the slab
                       [1.01, 0.5, 0.73],   # at its edge, within the margin
                       [1.10, 0.5, 0.74],   # beside it
                       [0.5, 0.5, 0.80]])   # above it
    assert under_outline(points, square, UP, depth_m=0.03, margin_m=0.015).tolist() == [True, False, True, False, False]


def test_columns_the_cameras_saw_through_are_cut_below_the_sight_lines():
    """Sight lines at mid-height through the box's right quarter (the cameras saw the wall behind through
    it) cut that part down to below them; lines passing over the top change nothing."""
    points = noisy_box_points(outlier_fraction=0.0)
    x = np.linspace(0.36, 0.39, 40)
    through = tuple(np.stack([x, np.full(40, y), np.full(40, 0.05)], 1) for y in (-1.0, 1.0))
    over = (through[0] + [0, 0, 0.15], through[1] + [0, 0, 0.15])
    plain = unknown_object_occluder(points, (UP, 0.0), UP)
    cut = unknown_object_occluder(points, (UP, 0.0), UP, sight_lines=through)
    untouched = unknown_object_occluder(points, (UP, 0.0), UP, sight_lines=over)
    assert_closed(cut)
    assert cut.source["lowered_cells"] > 0 and untouched.source["lowered_cells"] == 0
    assert np.allclose(untouched.vertices, plain.vertices)
    # on a sight line in the cut quarter; under it; the rest of the box at the lines' height
    probes = np.array([[0.375, -0.1, 0.05], [0.375, -0.1, 0.02], [0.25, -0.1, 0.05]])
    assert inside(plain, probes).tolist() == [True, True, True]
    assert inside(cut, probes).tolist() == [False, True, True]


def test_a_can_known_from_its_rim_and_a_few_edges_gets_a_solid_occluder():
    """A sparse cloud sees a can's top rim and a few vertical texture edges, nothing of its middle: the
    footprint's arcs are filled to their hull, so the occluder is a solid can, not a ring that leaks."""
    rng = np.random.default_rng(3)
    radius, height, centre = 0.05, 0.12, np.array([0.3, -0.1])
    a = rng.uniform(0, 2 * np.pi, 80)
    rim = np.column_stack([centre + radius * np.column_stack([np.cos(a), np.sin(a)]), np.full(80, height)])
    edges = [np.column_stack([np.tile(centre + radius * np.array([np.cos(b), np.sin(b)]), (15, 1)),
                              np.linspace(0.01, height, 15)]) for b in np.linspace(0, 2 * np.pi, 7)[:-1]]
    points = np.concatenate([rim, *edges]) + rng.normal(0.0, 0.001, (80 + 6 * 15, 3))
    occ = unknown_object_occluder(points, (UP, 0.0), UP, name="can")
    mesh = assert_closed(occ)
    true_volume = np.pi * radius ** 2 * height
    assert 0.75 * true_volume < mesh.volume < 1.15 * true_volume  # a ring of its arcs alone holds under a third
    assert inside(occ, np.array([[*centre, 0.5 * height]]))[0]
