"""Completing an object's unseen back by central symmetry: the centre from the views' width midpoints, the
completed layers, and fusions of a box and of an L-shaped (asymmetric) pair from a part-way orbit."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from bench.sidecars import occupancy, voxel_iou
from core.depth_fusion import TsdfVolume, fuse_volume
from core.depth_symmetry import completed_sections, symmetry_centre
from tests.core.test_depth_fusion import BOX_HI, BOX_LO, INTR, _look_at
from tests.core.test_depth_occluders import _ray_cast_boxes


def _lines_through(point, angles_deg):
    """Each view's across-direction (unit, horizontal) and the point's coordinate along it."""
    a = np.radians(angles_deg)
    across = np.stack([-np.sin(a), np.cos(a)], axis=1)  # up × (cos a, sin a)
    return across, across @ np.asarray(point, float)


def test_centre_from_exact_midlines_is_the_point():
    across, mids = _lines_through([0.3, -0.2], np.linspace(-20, 20, 9))
    assert symmetry_centre(across, mids, away_xy=[1.0, 0.0]) == pytest.approx([0.3, -0.2], abs=1e-9)


def test_centre_moves_away_from_the_cameras_by_its_uncertainty():
    rng = np.random.default_rng(0)
    across, mids = _lines_through([0.0, 0.0], np.linspace(-20, 20, 9))
    mids = mids + rng.normal(scale=0.002, size=len(mids))
    away = np.array([1.0, 0.0])  # the views look along +x: the back is at +x, and x is the uncertain axis
    centre = symmetry_centre(across, mids, away)
    exact = np.linalg.lstsq(across, mids, rcond=None)[0]
    rms = np.sqrt(np.mean((across @ exact - mids) ** 2))
    standard_error_x = rms / np.sqrt(np.sum(across[:, 0] ** 2))  # x is the scatter's smaller axis here
    assert centre - exact == pytest.approx([standard_error_x, 0.0], abs=1e-9)
    assert symmetry_centre(across, mids, -away)[0] == pytest.approx(exact[0] - standard_error_x, abs=1e-9)


@pytest.mark.parametrize("angles, mids_offset, why", [
    (np.full(6, 10.0), 0.0, "all views alike: nothing places the centre along them"),
    ([0.0, 0.5, 1.0], 0.0, "views a degree apart"),
    (np.linspace(-20, 20, 9), 0.02, "midlines that miss any common point by centimetres"),
    ([0.0, 20.0], 0.0, "two views"),
])
def test_centre_is_refused_when_the_views_cannot_place_it(angles, mids_offset, why):
    across, mids = _lines_through([0.1, 0.1], angles)
    mids = mids + mids_offset * np.where(np.arange(len(mids)) % 2, 1.0, -1.0)
    assert symmetry_centre(across, mids, away_xy=[1.0, 0.0]) is None, why


def test_front_arc_of_a_ring_completes_to_the_disc():
    ci, cj, r = 20.0, 27.0, 12.0  # off the diagonal, on a grid longer in j: an (i, j) mix-up shows
    i, j = np.mgrid[:41, :55]
    dist = np.hypot(i - ci, j - cj)
    skin = np.zeros((41, 55, 3), bool)
    skin[..., 1] = (np.abs(dist - r) < 0.8) & (i < ci + 4)  # the front arc, past half way round
    mask = completed_sections(skin, np.tile([ci, cj], (3, 1)), grow_voxels=0)[..., 1]
    disc = dist <= r + 0.8  # the ring's outer edge
    assert (mask & disc).sum() / (mask | disc).sum() > 0.93


def _orbit(azimuth_deg, target):
    return [_look_at(np.array([0.7 * np.cos(a), 0.7 * np.sin(a), 0.5]), np.asarray(target, float))
            for a in np.radians(azimuth_deg)]


def _depths(boxes, poses):
    rng = np.random.default_rng(3)
    return [_ray_cast_boxes(p, boxes) + rng.normal(scale=0.002, size=(INTR.height, INTR.width)).astype(np.float32)
            for p in poses]


def _fuse(boxes, poses, lo, hi):
    return fuse_volume(_depths(boxes, poses), INTR, poses, bounds=(lo, hi), voxel_m=0.005, trunc_m=0.015,
                       support_plane=([0.0, 0.0, 1.0], 0.0))


def test_box_seen_from_one_corner_gets_its_back_corner(monkeypatch):
    """A 40° arc round one corner sees two faces: the back corner is their reflection (moved back by the
    centre's uncertainty), where the width bound alone fills out to the box's diagonal (IoU 0.74, its back
    corner 6-8 cm out)."""
    poses = _orbit(np.linspace(25, 65, 9), [0.0, 0.0, 0.05])
    lo, hi = BOX_LO - [0.12, 0.12, 0.02], BOX_HI + 0.03
    box = trimesh.creation.box(bounds=[BOX_LO, BOX_HI])
    volume = _fuse([(BOX_LO, BOX_HI)], poses, lo, hi)
    assert volume.symmetric_back() is not None
    v, f = volume.mesh()
    iou = voxel_iou((v, f), (box.vertices, box.faces), lo, hi, 0.004)
    solid = max(trimesh.Trimesh(v, f, process=False).split(only_watertight=False), key=lambda m: len(m.faces))
    assert solid.is_watertight  # the rest are specks of floor noise
    assert solid.bounds[0, :2] == pytest.approx(BOX_LO[:2], abs=0.025)  # the back corner
    monkeypatch.setattr(TsdfVolume, "symmetric_back", lambda self, skin=None: None)
    v0, f0 = volume.mesh()
    assert iou >= 0.85 and iou > voxel_iou((v0, f0), (box.vertices, box.faces), lo, hi, 0.004) + 0.1


def test_axis_moves_away_from_the_cameras():
    """The axis the volume reflects through lies on the far side of the midlines' own least-squares centre,
    seen from the cameras (toward the box's hidden corner), and stands along the support's normal."""
    poses = _orbit(np.linspace(25, 65, 9), [0.0, 0.0, 0.05])
    volume = _fuse([(BOX_LO, BOX_HI)], poses, BOX_LO - [0.12, 0.12, 0.02], BOX_HI + 0.03)
    skin = volume.largest_skin()
    axis_xy = volume.symmetry_axis(skin) * volume.voxel_m + volume.origin[:2]
    assert np.allclose(axis_xy, axis_xy[0])  # a level support: a vertical axis
    across = np.array([n[:2] for n, _ in volume.midlines])
    plain = np.linalg.lstsq(across, np.array([m for _, m in volume.midlines]), rcond=None)[0]
    view = -np.array([np.cos(np.radians(45.0)), np.sin(np.radians(45.0))])  # cameras at 45°, looking in
    assert (axis_xy[0] - plain) @ view > 0
    assert np.linalg.norm(axis_xy[0]) < 0.01  # the box's centre


def test_asymmetric_l_shape_is_not_completed_by_symmetry():
    """An L of two boxes, its second arm behind the first and to one side: reflected through the centre the
    views place, that arm lands in front of the first one, where the views saw the floor, so the shape is not
    taken for a symmetric one and the fused solid holds the whole L."""
    arm_a = (np.array([-0.10, -0.04, 0.0]), np.array([0.10, 0.04, 0.10]))
    arm_b = (np.array([-0.10, -0.14, 0.0]), np.array([-0.02, -0.04, 0.10]))
    poses = _orbit(np.linspace(70, 110, 9), [0.0, -0.02, 0.05])  # from +y: arm b is behind arm a
    lo, hi = np.array([-0.15, -0.22, -0.02]), np.array([0.15, 0.09, 0.13])
    volume = _fuse([arm_a, arm_b], poses, lo, hi)
    assert volume.symmetric_back() is None
    v, f = volume.mesh()
    truth = np.zeros_like(occupancy(v, f, lo, hi, 0.004))
    for b in (arm_a, arm_b):
        box = trimesh.creation.box(bounds=b)
        truth |= occupancy(box.vertices, box.faces, lo, hi, 0.004)
    assert (occupancy(v, f, lo, hi, 0.004) & truth).sum() / truth.sum() >= 0.95
