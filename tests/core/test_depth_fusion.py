"""Depth fusion: marching tetrahedra on known fields, and a box on a floor fused from ray-cast depth maps."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from bench.sidecars import voxel_iou
from core.camera import Intrinsics
from core.depth_fusion import TsdfVolume, fuse_depth_maps, marching_tetrahedra
from core.errors import SidecarError

BOX_LO, BOX_HI = np.array([-0.10, -0.08, 0.0]), np.array([0.10, 0.08, 0.12])
INTR = Intrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)


def test_marching_tetrahedra_sphere_is_closed_and_accurate():
    n, pitch, radius = 40, 0.01, 0.15
    pts = np.indices((n, n, n)).transpose(1, 2, 3, 0) * pitch
    field = np.linalg.norm(pts - 0.2, axis=-1) - radius
    vertices, faces = marching_tetrahedra(np.pad(field, 1, constant_values=1.0), np.full(3, -pitch), pitch)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.01)  # positive: normals point out
    r = np.linalg.norm(vertices - 0.2, axis=1)
    assert np.abs(r - radius).max() < 0.25 * pitch


def _look_at(eye, target) -> np.ndarray:
    """world_from_cv_cam looking from eye to target, image y pointing down toward world −z."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    m[:3, 3] = eye
    return m


def _ray_cast(world_from_cam: np.ndarray) -> np.ndarray:
    """Depth along the camera axis of a floor (z = 0) and the box, per pixel of INTR."""
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    rays_cam = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1)
    d = rays_cam @ world_from_cam[:3, :3].T  # z-depth t along (x, y, 1) rays
    o = world_from_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        t1, t2 = (BOX_LO - o) / d, (BOX_HI - o) / d
        t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    depth = np.minimum(t_floor, t_box)
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)


def test_fused_box_is_closed_and_matches():
    poses = [_look_at(np.array([0.7 * np.cos(a), 0.7 * np.sin(a), 0.5]), np.array([0.0, 0.0, 0.05]))
             for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
    rng = np.random.default_rng(1)
    depths = [_ray_cast(p) + rng.normal(scale=0.002, size=(INTR.height, INTR.width)).astype(np.float32)
              for p in poses]
    lo, hi = BOX_LO - [0.05, 0.05, 0.03], BOX_HI + 0.05
    vertices, faces = fuse_depth_maps(depths, INTR, poses, bounds=(lo, hi), voxel_m=0.01, trunc_m=0.03,
                                      support_plane=([0.0, 0.0, 1.0], 0.0))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    box = trimesh.creation.box(bounds=[BOX_LO, BOX_HI])
    iou = voxel_iou((vertices, faces), (box.vertices, box.faces), lo, hi, 0.004)
    assert iou >= 0.85, iou
    assert vertices[:, 2].min() > -0.001  # closed on the floor, nothing below it
    # without the support plane the floor fills the bottom of the box: not a tight occluder
    v2, f2 = fuse_depth_maps(depths, INTR, poses, bounds=(lo, hi), voxel_m=0.01, trunc_m=0.03)
    assert voxel_iou((v2, f2), (box.vertices, box.faces), lo, hi, 0.004) < iou


CAN_RADIUS, CAN_HEIGHT = 0.05, 0.12


def _ray_cast_can(world_from_cam: np.ndarray) -> np.ndarray:
    """Depth along the camera axis of a floor (z = 0) and a can (vertical cylinder on the floor at the origin)."""
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    rays_cam = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1)
    d = rays_cam @ world_from_cam[:3, :3].T
    o = world_from_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        a = d[..., 0] ** 2 + d[..., 1] ** 2
        b = 2 * (o[0] * d[..., 0] + o[1] * d[..., 1])
        c = o[0] ** 2 + o[1] ** 2 - CAN_RADIUS**2
        t_side = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
        z_side = o[2] + t_side * d[..., 2]
        t_side = np.where((z_side >= 0) & (z_side <= CAN_HEIGHT) & (t_side > 0), t_side, np.inf)
        t_top = (CAN_HEIGHT - o[2]) / d[..., 2]
        xy_top = o[:2] + t_top[..., None] * d[..., :2]
        t_top = np.where((np.linalg.norm(xy_top, axis=-1) <= CAN_RADIUS) & (t_top > 0), t_top, np.inf)
    depth = np.nanmin(np.stack([t_floor, t_side, t_top]), axis=0)
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)


