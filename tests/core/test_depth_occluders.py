"""Unknown-object occluders fused from depth maps: exact depth of a box on the floor, seen by known cameras."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from bench.sidecars import occupancy
from core.depth_occluders import depth_cameras, fused_object_occluders
from core.reconstruction import Reconstruction
from core.sidecar_align import Alignment
from core.sidecars import DepthFrames
from tests.core.test_depth_fusion import BOX_HI, BOX_LO, INTR, _look_at, _ray_cast  # a box on a floor, exact depth


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("depth")
    angles = np.radians(np.linspace(-60, 60, 13))
    poses = np.array([_look_at(np.array([0.6 * np.sin(a), -0.6 * np.cos(a), 0.35]), np.array([0.0, 0.0, 0.05]))
                      for a in angles])
    paths = []
    for i, pose in enumerate(poses):
        mm = np.where(np.isfinite(d := _ray_cast(pose)), np.round(d * 1000.0), 0).astype(np.uint16)
        paths.append(str(folder / f"{i:06d}.png"))
        cv2.imwrite(paths[-1], mm)
    fps, offset = 30.0, 100.0
    frame_times = np.arange(len(poses)) / fps
    depth = DepthFrames(paths, frame_times + offset, INTR)  # the phone clock runs 100 s ahead of the video's
    alignment = Alignment(np.arange(1, len(poses) + 1), frame_times, offset, "given",
                          np.arange(len(poses), dtype=float), np.zeros(len(poses)))
    return depth, alignment, poses


def _reconstruction(poses: np.ndarray, units_per_m: float) -> Reconstruction:
    scaled = poses.copy()
    scaled[:, :3, 3] *= units_per_m
    n = len(poses)
    return Reconstruction(INTR, np.arange(1, n + 1), scaled, np.zeros(n), np.zeros(n), np.zeros((0, 3)),
                          np.zeros((0, 3), np.uint8), np.zeros(0), np.zeros((0, 4)))


def _occupancy_vs_box(mesh: trimesh.Trimesh) -> tuple[float, np.ndarray]:
    """(fraction of the box's 4 mm voxels inside the mesh, y of the mesh's voxels outside the box)."""
    lo, hi, pitch = BOX_LO - 0.032, BOX_HI + 0.032, 0.004  # voxel centres off the faces
    inside = occupancy(mesh.vertices, mesh.faces, lo, hi, pitch)
    centres = np.stack(np.meshgrid(*[lo[k] + pitch * (np.arange(inside.shape[k]) + 0.5) for k in range(3)],
                                   indexing="ij"), axis=-1)
    in_box = np.all((centres >= BOX_LO) & (centres <= BOX_HI), axis=-1)
    return float(inside[in_box].mean()), centres[inside & ~in_box][:, 1]


@pytest.mark.parametrize("units_per_m", [1.0, 2.5])
def test_box_fused_from_depth_in_any_world_scale(capture, units_per_m):
    depth, alignment, poses = capture
    cameras = depth_cameras(depth, alignment, _reconstruction(poses, units_per_m))
    assert all(c is not None for c in cameras)
    # the sparse cluster reached only part of the box: the fused box grows beyond it
    cluster_box = (np.array([-0.06, -0.05, 0.01]) * units_per_m, np.array([0.07, 0.05, 0.1]) * units_per_m)
    occs = fused_object_occluders(depth, cameras, cluster_box, (np.array([0.0, 0.0, 1.0]), 0.0),
                                  1.0 / units_per_m, "Unknown 0")
    assert [o.name for o in occs] == ["Unknown 0"]
    occ = occs[0]
    assert occ.is_closed()
    assert occ.source["method"] == "depth_fusion"
    metric = trimesh.Trimesh(occ.vertices / units_per_m, occ.faces)
    recall, outside_y = _occupancy_vs_box(metric)
    assert recall > 0.94  # exact depth at 128×96: the outline is good to about a depth pixel (6 mm here)
    # beyond the box only where no camera looked: behind its far side (y > 0.04), within a voxel elsewhere
    assert np.mean(outside_y > BOX_HI[1] - 0.005) > 0.9
    assert metric.bounds[0][2] == pytest.approx(0.0, abs=0.004)  # closed on the table, not below it


def test_depth_frames_without_a_registered_video_frame_are_skipped(capture):
    depth, alignment, poses = capture
    rec = _reconstruction(poses, 1.0)
    keep = np.arange(len(poses)) % 2 == 0
    rec.frames, rec.world_from_cv_cam = rec.frames[keep], rec.world_from_cv_cam[keep]
    cameras = depth_cameras(depth, alignment, rec)
    assert [c is not None for c in cameras] == keep.tolist()
    late = DepthFrames(depth.paths, depth.timestamps_s + 5.0, INTR)  # from another part of the recording
    assert all(c is None for c in depth_cameras(late, alignment, rec))


def test_empty_box_gives_a_reason_not_a_mesh(capture):
    depth, alignment, poses = capture
    cameras = depth_cameras(depth, alignment, _reconstruction(poses, 1.0))
    reasons = []
    far_box = (np.array([0.5, 0.5, 0.02]), np.array([0.6, 0.6, 0.1]))  # nothing stands there
    assert fused_object_occluders(depth, cameras, far_box, (np.array([0.0, 0.0, 1.0]), 0.0), 1.0, "Unknown 3",
                                  reasons) == []
    assert reasons and "Unknown 3" in reasons[0] and "stands 1 cm above its support" in reasons[0]
    reasons = []
    room_box = (np.array([-2.0, -1.0, 0.0]), np.array([1.0, 1.0, 0.5]))  # stray points spread over the room
    assert fused_object_occluders(depth, cameras, room_box, (np.array([0.0, 0.0, 1.0]), 0.0), 1.0, "Unknown 4",
                                  reasons) == []
    assert "span 3.0 m" in reasons[0]


def _capture(folder, poses: np.ndarray, ray_cast) -> tuple[DepthFrames, list]:
    """Depth maps ray_cast(pose) written as 16-bit millimetre PNGs, on the video's clock, and their cameras."""
    paths = []
    for i, pose in enumerate(poses):
        d = ray_cast(pose)
        paths.append(str(folder / f"{i:06d}.png"))
        cv2.imwrite(paths[-1], np.where(np.isfinite(d), np.round(d * 1000.0), 0).astype(np.uint16))
    frame_times = np.arange(len(poses)) / 30.0
    depth = DepthFrames(paths, frame_times, INTR)
    alignment = Alignment(np.arange(1, len(poses) + 1), frame_times, 0.0, "given",
                          np.arange(len(poses), dtype=float), np.zeros(len(poses)))
    return depth, depth_cameras(depth, alignment, _reconstruction(poses, 1.0))


