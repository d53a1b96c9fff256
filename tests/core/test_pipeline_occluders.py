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
