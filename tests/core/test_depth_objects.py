"""Objects found in depth maps: a box on a floor (ray-cast depth with range noise) and a floor with nothing on it."""
from __future__ import annotations

import numpy as np
import pytest

from core.depth_objects import boxes_mostly_inside, fusion_crops, object_boxes
from core.planes import Plane
from tests.core.test_depth_fusion import BOX_HI, BOX_LO, INTR, _look_at, _ray_cast

FLOOR = Plane(np.array([0.0, 0.0, 1.0]), 0.0, np.arange(50),
              np.array([[-1.5, -1.5, 0.0], [1.5, -1.5, 0.0], [1.5, 1.5, 0.0], [-1.5, 1.5, 0.0]]), 9.0, "floor")
WALL = Plane(np.array([-1.0, 0.0, 0.0]), 1.2, np.arange(50),
             np.array([[1.2, -1.5, 0.0], [1.2, 1.5, 0.0], [1.2, 1.5, 1.0], [1.2, -1.5, 1.0]]), 3.0, "wall")


def _poses():
    return [_look_at(np.array([0.7 * np.cos(a), 0.7 * np.sin(a), 0.5]), np.array([0.0, 0.0, 0.05]))
            for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]


def _floor_and_wall_only(pose) -> np.ndarray:
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1) @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(rays[..., 2] < 0, -o[2] / rays[..., 2], np.inf)
        t_wall = np.where(rays[..., 0] > 0, (1.2 - o[0]) / rays[..., 0], np.inf)
    t = np.minimum(t_floor, t_wall)
    return np.where(np.isfinite(t), t, np.nan).astype(np.float32)


def _noisy(depth, rng, sigma_m=None):
    """Range noise as a phone LiDAR's: 3 mm + 0.3 % of the range (or sigma_m)."""
    sigma = 0.003 + 0.003 * np.nan_to_num(depth) if sigma_m is None else sigma_m
    return (depth + rng.normal(size=depth.shape) * sigma).astype(np.float32)


@pytest.mark.parametrize("units_per_m", [1.0, 2.5])
def test_the_box_on_the_floor_is_found_and_boxed(units_per_m):
    rng = np.random.default_rng(4)
    poses = _poses()
    depths = [_noisy(_ray_cast(p), rng) for p in poses]
    cameras = [np.array(p) for p in poses]
    for c in cameras:
        c[:3, 3] *= units_per_m
    floor = Plane(FLOOR.normal, 0.0, FLOOR.inlier_indices, FLOOR.polygon * units_per_m, FLOOR.area_m2, "floor")
    boxes = object_boxes([floor], depths, None, INTR, cameras, 1.0 / units_per_m)
    assert len(boxes) == 1
    label, lo, hi = boxes[0]
    assert label == "floor"
    # the box's measured faces, to a cell (1 cm); its bottom centimetre is the floor's
    assert np.allclose(lo / units_per_m, BOX_LO + [0.0, 0.0, 0.01], atol=0.015)
    assert np.allclose(hi / units_per_m, BOX_HI, atol=0.015)


def test_range_noise_on_an_empty_floor_and_a_wall_finds_nothing():
    rng = np.random.default_rng(5)
    poses = _poses()
    depths = [_noisy(_floor_and_wall_only(p), rng, sigma_m=0.012) for p in poses]
    # the noise of a floor 3 m away (12 mm) puts points 1-4 cm above it in a few frames at every spot, never
    # in most of the frames that see the spot
    assert object_boxes([FLOOR, WALL], depths, None, INTR, poses, 1.0) == []


def test_a_cluster_spanning_strays_is_fused_in_the_depth_boxes_inside_it():
    """A sparse cluster's box often spans its neighbours and stray points: the occluder is fused in the tight
    box of each object the depth measured inside it, each such box used once, else in the cluster's own box."""
    rng = np.random.default_rng(6)
    poses = _poses()
    found = object_boxes([FLOOR], [_noisy(_ray_cast(p), rng) for p in poses], None, INTR, poses, 1.0)
    cluster = (np.array([-0.6, -0.6, 0.0]), np.array([0.6, 0.6, 0.3]))  # the box and half a metre of strays
    used: set[int] = set()
    crops = fusion_crops(cluster, FLOOR, found, used, {"floor": FLOOR})
    assert used == {0} and len(crops) == 1 and crops[0][0] is FLOOR
    assert np.allclose(crops[0][1][0], found[0][1]) and np.allclose(crops[0][1][1], found[0][2])
    # another cluster over the same object does not fuse it twice: nothing is left for it to fuse
    assert fusion_crops(cluster, FLOOR, found, used, {"floor": FLOOR}) == []
    # a cluster where the depth found nothing keeps its own box
    elsewhere = (np.array([2.0, 2.0, 0.0]), np.array([2.2, 2.2, 0.1]))
    assert fusion_crops(elsewhere, None, found, set(), {"floor": FLOOR}) == [(None, elsewhere)]


def test_depth_boxes_where_a_fit_stands_are_that_object():
    """The depth box of the fitted object (a few mm larger than its occluder: depth noise) is that object's; a
    box it shares with a touching neighbour, or a box elsewhere, is not."""
    fit_box = (np.array([0.0, 0.0, 0.0]), np.array([0.10, 0.08, 0.05]))
    found = [("table", np.array([-0.004, -0.003, 0.0]), np.array([0.104, 0.083, 0.054])),
             ("table", np.array([0.05, 0.0, 0.0]), np.array([0.30, 0.08, 0.12])),  # it and a neighbour
             ("table", np.array([0.5, 0.5, 0.0]), np.array([0.6, 0.6, 0.1]))]
    assert boxes_mostly_inside(found, fit_box) == [0]
    assert boxes_mostly_inside([], fit_box) == []
