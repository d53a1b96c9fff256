"""Sidecar time alignment and what it gives: gravity, metric scale, pose priors.

The "tracker" here is the clip's ground-truth cameras moved into an arbitrary world by a known
similarity (scale 1 unit = 0.37 m) with small per-frame noise, so every recovered quantity has an
exact expected value. The phone data (tests/data/sidecars/orbit_320) has drift, jitter, IMU noise and
bias, and a pose file that starts 0.1 s after the video.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.camera import Intrinsics, opencv_from_blender_cam
from core.errors import SidecarError
from core.orient import ScaleHint, orient_scene
from core.reconstruction import Reconstruction
from core.sidecar_align import align_to_frames, align_track, angular_speed_from_gyro
from core.sidecar_use import (gravity_from_imu, metric_scale_from_phone, phone_pose_prior, scale_hint_centres,
                              sidecar_gravity)
from core.sidecars import load_capture, load_imu_csv, load_pose_file

DATA = Path(__file__).resolve().parents[1] / "data"
FIXTURE = DATA / "sidecars" / "orbit_320"
M_PER_UNIT = 0.37


@pytest.fixture(scope="module")
def truth() -> dict:
    return json.loads((FIXTURE / "truth.json").read_text())


@pytest.fixture(scope="module")
def capture():
    return load_capture(FIXTURE / "stray")


@pytest.fixture(scope="module")
def frame_times(truth) -> np.ndarray:
    return np.arange(truth["frame_count"]) / truth["fps"]


@pytest.fixture(scope="module")
def tracker():
    """(Reconstruction in an arbitrary world, tracker_world_from_clip_world)."""
    gt = json.loads((DATA / "clips" / "orbit_320" / "ground_truth.json").read_text())
    clip = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))
    rng = np.random.default_rng(5)
    sim = np.eye(4)
    sim[:3, :3] = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix() / M_PER_UNIT
    sim[:3, 3] = [3.0, -1.0, 0.5]
    poses = sim @ clip
    poses[:, :3, :3] *= M_PER_UNIT
    poses[:, :3, 3] += rng.normal(scale=0.001 / M_PER_UNIT, size=(len(poses), 3))
    n = len(poses)
    rec = Reconstruction(Intrinsics.from_dict(gt["intrinsics"]), np.arange(1, n + 1), poses, np.zeros(n),
                         np.zeros(n), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 4)))
    return rec, sim


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_stray_frames_align_by_frame_number(capture, truth, frame_times):
    al = align_track(capture.track, frame_times)
    assert al.method == "frame_numbers" and al.fraction_matched == 1.0
    assert al.offset_s == pytest.approx(truth["stray_offset_s"], abs=1e-6)
    assert al.max_residual_s < 1e-5
    prior = phone_pose_prior(capture.track, al)
    assert len(prior) == 40 and all(p is not None for p in prior)
    np.testing.assert_allclose(prior[7], capture.track.world_from_cam[7], atol=1e-9)


def test_pose_offset_found_from_rotation_speed(truth, frame_times, tracker):
    track = load_pose_file(FIXTURE / "poses.csv", convention="arkit")
    naive = align_to_frames(track.timestamps_s, frame_times)
    assert naive.method == "start"
    assert naive.offset_s - truth["pose_offset_s"] == pytest.approx(0.1, abs=1e-3)  # the wrong offset
    al = align_track(track, frame_times, rec=tracker[0])
    assert al.method == "rotation_speed" and al.correlation > 0.5
    assert abs(al.offset_s - truth["pose_offset_s"]) < 0.25 / truth["fps"]  # within a quarter frame
    assert al.fraction_matched == pytest.approx(0.9, abs=0.03)  # the file starts 3 frames late
    # interpolated at the frame times, the poses agree with the 60 Hz samples around them
    first = int(np.flatnonzero(al.matched)[0])
    assert np.linalg.norm(al.world_from_cv_cam[first][:3, 3] - track.world_from_cam[0, :3, 3]) < 0.02


def test_imu_offset_found_from_gyro(truth, frame_times, tracker):
    imu = load_imu_csv(FIXTURE / "imu.csv")
    al = align_to_frames(imu.timestamps_s, frame_times, sidecar_angular_speed=angular_speed_from_gyro(imu),
                         rec=tracker[0])
    assert al.method == "rotation_speed" and al.correlation > 0.9
    assert abs(al.offset_s - truth["imu_offset_s"]) < 0.1 / truth["fps"]


def test_given_offset_and_sidecars_of_other_clips(capture, truth, frame_times):
    track = load_pose_file(FIXTURE / "poses.csv", convention="arkit")
    al = align_to_frames(track.timestamps_s, frame_times, offset_s=truth["pose_offset_s"])
    assert al.method == "given" and al.offset_s == truth["pose_offset_s"]
    with pytest.raises(SidecarError, match="another clip"):
        align_to_frames(track.timestamps_s, frame_times, offset_s=truth["pose_offset_s"] + 5.0)
    with pytest.raises(SidecarError, match="another clip"):  # a 400-frame footage for a 40-frame capture
        align_track(capture.track, np.arange(400) / 30.0)
    with pytest.raises(SidecarError, match="another clip"):  # a 10-frame footage for a 40-frame capture
        align_track(capture.track, np.arange(10) / 30.0)


def test_gravity_from_imu_in_phone_and_tracker_worlds(capture, truth, frame_times, tracker):
    al = align_track(capture.track, frame_times)
    down = gravity_from_imu(capture.imu, al)
    assert _angle_deg(down, truth["down_phone_world"]) < 0.5
    rec, tracker_from_clip = tracker
    down_rec = gravity_from_imu(capture.imu, al, rec=rec)
    true_down = tracker_from_clip[:3, :3] @ [0.0, 0.0, -1.0]
    assert _angle_deg(down_rec, true_down) < 0.5
    # the generic IMU with a gravity column, on its own clock
    imu = load_imu_csv(FIXTURE / "imu.csv")
    al_imu = align_to_frames(imu.timestamps_s, frame_times, offset_s=truth["imu_offset_s"])
    assert _angle_deg(gravity_from_imu(imu, al_imu, rec=rec), true_down) < 0.2
    # orientation takes it as is
    orientation = orient_scene(np.zeros((0, 3)), [], rec.world_from_cv_cam, gravity=down_rec)
    assert orientation.up_source == "gravity"
    assert _angle_deg(orientation.new_from_old[:3, :3] @ true_down, [0, 0, -1]) < 0.5


def test_gravity_source_prefers_the_phone_worlds_gravity_axis(capture, truth, frame_times, tracker):
    rec, tracker_from_clip = tracker
    true_down = tracker_from_clip[:3, :3] @ [0.0, 0.0, -1.0]
    al = align_track(capture.track, frame_times)
    down, source = sidecar_gravity(capture.track, capture.imu, al, rec)
    assert source == "phone_world" and _angle_deg(down, true_down) < 0.05
    # the fixture's accelerometer has a bias the clip cannot separate from gravity: it is worse than the
    # phone's own axis, and what a world without one gets
    down_acc, source = sidecar_gravity(replace(capture.track, world_up=None), capture.imu, al, rec)
    assert source == "accelerometer" and 0.1 < _angle_deg(down_acc, true_down) < 0.5
    imu = load_imu_csv(FIXTURE / "imu.csv")
    al_imu = align_to_frames(imu.timestamps_s, frame_times, offset_s=truth["imu_offset_s"])
    assert sidecar_gravity(None, imu, al_imu, rec)[1] == "imu_gravity"
    assert sidecar_gravity(None, None, al_imu, rec) == (None, None)
    opencv_world = load_pose_file(FIXTURE / "poses.csv", convention="opencv")  # no gravity axis is known
    assert sidecar_gravity(opencv_world, None, align_track(opencv_world, frame_times), rec) == (None, None)


def test_metric_scale_from_phone_poses(capture, frame_times, tracker):
    rec, _ = tracker
    scale, residual = metric_scale_from_phone(capture.track, rec)  # matched by the Stray frame numbers
    assert scale == pytest.approx(M_PER_UNIT, rel=0.01)
    assert residual < 0.03
    al = align_track(capture.track, frame_times)
    # the same frames, matched by the alignment instead of frame numbers (the smoothing sees either clock)
    assert metric_scale_from_phone(capture.track, rec, al)[0] == pytest.approx(scale, rel=1e-6)
    hint = ScaleHint(sidecar_cam_centres_m=scale_hint_centres(capture.track, rec, al))
    orientation = orient_scene(np.zeros((0, 3)), [], rec.world_from_cv_cam, scale=hint)
    assert orientation.scale_source == "sidecar_poses"
    assert orientation.scale_m_per_unit == pytest.approx(scale, rel=1e-6)
    tripod = Reconstruction(rec.intrinsics, rec.frames, rec.world_from_cv_cam, rec.frame_error_px,
                            rec.frame_track_count, rec.points_xyz, rec.points_rgb, rec.points_error_px,
                            rec.observations, mode="tripod")
    with pytest.raises(SidecarError, match="tripod"):
        metric_scale_from_phone(capture.track, tripod)


def test_phone_poses_as_bundle_adjustment_priors(capture, truth, frame_times):
    """The refined track lands in the phone's metric world and is closer to the truth than the phone's own
    drifting poses, at metric scale (rigid alignment only: no scale is fitted to the truth)."""
    from core.footage import open_footage
    from core.sidecar_use import refine_with_phone_priors
    from core.tracking import track

    gt = json.loads((DATA / "clips" / "orbit_320" / "ground_truth.json").read_text())
    clip = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))
    rec = track(open_footage(DATA / "clips" / "orbit_320" / "clip.mp4"))
    al = align_track(capture.track, frame_times)
    refined, _, report = refine_with_phone_priors(capture.track, rec, al)
    assert report["prior_frames"] == len(rec.frames) and 0.0002 <= report["prior_std_m"] < 0.02  # the phone jitter (1 mm simulated)
    assert refined.quality["phone_priors"] == report

    def rigid_rmse(centres, frames):
        from core.camera import umeyama
        true = clip[frames - 1, :3, 3]
        m = umeyama(centres, true, with_scale=False)
        return float(np.sqrt(np.mean(np.sum((centres @ m[:3, :3].T + m[:3, 3] - true) ** 2, axis=1))))

    phone = rigid_rmse(capture.track.world_from_cam[:, :3, 3], np.arange(1, truth["frame_count"] + 1))
    ours = rigid_rmse(refined.world_from_cv_cam[:, :3, 3], refined.frames)
    assert ours < 0.9 * phone  # metric, and better than the phone alone
    # points moved with the cameras: they still reproject onto their observations
    cam_from_world = np.linalg.inv(refined.world_from_cv_cam)
    obs = refined.observations
    i = np.searchsorted(refined.frames, obs[:, 1].astype(int))
    x = np.einsum("nij,nj->ni", cam_from_world[i, :3, :3], refined.points_xyz[obs[:, 0].astype(int)]) + cam_from_world[i, :3, 3]
    uv = x[:, :2] / x[:, 2:3] * refined.intrinsics.fx + [refined.intrinsics.cx, refined.intrinsics.cy]
    assert np.median(np.linalg.norm(uv - obs[:, 2:4], axis=1)) < 0.5


def test_a_capture_fits_its_gallery_at_the_phone_scale_and_keeps_it(monkeypatch):
    """The phone's poses are metric to a fraction of a percent; a free-scale fit's implied scale is good to a
    few percent at best, and a few points can pass for an entry 20 times too small (this capture once gave such
    a fit). So the gallery is fitted once, at the phone's scale, and the scene keeps it."""
    import core.pipeline as pipeline
    from core.fitting import FittedObject

    calls = []

    def fit_gallery(points, *args, scale_known, **kwargs):
        calls.append(scale_known)
        return [FittedObject("ycbmustardbottle", np.eye(4), 0.6, 0.8, 0.001, np.arange(30))]

    monkeypatch.setattr(pipeline, "fit_gallery", fit_gallery)
    gallery = Path(__file__).resolve().parents[2] / "blend_assets" / "gallery"
    result = pipeline.run_core(FIXTURE / "stray", pipeline.ProcessOptions(gallery_dir=str(gallery)))
    assert calls == [True]
    assert result.orientation["scale"]["source"] == "sidecar_poses"
    assert abs(result.orientation["scale"]["value"] - 1.0) < 1e-4  # the phone's metres (to its own fit, a few ppm)
    assert "fitted at the sidecar_poses scale" in result.stages["gallery_fit"].reason
    centres = result.reconstruction.world_from_cv_cam[:, :3, 3]
    assert 0.2 < np.ptp(centres, axis=0).max() < 5.0  # a room-sized orbit in metres


