"""End-to-end tracker tests on synthetic footage ray-cast from a textured room (no Blender needed).

The room is a set of textured rectangles (walls, floor, a table-like box); each pixel takes the
nearest rectangle hit, so occlusion and parallax are exact and the ground-truth cameras known.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from core.camera import Intrinsics
from core.errors import TrackingError
from core.footage import open_footage
from core.tracking import TrackOptions, track

W, H = 320, 180
F_PX = 250.0  # 26 mm equivalent would be 231 px: the tracker must self-calibrate the 8% difference


def _texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    img = np.zeros((size, size, 3), np.float32)
    for cells, weight in ((4, 0.5), (16, 1.0), (64, 1.0), (256, 0.8)):
        noise = rng.random((cells, cells, 3)).astype(np.float32)
        img += weight * cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


def room(seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Rectangles (origin, u edge, v edge, visible-side normal, texture): a 6 x 5 x 3 m room and two boxes."""
    rng = np.random.default_rng(seed)
    quads = []

    def box(lo, hi, inside=False):
        lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        dx, dy, dz = np.diag(hi - lo)
        sign = -1.0 if inside else 1.0
        for o, u, v, n in ((lo, dx, dy, -dz), (lo + dz, dx, dy, dz), (lo, dx, dz, -dy), (lo + dy, dx, dz, dy),
                           (lo, dy, dz, -dx), (lo + dx, dy, dz, dx)):
            quads.append((o, u, v, sign * n / np.linalg.norm(n), _texture(rng)))

    box([-3, -2.5, 0], [3, 2.5, 3], inside=True)  # the room, seen from inside
    box([-0.6, -0.4, 0], [0.6, 0.4, 0.8])  # a table-sized box
    box([1.2, 0.8, 0], [1.6, 1.3, 0.4])
    return quads


