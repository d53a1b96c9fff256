"""Floor and table planes re-fitted to depth maps: a box on a floor, ray-cast depth with noise, known cameras."""
from __future__ import annotations

import numpy as np
import pytest

from core.depth_planes import refit_supports
from core.planes import Plane
from tests.core.test_depth_fusion import INTR, _look_at, _ray_cast  # a 20 x 16 x 12 cm box on the floor z = 0


@pytest.fixture(scope="module")
def views():
    poses = [_look_at(np.array([0.7 * np.cos(a), 0.7 * np.sin(a), 0.5]), np.array([0.0, 0.0, 0.05]))
             for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
    rng = np.random.default_rng(2)
    depths = [_ray_cast(p) * (1.0 + rng.normal(scale=0.003, size=(INTR.height, INTR.width))).astype(np.float32)
              for p in poses]
    return np.array(poses), depths


def _plane(label, normal, point, half=0.6):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [0.0, 1.0, 0.0] if abs(normal[1]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    polygon = np.array([point + half * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return Plane(normal, float(-normal @ point), np.arange(50), polygon, (2 * half) ** 2, label)


def _height_at_origin(plane):
    return -plane.offset / plane.normal[2]


@pytest.mark.parametrize("units_per_m", [1.0, 2.5])
def test_a_sparse_floor_5_mm_high_and_tilted_half_a_degree_is_put_on_the_measured_floor(views, units_per_m):
    poses, depths = views
    tilted = [np.sin(np.radians(0.5)), 0.0, np.cos(np.radians(0.5))]
    floor = _plane("floor", tilted, np.array([0.0, 0.0, 0.005]) * units_per_m, 0.6 * units_per_m)
    wall = _plane("wall", [1.0, 0.0, 0.0], np.array([-1.0, 0.0, 0.5]) * units_per_m)
    cameras = poses.copy()
    cameras[:, :3, 3] *= units_per_m
    planes, refits = refit_supports([floor, wall], depths, None, INTR, list(cameras), 1.0 / units_per_m)
    new = planes[0]
    # the box's lowest 3 cm stand inside the search band: the robust fit weighs them off (least squares
    # over the same points: 0.21 mm high)
    assert np.degrees(np.arccos(new.normal[2])) < 0.02
    assert abs(_height_at_origin(new)) / units_per_m < 0.0001
    assert planes[1] is wall  # walls keep their sparse fit
    assert [r.label for r in refits] == ["floor"]
    assert refits[0].shift_m == pytest.approx(-0.005, abs=0.0005) and refits[0].tilt_deg == pytest.approx(0.5, abs=0.05)
    assert np.abs(new.polygon @ new.normal + new.offset).max() < 1e-9 * units_per_m  # its outline lies on it


def test_planes_the_depth_does_not_measure_are_kept(views):
    poses, depths = views
    off = _plane("floor", [0.0, 0.0, 1.0], np.array([0.0, 0.0, 0.2]))  # over the box: nothing within the band
    elsewhere = _plane("table", [0.0, 0.0, 1.0], np.array([5.0, 5.0, 0.0]), 0.3)  # no view sees its outline
    planes, refits = refit_supports([off, elsewhere], depths, None, INTR, list(poses), 1.0)
    assert planes[0] is off and planes[1] is elsewhere and refits == []
    planes, refits = refit_supports([off], depths, None, INTR, [None] * len(poses), 1.0)  # no camera at all
    assert planes[0] is off and refits == []