def test_a_capture_refits_its_supports_to_the_depth_and_keeps_the_floor_at_zero():
    """Orientation re-fits the supports of this 320 px capture to the depth maps (core.depth_planes), reports
    how far each moved, and the table top ends where it truly is, 0.75 m above the floor. (The sparse floor
    was a centimetre off the LiDAR before the phone-prior refinement weighed its residuals by the footage's
    own noise; it is now about a millimetre off, so the refit moves it little.)"""
    import core.pipeline as pipeline

    result = pipeline.run_core(FIXTURE / "stray", pipeline.ProcessOptions())
    refits = {r["label"]: r for r in result.sidecar["supports_from_depth"]}
    assert {"floor", "table"} <= set(refits) and min(r["depth_points"] for r in refits.values()) > 1000
    assert all(abs(r["shift_m"]) < 0.02 for r in refits.values())  # reported, and a refit, not a jump
    floor = next(p for p in result.planes if p.label == "floor")
    assert abs(floor.offset / floor.normal[2]) < 1e-9  # still at z = 0 under the origin
    table = next(p for p in result.planes if p.label == "table")
    assert np.abs(table.polygon @ table.normal + table.offset).max() < 1e-9  # its outline moved with it
    x, y, _ = table.polygon.mean(axis=0)
    assert abs(-(table.offset + table.normal[0] * x + table.normal[1] * y) / table.normal[2] - 0.75) < 0.003


def test_phone_centres_smoothing_keeps_smooth_motion_and_cuts_jitter():
    from core.sidecar_use import smoothed_centres

    t = np.arange(300) / 30.0
    path = np.stack([0.3 * t, 0.1 * t**2, np.full_like(t, 1.4)], axis=1)  # quadratic: kept exactly
    np.testing.assert_allclose(smoothed_centres(t, path), path, atol=1e-9)
    curve = np.stack([np.cos(t), np.sin(t), 0.05 * np.sin(6.0 * t)], axis=1)  # a 1 m turn, a 5 cm bob at 1 Hz
    assert np.abs(smoothed_centres(t, curve) - curve).max() < 0.01 * 0.05  # under 1 % of the bob
    jitter = np.random.default_rng(0).normal(0.0, 0.001, path.shape)
    left = smoothed_centres(t, path + jitter) - path
    assert np.std(left[10:-10]) < 0.6 * 0.001  # a 9-sample quadratic passes about half the white noise
    sparse = np.arange(10) * 0.2  # fewer than 5 samples in every window: left as they are
    raw = np.random.default_rng(1).normal(size=(10, 3))
    np.testing.assert_array_equal(smoothed_centres(sparse, raw), raw)
