"""Clustering the points off the planes into objects, each with the plane it rests on."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.fitting_cluster import cluster_boxes, find_clusters


@dataclass
class _Plane:
    normal: np.ndarray
    offset: float
    inlier_indices: np.ndarray
    label: str


def _scene(rng):
    """A floor, a 1 × 0.6 m table top at 0.75 m whose front side is seen (but is no detected plane), a box on
    the table at its front edge, and a small vertical plane (a cabinet side) 1 m to the left of the box."""
    floor = np.column_stack([rng.uniform(-2, 2, (1500, 2)), rng.normal(0, 0.002, 1500)])
    top = np.column_stack([rng.uniform(-0.5, 0.5, 600), rng.uniform(-0.3, 0.3, 600), 0.75 + rng.normal(0, 0.002, 600)])
    side = np.column_stack([rng.uniform(-0.5, 0.5, 200), np.full(200, -0.3) + rng.normal(0, 0.002, 200),
                            rng.uniform(0.6, 0.745, 200)])
    box = np.column_stack([rng.uniform(-0.1, 0.1, 150), rng.uniform(-0.29, -0.15, 150), rng.uniform(0.76, 0.86, 150)])
    cabinet = np.column_stack([np.full(200, -1.2) + rng.normal(0, 0.002, 200), rng.uniform(-0.25, -0.2, 200),
                               rng.uniform(0.0, 0.9, 200)])
    points = np.concatenate([floor, top, side, box, cabinet])
    starts = np.cumsum([0, len(floor), len(top), len(side), len(box)])
    planes = [_Plane(np.array([0, 0, 1.0]), 0.0, np.arange(starts[0], starts[1]), "floor"),
              _Plane(np.array([0, 0, 1.0]), -0.75, np.arange(starts[1], starts[2]), "table"),
              _Plane(np.array([1.0, 0, 0]), 1.2, np.arange(starts[4], len(points)), "wall")]
    return points, planes, np.arange(starts[3], starts[4])


def test_an_object_at_a_table_edge_rests_on_the_table():
    """The box touches the table's seen side (points below the top): split from it, it rests on the table."""
    points, planes, box = _scene(np.random.default_rng(0))
    clusters = find_clusters(points, planes, np.array([0, 0, 1.0]), metric=True, min_points=20)
    on_table = [c for c in clusters if c.support is not None and c.support.label == "table"]
    assert len(on_table) == 1
    got = on_table[0].indices
    assert np.isin(box, got).mean() > 0.9 and np.isin(got, box).mean() > 0.9


def test_cluster_boxes_hold_the_objects_above_their_support():
    """The box on the table gets a box for a second densification, over its points above the table's band (the
    cabinet side, an object-sized face standing on the floor, gets its own)."""
    points, planes, box = _scene(np.random.default_rng(0))
    boxes = cluster_boxes(points, planes, np.array([0, 0, 1.0]), metric=True, min_points=20)
    assert len(boxes) == 2
    lo, hi = [b for b in boxes if b[0][2] > 0.5][0]
    assert 0.752 < lo[2] < 0.77 and 0.84 < hi[2] <= 0.86  # not the table top, up to the box's top
    assert np.all(lo[:2] < [-0.09, -0.28]) and np.all(hi[:2] > [0.09, -0.16])
    assert np.all(lo[:2] > [-0.12, -0.32]) and np.all(hi[:2] < [0.12, -0.13])


def test_a_small_plane_cuts_no_slab_beyond_its_edges():
    """Points at the cabinet side's offset but far outside it (x = −1.2 plane, box is at x ≈ 0) are kept;
    so are objects crossing the plane's infinite extension elsewhere."""
    points, planes, box = _scene(np.random.default_rng(1))
    far = np.column_stack([np.full(60, -1.2), np.linspace(1.0, 1.2, 60), np.full(60, 0.3)])
    points = np.concatenate([points, far])  # a thin object 1.2 m beyond the cabinet side, on its plane
    clusters = find_clusters(points, planes, np.array([0, 0, 1.0]), metric=True, min_points=20)
    kept = np.concatenate([c.indices for c in clusters])
    assert np.isin(np.arange(len(points) - 60, len(points)), kept).mean() > 0.9