def test_two_objects_in_one_cluster_get_one_occluder_each(tmp_path):
    """A sparse cluster that takes in two cans standing 6 cm apart: the depth shows two objects, and each
    gets its own occluder, whose unseen back is bounded by its own width, not by the pair's."""
    from tests.core.test_depth_fusion import CAN_HEIGHT, CAN_RADIUS, _ray_cast_can

    centres = [np.array([-0.08, 0.0, 0.0]), np.array([0.08, 0.0, 0.0])]
    angles = np.radians(np.linspace(-25, 25, 11))
    poses = np.array([_look_at(np.array([0.6 * np.sin(a), -0.6 * np.cos(a), 0.4]), np.array([0.0, 0.0, 0.05]))
                      for a in angles])
    def nearest_can(pose):
        return np.fmin(*[_ray_cast_can(_shifted(pose, -c)) for c in centres])

    depth, cameras = _capture(tmp_path, poses, nearest_can)
    cluster_box = (np.array([-0.12, -0.04, 0.01]), np.array([0.12, 0.08, 0.11]))  # reaches 6 cm behind the cans
    occs = fused_object_occluders(depth, cameras, cluster_box, (np.array([0.0, 0.0, 1.0]), 0.0), 1.0, "Unknown 2")
    assert sorted(o.name for o in occs) == ["Unknown 2-1", "Unknown 2-2"]
    for occ in occs:
        assert occ.is_closed()
    for c in centres:
        occ = min(occs, key=lambda o: np.linalg.norm(o.vertices.mean(axis=0)[:2] - c[:2]))
        lo, hi = occ.vertices.min(axis=0), occ.vertices.max(axis=0)
        assert np.abs(lo[:2] - (c[:2] - CAN_RADIUS)).max() < 0.015 and np.abs(hi[:2] - (c[:2] + CAN_RADIUS)).max() < 0.015
        assert hi[2] == pytest.approx(CAN_HEIGHT, abs=0.01)


