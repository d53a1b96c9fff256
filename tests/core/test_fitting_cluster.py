"""Clustering the points off the planes into objects, each with the plane it rests on."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.fitting_cluster import find_clusters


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


def test_a_small_plane_cuts_no_slab_beyond_its_edges():
    """Points at the cabinet side's offset but far outside it (x = −1.2 plane, box is at x ≈ 0) are kept;
    so are objects crossing the plane's infinite extension elsewhere."""
    points, planes, box = _scene(np.random.default_rng(1))
    far = np.column_stack([np.full(60, -1.2), np.linspace(1.0, 1.2, 60), np.full(60, 0.3)])
    points = np.concatenate([points, far])  # a thin object 1.2 m beyond the cabinet side, on its plane
    clusters = find_clusters(points, planes, np.array([0, 0, 1.0]), metric=True, min_points=20)
    kept = np.concatenate([c.indices for c in clusters])
    assert np.isin(np.arange(len(points) - 60, len(points)), kept).mean() > 0.9