def _legs(rng):
    """The table's four legs (points on them link the floor-standing table body to what is on its top)."""
    legs = [np.column_stack([np.full(80, x) + rng.normal(0, 0.01, 80), np.full(80, y) + rng.normal(0, 0.01, 80),
                             rng.uniform(0.02, 0.74, 80)]) for x in (-0.45, 0.45) for y in (-0.25, 0.25)]
    return np.concatenate(legs)


def test_objects_on_a_table_are_split_from_the_table_standing_on_the_floor():
    rng = np.random.default_rng(2)
    points, planes, box = _scene(rng)
    # a post joining the box to the legs: without the split, one floor-standing cluster holds table and box
    post = np.column_stack([np.full(120, -0.1), np.full(120, -0.25), np.linspace(0.02, 0.8, 120)])
    points = np.concatenate([points, _legs(rng), post])
    clusters = find_clusters(points, planes, np.array([0, 0, 1.0]), metric=True, min_points=20)
    on_table = [c for c in clusters if c.support is not None and c.support.label == "table"]
    assert len(on_table) == 1 and np.isin(box, on_table[0].indices).mean() > 0.9
    rest = [c for c in clusters if c.support is not None and c.support.label == "floor"]
    assert rest and not np.isin(box, np.concatenate([c.indices for c in rest])).any()


def test_a_box_top_found_as_a_plane_stays_part_of_the_box():
    """The detector may report a box's flat top as a small horizontal plane: it is an object face, so its
    points stay with the box and nothing is clustered as resting on it."""
    rng = np.random.default_rng(3)
    points, planes, box = _scene(rng)
    lid = np.column_stack([rng.uniform(-0.1, 0.1, 120), rng.uniform(-0.29, -0.15, 120), 0.86 + rng.normal(0, 0.001, 120)])
    start = len(points)
    points = np.concatenate([points, lid])
    planes = planes + [_Plane(np.array([0, 0, 1.0]), -0.86, np.arange(start, len(points)), "table")]
    clusters = find_clusters(points, planes, np.array([0, 0, 1.0]), metric=True, min_points=20)
    got = [c for c in clusters if np.isin(box, c.indices).mean() > 0.9]
    assert len(got) == 1 and got[0].support.label == "table" and got[0].support.offset == -0.75
    assert np.isin(np.arange(start, len(points)), got[0].indices).mean() > 0.9


def test_a_table_top_over_the_floor_is_no_object_face():
    from core.fitting_cluster import prepare_planes

    points, planes, _ = _scene(np.random.default_rng(4))
    all_planes, horizontal = prepare_planes(points, planes, np.array([0, 0, 1.0]), metric=True)
    # the table top is wider than it is high above the floor: a support; the 5 cm × 0.9 m cabinet side
    # standing on the floor is object-sized: a face of the cabinet
    assert [sp.object_face for sp in all_planes] == [False, False, True]
    assert [sp.label for sp in horizontal] == ["floor", "table"]


def test_a_slab_of_table_surface_above_its_plane_is_no_object():
    """A wide patch of the table's own surface a few millimetres above its fitted plane (a plane fitted a little
    tilted leaves one) is not an object; a thin real object (2 cm, like lying scissors) and the box are."""
    rng = np.random.default_rng(3)
    points, planes, box = _scene(rng)
    slab = np.column_stack([rng.uniform(0.0, 0.45, 300), rng.uniform(0.1, 0.25, 300),
                            0.75 + rng.uniform(0.008, 0.016, 300)])
    thin = np.column_stack([rng.uniform(-0.45, -0.25, 120), rng.uniform(0.0, 0.08, 120),
                            0.75 + rng.uniform(0.016, 0.022, 120)])
    start = len(points)
    points = np.concatenate([points, slab, thin])
    slab_idx, thin_idx = np.arange(start, start + len(slab)), np.arange(start + len(slab), len(points))
    clusters = find_clusters(points, planes, np.array([0, 0, 1.0]), metric=True, min_points=20)
    table = next(c.support for c in clusters if c.support is not None and c.support.label == "table")
    assert 0.005 < table.tolerance < 0.008  # three sigmas of the table's 2 mm noise, remeasured: the slab is above it
    held = [np.isin(idx, np.concatenate([c.indices for c in clusters])).mean() for idx in (slab_idx, thin_idx, box)]
    assert held[0] == 0.0 and held[1] > 0.9 and held[2] > 0.9