def _shifted(world_from_cam: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The same camera in a world moved by `offset` (to ray-cast a can standing off the origin)."""
    m = world_from_cam.copy()
    m[:3, 3] += offset
    return m


def _ray_cast_boxes(world_from_cam: np.ndarray, boxes, intr=INTR) -> np.ndarray:
    """Depth along the camera axis of the floor (z = 0) and axis-aligned boxes (lo, hi), per pixel of intr."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1) @ world_from_cam[:3, :3].T
    o = world_from_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        for lo, hi in boxes:
            t1, t2 = (lo - o) / d, (hi - o) / d
            near, far = np.nanmax(np.minimum(t1, t2), axis=-1), np.nanmin(np.maximum(t1, t2), axis=-1)
            depth = np.minimum(depth, np.where((near <= far) & (near > 0), near, np.inf))
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)


def test_a_table_top_over_a_floor_object_is_not_fused_into_it(tmp_path):
    """A floor cluster whose box reaches up into a table top behind the object (its edge points were taken
    for the object's): the table's slab is a detected plane, not part of the object. Before, the slab's
    measured sides fused into a solid spanning the table (on orbit_960d, a 1.1 x 1.2 m block over every
    object on it)."""
    slab = (np.array([-0.25, 0.12, 0.20]), np.array([0.25, 0.45, 0.24]))
    angles = np.radians(np.linspace(-40, 40, 13))
    poses = np.array([_look_at(np.array([0.8 * np.sin(a), -0.8 * np.cos(a), 0.6]), np.array([0.0, 0.1, 0.1]))
                      for a in angles])
    depth, cameras = _capture(tmp_path, poses, lambda pose: _ray_cast_boxes(pose, [(BOX_LO, BOX_HI), slab]))
    up = np.array([0.0, 0.0, 1.0])
    cluster_box = (np.array([-0.2, -0.08, 0.01]), np.array([0.2, 0.3, 0.24]))
    occs = fused_object_occluders(depth, cameras, cluster_box, (up, 0.0), 1.0, "Unknown 1",
                                  planes=[(up, 0.0), (up, -0.24)])
    assert occs and all(o.is_closed() for o in occs)
    top = max(float(o.vertices[:, 2].max()) for o in occs)
    assert top < BOX_HI[2] + 0.02  # nothing at the table's height
    box = min(occs, key=lambda o: np.linalg.norm(o.vertices.mean(axis=0)[:2]))
    lo, hi = box.vertices.min(axis=0), box.vertices.max(axis=0)
    # the object itself is still there (its unseen back, hidden under the table too, is the width rule's)
    assert np.abs(lo[:2] - BOX_LO[:2]).max() < 0.02 and abs(hi[0] - BOX_HI[0]) < 0.02
    assert hi[2] == pytest.approx(BOX_HI[2], abs=0.01)


def test_a_flat_patch_on_the_support_gets_no_occluder(tmp_path):
    """A 7 mm tile on the table behind a box (a mat, or a patch of the table that depth reads a little high):
    its measured skin is the support's surface, not an object; fused as one it filled the space the box hides
    above it with a slab of its own (orbit_320: a 14 x 20 x 4 cm block behind a soup can)."""
    tile = (np.array([-0.10, 0.09, 0.0]), np.array([0.10, 0.20, 0.007]))
    angles = np.radians(np.linspace(-25, 25, 11))
    poses = np.array([_look_at(np.array([0.6 * np.sin(a), -0.6 * np.cos(a), 0.35]), np.array([0.0, 0.0, 0.05]))
                      for a in angles])
    depth, cameras = _capture(tmp_path, poses, lambda pose: _ray_cast_boxes(pose, [(BOX_LO, BOX_HI), tile]))
    cluster_box = (np.array([-0.10, -0.08, 0.01]), np.array([0.10, 0.18, 0.12]))
    occs = fused_object_occluders(depth, cameras, cluster_box, (np.array([0.0, 0.0, 1.0]), 0.0), 1.0, "Unknown 4")
    assert [o.name for o in occs] == ["Unknown 4"]
    covered, outside_y = _occupancy_vs_box(occs[0].to_trimesh())
    assert covered > 0.9 and (len(outside_y) == 0 or outside_y.max() < BOX_HI[1] + 0.02)
