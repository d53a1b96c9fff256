"""Densification on footage ray-cast in numpy from a known scene: a textured box on a textured floor.

Every pixel takes the nearest textured rectangle its ray hits, so the true surface, occlusion and the
cameras are exact; the cameras are given to densify as a solved Reconstruction.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.camera import Intrinsics, invert_rigid
from core.densify import (DensifyOptions, boxes_above_supports, dense_view_frames, densified_points, densify_region,
                          with_dense_points)
from core.errors import Cancelled
from core.footage import open_footage
from core.planes import Plane
from core.reconstruction import Reconstruction

W, H, F_PX = 320, 240, 300.0
BOX_LO, BOX_HI = np.array([-0.15, -0.1, 0.0]), np.array([0.15, 0.1, 0.15])


def _texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Band-limited colour noise at several scales (corners at every scale a camera sees it)."""
    img = np.zeros((size, size, 3), np.float32)
    for cells, weight in ((8, 0.5), (32, 1.0), (128, 1.0)):
        img += weight * cv2.resize(rng.random((cells, cells, 3)).astype(np.float32), (size, size),
                                   interpolation=cv2.INTER_CUBIC)
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


def _box_faces(lo, hi, texture) -> list:
    """The five visible faces of a box standing on the floor: (origin, u edge, v edge, outward normal, texture)."""
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    dx, dy, dz = np.diag(hi - lo)
    faces = [(lo + dz, dx, dy, np.float32([0, 0, 1])), (lo, dx, dz, np.float32([0, -1, 0])),
             (lo + dy, dx, dz, np.float32([0, 1, 0])), (lo, dy, dz, np.float32([-1, 0, 0])),
             (lo + dx, dy, dz, np.float32([1, 0, 0]))]
    return [(o, u, v, n, texture()) for o, u, v, n in faces]


def scene(textured: bool = True, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)

    def texture():
        return _texture(rng) if textured else np.full((8, 8, 3), 128, np.uint8)

    floor = (np.float32([-1.5, -1.5, 0]), np.float32([3, 0, 0]), np.float32([0, 3, 0]), np.float32([0, 0, 1]), texture())
    return [floor] + _box_faces(BOX_LO, BOX_HI, texture)