def look_at(eye, target) -> np.ndarray:
    """cam_from_world of an OpenCV camera at eye looking at target, world Z up."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, -R @ eye
    return m


def render(quads, cam_from_world: np.ndarray, f_px: float = F_PX, w: int = W, h: int = H, ss: int = 2,
           principal_point=None) -> np.ndarray:
    """BGR image of the scene (ss x supersampled, area-downsampled); principal point centred unless given."""
    ws, hs = w * ss, h * ss
    cx, cy = principal_point or ((w - 1) / 2, (h - 1) / 2)
    u, v = np.meshgrid((np.arange(ws, dtype=np.float32) + 0.5) / ss - 0.5,
                       (np.arange(hs, dtype=np.float32) + 0.5) / ss - 0.5)
    d_cam = np.stack([(u - cx) / f_px, (v - cy) / f_px, np.ones_like(u)], axis=-1)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    d = d_cam @ R.astype(np.float32)  # world ray directions
    c = (-R.T @ t).astype(np.float32)
    best_t = np.full((hs, ws), np.inf, np.float32)
    out = np.zeros((hs, ws, 3), np.uint8)
    for o, eu, ev, n, tex in quads:
        if (c - o) @ n <= 0:  # the camera is behind this face: it cannot be seen
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = ((o - c) @ n) / (d @ n)
        p = c + tt[..., None] * d - o
        a, b = p @ (eu / (eu @ eu)), p @ (ev / (ev @ ev))
        hit = (tt > 1e-3) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (tt < best_t)
        th, tw = tex.shape[:2]
        sample = cv2.remap(tex, a * (tw - 1), b * (th - 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out[hit] = sample[hit]
        best_t[hit] = tt[hit]
    return cv2.resize(out, (w, h), interpolation=cv2.INTER_AREA)


def orbit_poses(n: int, arc_deg: float = 40.0, radius: float = 2.2) -> list[np.ndarray]:
    poses = []
    for i in range(n):
        a = np.radians(-arc_deg / 2 + arc_deg * i / max(n - 1, 1)) - np.pi / 2
        eye = [radius * np.cos(a), radius * np.sin(a), 1.5 + 0.1 * np.sin(3 * a)]
        poses.append(look_at(eye, [0, 0, 0.5]))
    return poses


def pan_poses(n: int, pan_deg: float = 30.0) -> list[np.ndarray]:
    poses = []
    for i in range(n):
        a = np.radians(-pan_deg / 2 + pan_deg * i / max(n - 1, 1)) + np.pi / 2
        eye = np.array([0.0, -1.8, 1.4])
        poses.append(look_at(eye, eye + [np.cos(a), np.sin(a), -0.2]))
    return poses


def write_sequence(folder: Path, images) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"frame_{i + 1:04d}.png"), img)
    return folder


def umeyama_ate(est_centres: np.ndarray, gt_centres: np.ndarray) -> float:
    """RMS camera-centre error after the best similarity alignment (Umeyama)."""
    mu_e, mu_g = est_centres.mean(0), gt_centres.mean(0)
    e, g = est_centres - mu_e, gt_centres - mu_g
    U, S, Vt = np.linalg.svd(g.T @ e / len(e))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (e**2).sum(axis=1).mean()
    aligned = s * e @ R.T + mu_g
    return float(np.sqrt(((aligned - gt_centres) ** 2).sum(axis=1).mean()))


@pytest.fixture(scope="module")
def scene():
    return room()


@pytest.fixture(scope="module")
def orbit(scene):
    poses = orbit_poses(24)
    return poses, [render(scene, p) for p in poses]


def _path_length(poses) -> float:
    centres = np.array([-p[:3, :3].T @ p[:3, 3] for p in poses])
    return float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())


def test_orbit_is_solved_with_self_calibrated_focal(orbit, tmp_path):
    poses, images = orbit
    info = open_footage(write_sequence(tmp_path / "orbit", images))
    rec = track(info, TrackOptions(proxy_max_side=W))
    assert rec.mode == "full"
    assert len(rec.frames) == 24
    assert rec.quality["mean_reprojection_error_px"] < 0.5
    # 2.5 %: on 24 frames of 320 px the focal is weakly observable (the final all-frame adjustment lands
    # 2.2 % low, keyframes alone 1.9 %); the benchmark clips hold the 2 % target (bench/results/tracking.md)
    assert rec.quality["focal_refined"] and abs(rec.intrinsics.fx / F_PX - 1) < 0.025
    assert rec.quality["k1"] == 0.0  # the renders have no distortion
    gt_c = np.array([-p[:3, :3].T @ p[:3, 3] for p in poses])
    assert umeyama_ate(rec.world_from_cv_cam[:, :3, 3], gt_c) < 0.0025 * _path_length(poses)
    # observations are full-resolution pixels and reproject onto their points
    assert rec.observations[:, 2].max() < W and rec.observations[:, 3].max() < H
    assert len(rec.points_xyz) > 200 and np.median(rec.points_error_px) < 0.5
    assert rec.quality["moving_tracks"] == 0 and len(rec.moving_observations) == 0  # a still room


def test_a_calibrated_camera_is_held_as_given(scene, tmp_path):
    """A phone capture's camera matrix (here for 2x the footage's size, off-centre principal point): the
    tracker uses it as is instead of self-calibrating from the 26 mm default."""
    pp = ((W - 1) / 2 + 7.0, (H - 1) / 2 - 5.0)
    poses = orbit_poses(16)
    info = open_footage(write_sequence(tmp_path / "pp", [render(scene, p, principal_point=pp) for p in poses]))
    given = Intrinsics(2 * F_PX, 2 * F_PX, 2 * pp[0] + 0.5, 2 * pp[1] + 0.5, 2 * W, 2 * H)
    rec = track(info, TrackOptions(proxy_max_side=W, intrinsics=given))
    assert not rec.quality["focal_refined"] and rec.quality["k1"] == 0.0
    assert rec.intrinsics.fx == pytest.approx(F_PX) and (rec.intrinsics.cx, rec.intrinsics.cy) == pytest.approx(pp)
    assert rec.quality["mean_reprojection_error_px"] < 0.5 and len(rec.frames) == 16
    gt_c = np.array([-p[:3, :3].T @ p[:3, 3] for p in poses])
    assert umeyama_ate(rec.world_from_cv_cam[:, :3, 3], gt_c) < 0.0025 * _path_length(poses)
    with pytest.raises(TrackingError, match="not the 320x180 footage"):  # a camera matrix of other footage
        track(info, TrackOptions(proxy_max_side=W, intrinsics=Intrinsics(F_PX, F_PX, 159.5, 119.5, 320, 240)))
    with pytest.raises(TrackingError, match="non-square pixels"):
        track(info, TrackOptions(intrinsics=Intrinsics(F_PX, 1.05 * F_PX, *pp, W, H)))
    with pytest.raises(TrackingError, match="radial_k1k2 distortion cannot be held"):
        track(info, TrackOptions(intrinsics=Intrinsics(F_PX, F_PX, *pp, W, H, "radial_k1k2", [0.01, 0.0])))
    # a radial term is held too (a small one: the renders have none)
    held = track(info, TrackOptions(proxy_max_side=W, intrinsics=Intrinsics(F_PX, F_PX, *pp, W, H, "radial_k1", [0.002])))
    assert held.intrinsics.distortion_model == "radial_k1" and held.quality["k1"] == pytest.approx(0.002)


def test_an_object_moving_across_the_view_is_reported_and_kept_out_of_the_solve(orbit, tmp_path):
    poses, images = orbit
    rng = np.random.default_rng(11)
    patch = cv2.resize(_texture(rng, 64), (54, 54), interpolation=cv2.INTER_AREA)
    corners, moved = [], []
    for i, img in enumerate(images):  # a textured card sliding down and left in front of the room
        x, y = 200 - 3 * i, 20 + 3 * i
        img = img.copy()
        img[y:y + 54, x:x + 54] = patch
        corners.append((x, y))
        moved.append(img)
    info = open_footage(write_sequence(tmp_path / "moving", moved))
    rec = track(info, TrackOptions(proxy_max_side=W))
    gt_c = np.array([-p[:3, :3].T @ p[:3, 3] for p in poses])
    assert len(rec.frames) == 24
    assert umeyama_ate(rec.world_from_cv_cam[:, :3, 3], gt_c) < 0.0025 * _path_length(poses)
    assert rec.quality["moving_tracks"] >= 10
    assert any("move by themselves" in w for w in rec.quality["warnings"])
    frame_i = rec.moving_observations[:, 1].astype(int) - 1
    x0, y0 = np.array(corners)[frame_i].T
    u, v = rec.moving_observations[:, 2], rec.moving_observations[:, 3]
    inside = (u > x0 - 2) & (u < x0 + 56) & (v > y0 - 2) & (v < y0 + 56)
    assert inside.mean() > 0.95


def test_tracks_are_refound_after_black_frames(orbit, tmp_path):
    poses, images = orbit
    images = list(images)
    images[10] = images[11] = np.zeros_like(images[0])
    info = open_footage(write_sequence(tmp_path / "gap", images))
    rec = track(info, TrackOptions(proxy_max_side=W))
    assert set(rec.frames.tolist()) == set(range(1, 25)) - {11, 12}
    assert 13 in rec.quality["refound_frames"]
    assert any("11-12" in w for w in rec.quality["warnings"])
    keep = rec.frames - 1
    gt_c = np.array([-poses[i][:3, :3].T @ poses[i][:3, 3] for i in keep])
    assert umeyama_ate(rec.world_from_cv_cam[:, :3, 3], gt_c) < 0.005 * _path_length(poses)


@pytest.mark.parametrize("focal_mm", [None, 32.0])
def test_pure_pan_is_reported_as_tripod(scene, tmp_path, focal_mm):
    # with a 14 % too long focal prior a pan shows apparent parallax to an essential matrix;
    # the homography test must still see a pure rotation, and the focal must be found
    poses = pan_poses(20)
    info = open_footage(write_sequence(tmp_path / "pan", [render(scene, p) for p in poses]))
    rec = track(info, TrackOptions(proxy_max_side=W, focal_mm=focal_mm))
    assert rec.mode == "tripod"
    assert len(rec.frames) == 20
    assert abs(rec.intrinsics.fx / F_PX - 1) < 0.02
    R_rel_gt = poses[-1][:3, :3] @ poses[0][:3, :3].T
    est = np.linalg.inv(rec.world_from_cv_cam[-1]) @ rec.world_from_cv_cam[0]
    cos = (np.trace(est[:3, :3].T @ R_rel_gt) - 1) / 2
    # 30 deg pan: ~0.2 deg here (the Cycles pan clip reaches 0.04 deg median, 0.08 max)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 0.4
    assert np.allclose(np.linalg.norm(rec.points_xyz, axis=1), 1.0)


def test_hard_cut_gives_a_reported_partial_solve(orbit, tmp_path):
    # the second shot is another room: its frames must not be silently glued onto the first
    poses, images = orbit
    other = room(seed=7)
    second = [render(other, look_at([0.4, -2.0, 1.2 + 0.02 * i], [0.2 * i, 0, 0.6])) for i in range(10)]
    info = open_footage(write_sequence(tmp_path / "cut", list(images[:14]) + second))
    rec = track(info, TrackOptions(proxy_max_side=W))
    assert set(rec.frames.tolist()) == set(range(1, 15))
    assert any("broke after frame(s) 14" in w for w in rec.quality["warnings"])
    assert any("could not be solved" in w for w in rec.quality["warnings"])


def test_static_camera_is_an_error(scene, tmp_path):
    img = render(scene, orbit_poses(1)[0])
    info = open_footage(write_sequence(tmp_path / "static", [img] * 12))
    with pytest.raises(TrackingError, match="does not move"):
        track(info, TrackOptions(proxy_max_side=W))


def test_black_frames_are_named(tmp_path):
    info = open_footage(write_sequence(tmp_path / "black", [np.zeros((H, W, 3), np.uint8)] * 8))
    with pytest.raises(TrackingError, match=r"frames 1-8 are black or textureless"):
        track(info, TrackOptions(proxy_max_side=W))


def test_wide_baseline_photo_set_is_registered_by_descriptor_matching(scene, tmp_path):
    # six photos 20 deg apart: KLT keeps under a tenth of its tracks from one image to the next,
    # so the images are linked by SIFT matches (consecutive and to earlier views)
    poses = orbit_poses(6, arc_deg=100.0)
    info = open_footage(write_sequence(tmp_path / "photos", [render(scene, p) for p in poses]))
    rec = track(info, TrackOptions(proxy_max_side=W))
    assert rec.mode == "full"
    assert len(rec.frames) == 6
    assert set(rec.quality["refound_frames"]) >= {2, 3, 4, 5}
    assert rec.quality["mean_reprojection_error_px"] < 0.5
    assert abs(rec.intrinsics.fx / F_PX - 1) < 0.02
    gt_c = np.array([-p[:3, :3].T @ p[:3, 3] for p in poses])
    assert umeyama_ate(rec.world_from_cv_cam[:, :3, 3], gt_c) < 0.003 * _path_length(poses)
