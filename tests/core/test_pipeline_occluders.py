"""The occluder stage on a synthetic scene: which unknown objects get an occluder of their own, and the reasons
the stage reports for those that do not."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.camera import Intrinsics
from core.fitting import FittedObject
from core.footage import open_footage
from core.pipeline import CoreResult, ProcessOptions, run_occluders
from core.planes import Plane
from core.reconstruction import Reconstruction

DATA = Path(__file__).resolve().parents[1] / "data"
TABLE_Z = 0.7


def _square(half: float, z: float) -> np.ndarray:
    return np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])


def _unknown(indices: np.ndarray, support: str | None) -> FittedObject:
    return FittedObject(None, np.eye(4), 0.0, 0.0, None, indices, support_plane=support)


def _scene():
    """A floor, a 1 m table, a box on the table, the table's edge seen as a cluster of its own (resting on no
    plane, just under the table top's outline), and a lone blob in mid-air beside the table."""
    rng = np.random.default_rng(0)
    box = rng.uniform([-0.05, -0.05, TABLE_Z], [0.05, 0.05, TABLE_Z + 0.1], (200, 3))
    edge = np.column_stack([rng.uniform(-0.4, 0.4, 35), np.full(35, 0.49),
                            rng.uniform(TABLE_Z - 0.03, TABLE_Z - 0.005, 35)])
    blob = rng.normal([1.2, 0.0, 0.4], 0.03, (40, 3))
    points = np.vstack([box, edge, blob])
    intr = Intrinsics(100.0, 100.0, 47.5, 31.5, 96, 64)
    pose = np.eye(4)
    pose[:3, 3] = [0.0, -3.0, 1.5]
    rec = Reconstruction(intr, np.array([1]), pose[None], np.zeros(1), np.zeros(1, int), points,
                         np.zeros((len(points), 3), np.uint8), np.zeros(len(points)), np.zeros((0, 4)))
    up = np.array([0.0, 0.0, 1.0])
    planes = [Plane(up, 0.0, np.arange(0), _square(3.0, 0.0), 36.0, "floor"),
              Plane(up, -TABLE_Z, np.arange(0), _square(0.5, TABLE_Z), 1.0, "table")]
    objects = [_unknown(np.arange(200), "table"), _unknown(np.arange(200, 235), None),
               _unknown(np.arange(235, 275), None)]
    return CoreResult(open_footage(DATA / "h264.mp4"), intr, "solved", (1, 1), reconstruction=rec, planes=planes,
                      objects=objects)


def test_table_edge_cluster_is_left_to_the_table_holdout_and_says_so():
    result = _scene()
    run_occluders(result, ProcessOptions())
    names = [o.name for o in result.occluders]
    assert "Unknown 0" in names  # the box on the table
    assert "Unknown 2" in names  # the blob: a hull, resting on nothing
    assert "Unknown 1" not in names  # the table's edge: its holdout slab hides it already
    reason = result.stages["occluders"].reason
    assert "Unknown 1: 35 of its 35 points lie under the table" in reason
    assert "only 0 points" not in reason


def _box_with_stray_column(dense_lines: bool) -> CoreResult:
    """A box on the table and, in its cluster, a stray column of points 4 cm beside it (a densifier's mismatches).
    The densified table points just behind that column were matched in two frames from the -y side: their
    lines of sight pass through the column, low over the table, and nowhere near the box."""
    rng = np.random.default_rng(1)
    box = rng.uniform([-0.05, -0.05, TABLE_Z], [0.05, 0.05, TABLE_Z + 0.1], (300, 3))
    face = rng.integers(0, 5, 300)  # on its top and four sides
    box[face == 0, 2] = TABLE_Z + 0.1
    for k, (axis, value) in enumerate([(0, -0.05), (0, 0.05), (1, -0.05), (1, 0.05)], start=1):
        box[face == k, axis] = value
    stray = rng.uniform([0.09, -0.01, TABLE_Z + 0.05], [0.11, 0.01, TABLE_Z + 0.07], (30, 3))
    table = np.column_stack([rng.uniform(0.055, 0.115, 60), rng.uniform(0.02, 0.06, 60), np.full(60, TABLE_Z)])
    points = np.vstack([box, stray, table])
    intr = Intrinsics(100.0, 100.0, 47.5, 31.5, 96, 64)
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    poses[0, :3, 3], poses[1, :3, 3] = [0.08, -0.6, 0.8], [0.12, -0.6, 0.8]
    rec = Reconstruction(intr, np.array([1, 2]), poses, np.zeros(2), np.zeros(2, int), points,
                         np.zeros((len(points), 3), np.uint8), np.zeros(len(points)), np.zeros((0, 4)))
    up = np.array([0.0, 0.0, 1.0])
    planes = [Plane(up, -TABLE_Z, np.arange(0), _square(0.5, TABLE_Z), 1.0, "table")]
    views = np.vstack([np.tile([1, -1], (30, 1)), np.tile([1, 2], (60, 1))])  # the stray and the table points
    return CoreResult(open_footage(DATA / "h264.mp4"), intr, "solved", (1, 2), reconstruction=rec, planes=planes,
                      objects=[_unknown(np.arange(330), "table")], dense_view_frames=views if dense_lines else None)


def test_lines_of_sight_to_densified_points_cut_a_stray_column_beside_an_object():
    occluders = {}
    for dense_lines in (False, True):
        result = _box_with_stray_column(dense_lines)
        run_occluders(result, ProcessOptions())
        occluders[dense_lines] = next(o for o in result.occluders if o.name == "Unknown 0")
    assert occluders[False].vertices[:, 0].max() > 0.1  # without those lines the column stands beside the box
    carved = occluders[True]
    assert carved.is_closed()
    lo, hi = carved.vertices.min(axis=0), carved.vertices.max(axis=0)
    assert hi[0] < 0.06  # the column is gone, and the gap to it
    assert np.allclose(lo, occluders[False].vertices.min(axis=0))  # the box is untouched
    assert np.allclose(lo[:2], -0.05, atol=0.006) and abs(hi[1] - 0.05) < 0.006 and abs(hi[2] - (TABLE_Z + 0.1)) < 0.006
    assert carved.source["carved_cells"] > 0