def render(quads, cam_from_world: np.ndarray, ss: int = 2) -> np.ndarray:
    ws, hs = W * ss, H * ss
    u, v = np.meshgrid((np.arange(ws, dtype=np.float32) + 0.5) / ss - 0.5, (np.arange(hs, dtype=np.float32) + 0.5) / ss - 0.5)
    d_cam = np.stack([(u - (W - 1) / 2) / F_PX, (v - (H - 1) / 2) / F_PX, np.ones_like(u)], axis=-1)
    rot, t = cam_from_world[:3, :3].astype(np.float32), cam_from_world[:3, 3].astype(np.float32)
    d = d_cam @ rot
    c = -rot.T @ t
    best = np.full((hs, ws), np.inf, np.float32)
    out = np.zeros((hs, ws, 3), np.uint8)
    for o, eu, ev, n, tex in quads:
        if (c - o) @ n <= 0:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = ((o - c) @ n) / (d @ n)
        p = c + tt[..., None] * d - o
        a, b = p @ (eu / (eu @ eu)), p @ (ev / (ev @ ev))
        hit = (tt > 1e-3) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (tt < best)
        th, tw = tex.shape[:2]
        sample = cv2.remap(tex, a * (tw - 1), b * (th - 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out[hit] = sample[hit]
        best[hit] = tt[hit]
    return cv2.resize(out, (W, H), interpolation=cv2.INTER_AREA)


def look_at(eye, target) -> np.ndarray:
    """world_from_cv_cam of a camera at eye looking at target (world Z up)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, eye
    return m


def orbit(n: int = 24, arc_deg: float = 70.0, radius: float = 1.0) -> np.ndarray:
    angles = np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, n)) - np.pi / 2
    return np.array([look_at([radius * np.cos(a), radius * np.sin(a), 0.6], [0, 0, 0.07]) for a in angles])


def solved(poses: np.ndarray) -> Reconstruction:
    n = len(poses)
    return Reconstruction(Intrinsics(F_PX, F_PX, (W - 1) / 2, (H - 1) / 2, W, H), np.arange(1, n + 1), poses,
                          np.zeros(n), np.zeros(n), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 4)))


def footage(tmp_path: Path, quads, poses: np.ndarray, name: str):
    folder = tmp_path / name
    folder.mkdir()
    for i, world_from_cam in enumerate(poses):
        cv2.imwrite(str(folder / f"frame_{i + 1:04d}.png"), render(quads, invert_rigid(world_from_cam)))
    return open_footage(folder)


def distance_to_scene(points: np.ndarray, lo=BOX_LO, hi=BOX_HI) -> np.ndarray:
    """Euclidean distance to the nearest true surface: the box's (inside points: its nearest face) or the floor."""
    outside = np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=1)
    inside = np.min(np.minimum(points - lo, hi - points), axis=1)
    to_box = np.where(outside > 0, outside, np.maximum(inside, 0.0))
    off_footprint = np.any((points[:, :2] < lo[:2]) | (points[:, :2] > hi[:2]), axis=1)
    return np.minimum(to_box, np.where(off_footprint, np.abs(points[:, 2]), np.inf))


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    poses = orbit()
    return footage(tmp_path_factory.mktemp("densify"), scene(), poses, "textured"), solved(poses)


def test_points_lie_on_the_box(textured):
    info, rec = textured
    result = densify_region(info, rec, (BOX_LO, BOX_HI))
    # about 60 x 45 px of box per view at 1 m: the sparse tracker would give it a few tens of points
    assert len(result) > 500
    d = distance_to_scene(result.points_xyz)
    # one pixel is 3.3 mm at 1 m: most points are found to a fraction of it (the worst lie on the outline)
    assert np.median(d) < 0.0015 and np.percentile(d, 90) < 0.006
    assert np.all(result.n_views >= 3) and np.all(result.points_error_px <= 1.0)
    assert np.all(result.triangulation_angle_deg >= 3.0)
    # the box's faces are all sampled: its top and both faces the orbit sees
    on_top = np.abs(result.points_xyz[:, 2] - BOX_HI[2]) < 0.004
    on_front = np.abs(result.points_xyz[:, 1] - BOX_LO[1]) < 0.004
    assert on_top.sum() > 100 and on_front.sum() > 100
    assert result.points_rgb.shape == (len(result), 3) and result.points_rgb.dtype == np.uint8


def test_free_space_in_front_of_texture_gives_no_points(textured):
    # a box of empty air above the object: the texture seen through it lies behind, outside the box
    info, rec = textured
    result = densify_region(info, rec, (np.array([-0.15, -0.1, 0.25]), np.array([0.15, 0.1, 0.4])))
    assert len(result) == 0


def test_textureless_scene_gives_no_points(tmp_path):
    poses = orbit(12)
    info = footage(tmp_path, scene(textured=False), poses, "flat")
    assert len(densify_region(info, solved(poses), (BOX_LO, BOX_HI))) == 0


def test_several_boxes_are_tagged_by_source(textured):
    info, rec = textured
    top = (np.array([-0.15, -0.1, 0.1]), np.array([0.15, 0.1, 0.16]))
    floor = (np.array([-0.1, -0.3, -0.01]), np.array([0.1, -0.18, 0.01]))  # in front of the box
    points, source = densified_points(info, rec, [top, floor, (BOX_LO, BOX_HI)], DensifyOptions(max_references=1))
    assert len(points) == len(source) and set(np.unique(source)) == {0, 1, 2}
    floor_z = np.abs(points[source == 1, 2])  # the floor patch is flat at z = 0
    assert np.median(floor_z) < 0.003 and np.percentile(floor_z, 95) < 0.006  # seen at 30-40°: below a pixel
    assert np.median(distance_to_scene(points[source == 0])) < 0.0015  # the box's top and upper sides
    assert points[source == 0, 2].min() > 0.1 - 0.0065  # inside the (6 mm grown) box asked for


def test_tripod_solve_gives_no_points(textured):
    info, rec = textured
    rec.mode = "tripod"
    try:
        assert len(densify_region(info, rec, (BOX_LO, BOX_HI))) == 0
    finally:
        rec.mode = "full"


def test_dense_points_are_appended_after_the_tracked_ones(textured):
    info, rec = textured
    tracked = Reconstruction(rec.intrinsics, rec.frames, rec.world_from_cv_cam, rec.frame_error_px, rec.frame_track_count,
                             np.array([[0.0, 0.0, 0.15], [0.1, 0.0, 0.15]]), np.zeros((2, 3)), np.full(2, 0.3),
                             np.array([[0, 1, 10.0, 20.0], [1, 1, 30.0, 40.0]]))
    dense = densify_region(info, tracked, (BOX_LO, BOX_HI), DensifyOptions(max_references=1))
    both = with_dense_points(tracked, [dense, dense.empty()])
    assert len(both.points_xyz) == 2 + len(dense) and len(dense) > 100
    assert np.array_equal(both.points_xyz[:2], tracked.points_xyz) and np.array_equal(both.points_xyz[2:], dense.points_xyz)
    assert np.array_equal(both.observations, tracked.observations)
    assert with_dense_points(tracked, []) is tracked
    twice = with_dense_points(both, [dense])  # a second pass adds to the count
    assert twice.quality["dense_points"] == 2 * len(dense) == both.quality["dense_points"] * 2


def test_above_keeps_the_points_over_a_height(textured):
    info, rec = textured
    dense = densify_region(info, rec, (BOX_LO, BOX_HI), DensifyOptions(max_references=1))
    floor_z = float(np.median(dense.points_xyz[:, 2]))
    high = dense.above(floor_z)
    assert 0 < len(high) < len(dense) and np.all(high.points_xyz[:, 2] > floor_z)
    keep = dense.points_xyz[:, 2] > floor_z
    assert np.array_equal(high.points_error_px, dense.points_error_px[keep])
    assert np.array_equal(high.n_views, dense.n_views[keep]) and len(high.points_rgb) == len(high)


def test_boxes_above_supports_cover_a_table_not_the_floor():
    def plane(label, half_x, half_y, z):
        polygon = np.array([[-half_x, -half_y, z], [half_x, -half_y, z], [half_x, half_y, z], [-half_x, half_y, z]])
        return Plane(np.array([0.0, 0.0, 1.0]), -z, np.arange(40), polygon, 4 * half_x * half_y, label)

    boxes = boxes_above_supports([plane("floor", 3.0, 3.0, 0.0), plane("table", 0.6, 0.4, 0.75)])
    assert len(boxes) == 1
    lo, hi = boxes[0]
    assert np.allclose(lo[:2], [-0.6, -0.4]) and np.allclose(hi[:2], [0.6, 0.4])
    assert lo[2] < 0.75 < 0.75 + 0.3 < hi[2] < 0.75 + 0.8  # from the top up to a fraction of its size


def test_cancel_stops_before_any_result(textured):
    info, rec = textured
    seen = []
    with pytest.raises(Cancelled):
        densify_region(info, rec, (BOX_LO, BOX_HI), progress=lambda f, m: seen.append(f), should_cancel=lambda: True)
    assert seen == [0.0]


def test_each_point_lists_the_frames_that_saw_it(textured):
    info, rec = textured
    dense = densify_region(info, rec, (BOX_LO, BOX_HI))
    views = dense.view_frames
    assert views.shape[0] == len(dense) and np.array_equal((views >= 0).sum(axis=1), dense.n_views)
    assert set(np.unique(views[views >= 0])) <= set(dense.frames_used)
    # a point on one of the box's side faces was seen only by cameras on that side of it (the orbit sees both)
    centres = {int(f): p[:3, 3] for f, p in zip(rec.frames, rec.world_from_cv_cam)}
    for x_face, sign in ((BOX_LO[0], -1.0), (BOX_HI[0], 1.0)):
        xyz = dense.points_xyz
        on_face = np.flatnonzero((np.abs(xyz[:, 0] - x_face) < 0.002) & (xyz[:, 1] > BOX_LO[1] + 0.02)
                                 & (xyz[:, 2] < BOX_HI[2] - 0.02))  # off the edges (outline points straddle them)
        assert len(on_face) >= 5
        assert all(sign * (centres[int(f)][0] - x_face) > 0 for i in on_face for f in views[i] if f >= 0)
    # results with different numbers of views stack, -1 padded, in the order with_dense_points appends them
    narrow = replace(dense.above(float(np.median(dense.points_xyz[:, 2]))))
    narrow.view_frames = narrow.view_frames[:, :2]
    stacked = dense_view_frames([dense, dense.empty(), narrow])
    assert stacked.shape == (len(dense) + len(narrow), views.shape[1])
    assert np.array_equal(stacked[:len(dense)], views) and np.array_equal(stacked[len(dense):, :2], narrow.view_frames)
    assert np.all(stacked[len(dense):, 2:] == -1)