@pytest.mark.parametrize("measured, seen_through, inside", [(3, 1, True), (1, 3, False)])
def test_views_that_see_through_a_voxel_vote_against_those_that_measured_it(measured, seen_through, inside):
    """A voxel 5 mm behind a wall that some views measured and others saw through (their nearest depth pixel
    was the background beyond an outline): the majority decides, and a minority of see-through views does
    not pull a measured voxel out of the solid (averaged in as +1 it would: the field would read 0 here)."""
    volume = TsdfVolume.empty([-0.02, -0.02, 0.99], [0.02, 0.02, 1.03], 0.005, 0.015)
    for depth_m in [1.0] * measured + [2.0] * seen_through:
        volume.integrate(np.full((INTR.height, INTR.width), depth_m, np.float32), INTR, np.eye(4))
    i, j, k = 4, 4, 3  # the voxel at (0, 0, 1.005)
    assert np.allclose(volume.centres(np.ravel_multi_index([[i], [j], [k]], volume.shape)), [[0.0, 0.0, 1.005]])
    assert (volume.closed_field()[i + 1, j + 1, k + 1] < 0) == inside


def test_unseen_back_of_a_can_is_bounded_by_its_width():
    """A 50° arc sees one side of the can only: its back stays within the width it showed, not the whole box."""
    poses = [_look_at(np.array([0.6 * np.cos(a), 0.6 * np.sin(a), 0.4]), np.array([0.0, 0.0, 0.05]))
             for a in np.radians(np.linspace(-25, 25, 9))]
    rng = np.random.default_rng(2)
    depths = [_ray_cast_can(p) + rng.normal(scale=0.002, size=(INTR.height, INTR.width)).astype(np.float32)
              for p in poses]
    lo, hi = np.array([-0.12, -0.08, -0.02]), np.array([0.08, 0.08, CAN_HEIGHT + 0.03])
    vertices, faces = fuse_depth_maps(depths, INTR, poses, bounds=(lo, hi), voxel_m=0.005, trunc_m=0.015,
                                      support_plane=([0.0, 0.0, 1.0], 0.0))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    assert vertices[:, 0].min() > -CAN_RADIUS - 0.02  # the box reaches 7 cm behind the can's axis
    can = trimesh.creation.cylinder(radius=CAN_RADIUS, height=CAN_HEIGHT, sections=64)
    can.apply_translation([0.0, 0.0, CAN_HEIGHT / 2])
    assert voxel_iou((vertices, faces), (can.vertices, can.faces), lo, hi, 0.004) >= 0.88  # 0.72 unbounded
    # without a support plane there is no object to bound: the hidden space behind fills the box
    v2, _ = fuse_depth_maps(depths, INTR, poses, bounds=(lo, hi), voxel_m=0.005, trunc_m=0.015)
    assert v2[:, 0].min() < lo[0] + 0.01


def test_fusion_rejects_bad_input():
    with pytest.raises(SidecarError, match="crop it"):
        TsdfVolume.empty([0, 0, 0], [10, 10, 10], 0.01, 0.04)
    with pytest.raises(SidecarError, match="2 depth maps but 1 poses"):
        fuse_depth_maps([np.ones((96, 128))] * 2, INTR, [np.eye(4)], bounds=([0, 0, 0], [1, 1, 1]))
    with pytest.raises(SidecarError, match="depth map 0 is 64x48"):
        fuse_depth_maps([np.ones((48, 64))], INTR, [np.eye(4)], bounds=([0, 0, 0], [1, 1, 1]))
