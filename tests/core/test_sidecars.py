"""Sidecar import: Stray Scanner folders, generic IMU and pose files, and every kind of bad input.

The fixture (tests/data/sidecars/orbit_320, written by tools/make_sidecar_fixture.py from the orbit_320 clip)
carries truth.json: the phone world's transform from the clip world and each file's clock offset.
"""
from __future__ import annotations

from dataclasses import replace

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.camera import opencv_from_blender_cam
from core.errors import SidecarError
from core.sidecars import (CAM_FROM_IMU, capture_folder_of, is_capture_folder, load_capture, load_imu_csv,
                           load_pose_file, load_sidecar)

DATA = Path(__file__).resolve().parents[1] / "data"
FIXTURE = DATA / "sidecars" / "orbit_320"
CLIP_GT = DATA / "clips" / "orbit_320" / "ground_truth.json"


@pytest.fixture(scope="module")
def truth() -> dict:
    return json.loads((FIXTURE / "truth.json").read_text())


@pytest.fixture(scope="module")
def clip_cv_poses() -> np.ndarray:
    gt = json.loads(CLIP_GT.read_text())
    return opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))


def _write(tmp_path: Path, name: str, lines: list[str]) -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_stray_capture_loads_poses_imu_and_depth(truth, clip_cv_poses):
    assert is_capture_folder(FIXTURE / "stray") and not is_capture_folder(FIXTURE)
    cap = load_capture(FIXTURE / "stray")
    assert len(cap.track) == 40 and list(cap.track.frame_numbers) == list(range(40))
    np.testing.assert_allclose(cap.track.timestamps_s[0], truth["stray_offset_s"], atol=1e-6)
    # poses are OpenCV cameras: mapped back to the clip world they match the ground truth up to drift (cm)
    clip_from_phone = np.linalg.inv(np.array(truth["phone_world_from_clip_world"]))
    ours = clip_from_phone @ cap.track.world_from_cam
    assert np.abs(ours[:, :3, 3] - clip_cv_poses[:, :3, 3]).max() < 0.03
    optical_axis_cos = np.einsum("ni,ni->n", ours[:, :3, 2], clip_cv_poses[:, :3, 2])
    assert optical_axis_cos.min() > np.cos(np.radians(1.0))
    assert cap.intrinsics.width == 320 and cap.intrinsics.fx == pytest.approx(231.111, abs=1e-3)
    assert cap.track.intrinsics is not None and cap.track.intrinsics[5].cx == pytest.approx(159.5)
    # IMU: CoreMotion raw (g, gravity-direction sign) becomes specific force in m/s²
    assert len(cap.imu) > 100
    assert np.median(np.linalg.norm(cap.imu.accel_m_s2, axis=1)) == pytest.approx(9.81, abs=0.5)
    np.testing.assert_array_equal(cap.imu.cam_from_imu, CAM_FROM_IMU["ios_device"])
    # depth: 4 maps at 256×192, intrinsics scaled per axis, metres
    assert len(cap.depth) == 4 and cap.depth.intrinsics.width == 256 and cap.depth.intrinsics.height == 192
    assert cap.depth.intrinsics.fx == pytest.approx(231.111 * 256 / 320, abs=1e-3)
    assert cap.depth.intrinsics.fy == pytest.approx(231.111 * 192 / 180, abs=1e-3)
    depth = cap.depth.depth_m(0)
    assert depth.shape == (192, 256) and 0.3 < np.nanmedian(depth) < 6.0
    conf = cap.depth.confidence(0)
    assert set(np.unique(conf)) <= {0, 1, 2} and (conf == 2).mean() > 0.5


def test_generic_imu_csv_units_and_gravity(truth):
    imu = load_imu_csv(FIXTURE / "imu.csv")  # time_ns, acc_x (m/s²), gyro_x, gravity_x (Android sign)
    assert imu.timestamps_s[0] == pytest.approx(truth["imu_offset_s"], abs=1e-6)
    assert np.median(np.diff(imu.timestamps_s)) == pytest.approx(0.005, rel=1e-3)
    assert np.linalg.norm(imu.gravity, axis=1) == pytest.approx(9.80665, abs=1e-3)
    # stored gravity points down, i.e. against the mean specific force
    assert np.einsum("ni,ni->n", imu.gravity, imu.accel_m_s2).mean() < -80.0


def test_imu_column_spellings_and_units(tmp_path):
    rows = [f"{1000 + 10 * k},{0.01 * k:.3f},-1.0,0.02,{5.0 + 0.01 * k},0.0,-3.0" for k in range(50)]
    p = _write(tmp_path, "sensorlog.csv", ["loggingSample(N),accelerometerAccelerationX(G),"
                                           "accelerometerAccelerationY(G),accelerometerAccelerationZ(G),"
                                           "gyroRotationX(deg/s),gyroRotationY(deg/s),gyroRotationZ(deg/s)"] + rows)
    with pytest.raises(SidecarError, match="no timestamp column"):
        load_imu_csv(p)
    p = _write(tmp_path, "ms.csv", ["Time (ms),AccX,AccY,AccZ,GyrX,GyrY,GyrZ"] + rows)
    imu = load_imu_csv(p)
    assert np.diff(imu.timestamps_s) == pytest.approx(0.01)  # 10 ms steps
    assert np.linalg.norm(imu.accel_m_s2[0]) == pytest.approx(9.80665 * np.hypot(1.0, 0.02), rel=1e-6)  # in g
    assert imu.gyro_rad_s[0, 0] == pytest.approx(5.0)  # below 40: rad/s
    p = _write(tmp_path, "deg.csv", ["timestamp,ax,ay,az,wx,wy,wz"] + [
        f"{0.01 * k},0,9.81,0,{90.0 + k},0,0" for k in range(50)])
    imu = load_imu_csv(p, accel_convention="apple")
    assert imu.gyro_rad_s[0, 0] == pytest.approx(np.radians(90.0))  # large rates are deg/s
    assert imu.accel_m_s2[0, 1] == pytest.approx(-9.81)  # apple sign flipped to specific force
    imu = load_imu_csv(p, time_unit="ms", gyro_unit="rad/s")
    assert imu.timestamps_s[1] == pytest.approx(1e-5) and imu.gyro_rad_s[0, 0] == pytest.approx(90.0)


def test_imu_columns_given_by_name(tmp_path):
    # a logger with its own names: nothing says which triple is the accelerometer
    rows = [f"{0.01 * k:.2f},{0.1 * k:.2f},0,0,0,-1.0,0.0,{k}" for k in range(50)]
    p = _write(tmp_path, "logger.csv", ["clock,s1,s2,s3,s4,s5,s6,n"] + rows)
    with pytest.raises(SidecarError, match="no timestamp column"):
        load_imu_csv(p)
    columns = {"time": "clock", "accel": ["s4", "s5", "s6"], "gyro": ["s1", "s2", "s3"]}
    imu = load_imu_csv(p, columns=columns)
    assert imu.timestamps_s[1] == pytest.approx(0.01)
    assert imu.accel_m_s2[0] == pytest.approx([0.0, -9.80665, 0.0])  # in g, from s5
    assert imu.gyro_rad_s[3, 0] == pytest.approx(0.3)
    assert type(load_sidecar(p, columns=columns)).__name__ == "ImuLog"  # the roles say it is an IMU log
    with pytest.raises(SidecarError, match="logger.csv: no column 'S7' \\(given for gyro"):
        load_imu_csv(p, columns={**columns, "gyro": ["s1", "s2", "S7"]})
    with pytest.raises(SidecarError, match="the accel columns given as s4, s5: name 3 columns"):
        load_imu_csv(p, columns={**columns, "accel": ["s4", "s5"]})
    with pytest.raises(SidecarError, match="the accel columns given as s4, s4, s6 name one column twice"):
        load_imu_csv(p, columns={**columns, "accel": ["s4", "s4", "s6"]})
    with pytest.raises(SidecarError, match="unknown column role quaternion \\(this file takes time, accel"):
        load_imu_csv(p, columns={**columns, "quaternion": ["s1", "s2", "s3", "n"]})


def test_pose_columns_given_by_name(tmp_path):
    track = load_pose_file(FIXTURE / "poses.csv", convention="arkit")
    rows = [[t, *m[:3, 3], *_quat_xyzw(m)] for t, m in zip(track.timestamps_s, opencv_from_blender_cam(track.world_from_cam))]
    p = _write(tmp_path, "odd.csv", ["when,east,north,height,i,j,k,real"] +
               [",".join(f"{v:.9f}" for v in r) for r in rows])
    columns = {"time": "when", "position": ["east", "north", "height"], "quaternion": ["i", "j", "k", "real"]}
    again = load_sidecar(p, convention="arkit", columns=columns)  # the roles say it is a pose file
    np.testing.assert_allclose(again.world_from_cam, track.world_from_cam, atol=1e-6)
    with pytest.raises(SidecarError, match="no column 'w'"):
        load_pose_file(p, convention="arkit", columns={**columns, "quaternion": ["i", "j", "k", "w"]})
    # a clock given as the frame column: the frame numbers must be whole
    with pytest.raises(SidecarError, match=r"odd.csv, line 2: frame number \('when'\) is [0-9.]+, not a whole number"):
        load_pose_file(p, convention="arkit", columns={**columns, "frame": "when"})


def test_pose_csv_and_json_agree(tmp_path, truth):
    track = load_pose_file(FIXTURE / "poses.csv", convention="arkit")  # qw first: order read from names
    assert len(track) > 60 and track.world_up is not None
    records = [{"timestamp": float(t), "position": m[:3, 3].tolist(),
                "orientation": dict(zip("xyzw", _quat_xyzw(m)))}
               for t, m in zip(track.timestamps_s, opencv_from_blender_cam(track.world_from_cam))]
    p = tmp_path / "poses.json"
    p.write_text(json.dumps({"convention": "opengl", "poses": records}))
    again = load_sidecar(p)
    np.testing.assert_allclose(again.world_from_cam, track.world_from_cam, atol=1e-9)
    # the same poses written as OpenCV cameras with numbered quaternions need the order named
    cv = [[t, *m[:3, 3], _quat_xyzw(m)[3], *_quat_xyzw(m)[:3]] for t, m in zip(track.timestamps_s, track.world_from_cam)]
    p = _write(tmp_path, "cv.csv", ["t,x,y,z,q0,q1,q2,q3"] + [",".join(f"{v:.9f}" for v in r) for r in cv])
    with pytest.raises(SidecarError, match="give them as the quaternion columns in x, y, z, w order"):
        load_pose_file(p, convention="opencv")  # the command line and the UI take no quat_order: say what they take
    cv_track = load_pose_file(p, convention="opencv", quat_order="wxyz")
    np.testing.assert_allclose(cv_track.world_from_cam, track.world_from_cam, atol=1e-6)
    given = load_pose_file(p, convention="opencv", columns={"quaternion": ["q1", "q2", "q3", "q0"]})
    np.testing.assert_allclose(given.world_from_cam, cv_track.world_from_cam)
    with pytest.raises(SidecarError, match="convention"):
        load_pose_file(p, quat_order="wxyz")


def _quat_xyzw(m: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(m[:3, :3]).as_quat().tolist()


def test_load_sidecar_detects_kinds():
    assert type(load_sidecar(FIXTURE / "stray")).__name__ == "Capture"
    assert type(load_sidecar(FIXTURE / "imu.csv")).__name__ == "ImuLog"
    assert type(load_sidecar(FIXTURE / "poses.csv", convention="arkit")).__name__ == "PhoneTrack"


def test_load_sidecar_kind_from_a_folder_or_a_pose_convention(tmp_path):
    """A folder is a capture whatever columns are given (they were read as a CSV: 'Is a directory'); a pose
    convention makes a header the loaders do not recognise a pose file's (it was 'an IMU log')."""
    with pytest.raises(SidecarError, match="stray is a capture folder: its columns cannot be given"):
        load_sidecar(str(FIXTURE / "stray") + "/", columns={"accel": ["a_x", "a_y", "a_z"]})
    p = _write(tmp_path, "odd.csv", ["when,east,north,height,i,j,k,real", "0.0,0,0,0,0,0,0,1", "0.1,0,0,0,0,0,0,1"])
    with pytest.raises(SidecarError, match="odd.csv: no timestamp column"):
        load_sidecar(p, convention="arkit")


def test_load_sidecar_refuses_options_the_kind_does_not_take():
    imu = load_sidecar(FIXTURE / "imu.csv", time_unit="ns", gyro_unit="rad/s")
    assert np.allclose(imu.timestamps_s, load_imu_csv(FIXTURE / "imu.csv").timestamps_s)
    with pytest.raises(SidecarError, match="imu.csv is an IMU log: its convention cannot be given"):
        load_sidecar(FIXTURE / "imu.csv", convention="arkit")
    with pytest.raises(SidecarError, match="is a pose file: its accel unit cannot be given"):
        load_sidecar(FIXTURE / "poses.csv", convention="arkit", accel_unit="g")
    with pytest.raises(SidecarError, match="is a capture folder: its time unit cannot be given"):
        load_sidecar(FIXTURE / "stray", time_unit="s")


IMU_HEADER = "timestamp,ax,ay,az,gx,gy,gz"


@pytest.mark.parametrize("rows, message", [
    (["0.00,0,9.8,0,0,0", "0.01,0,9.8,0,0,0"], "line 2: the row has 6 values"),
    (["0.00,0,9.8,0,0,0,0", "0.01,0,nan,0,0,0,0"], r"line 3: acceleration \('ay'\) is nan"),
    (["0.00,0,9.8,0,0,0,0", "0.02,0,9.8,0,0,0,0", "0.01,0,9.8,0,0,0,0"], "line 4: timestamp 0.01 goes back"),
    (["0.00,0,9.8,0,0,0,0", "0.01,0,9.8,0,0,0,0", "0.01,0,9.8,0,0,0,0"], "line 4: timestamp 0.01 repeats"),
    (["0.00,0,9.8,0,0,0,0", "0.01,0,9.8,0,x,0,0"], r"line 3: rotation rate \('gx'\) is 'x'"),
])
def test_bad_imu_rows_name_file_and_line(tmp_path, rows, message):
    p = _write(tmp_path, "imu.csv", [IMU_HEADER] + rows)
    with pytest.raises(SidecarError, match=message) as err:
        load_imu_csv(p)
    assert str(p) in str(err.value)


def test_missing_columns_and_headers(tmp_path):
    p = _write(tmp_path, "nogyro.csv", ["timestamp,ax,ay,az"] + [f"{k * 0.01},0,9.8,0" for k in range(5)])
    with pytest.raises(SidecarError, match="no gyroscope x/y/z columns"):
        load_imu_csv(p)
    p = _write(tmp_path, "noheader.csv", [f"{k * 0.01},0,9.8,0,0,0,0" for k in range(5)])
    with pytest.raises(SidecarError, match="header row"):
        load_imu_csv(p)
    p = _write(tmp_path, "noquat.csv", ["timestamp,x,y,z"] + [f"{k * 0.01},0,0,0" for k in range(5)])
    with pytest.raises(SidecarError, match="no quaternion columns"):
        load_pose_file(p, convention="arkit")
    p = _write(tmp_path, "badquat.csv", ["timestamp,x,y,z,qx,qy,qz,qw", "0,0,0,0,0,0,0,1", "0.1,0,0,0,0,0,0,3"])
    with pytest.raises(SidecarError, match="line 3: the quaternion has length 3"):
        load_pose_file(p, convention="arkit")
    with pytest.raises(SidecarError, match="file not found"):
        load_imu_csv(tmp_path / "absent.csv")


def _copy_stray(tmp_path: Path) -> Path:
    dst = tmp_path / "stray"
    shutil.copytree(FIXTURE / "stray", dst)
    return dst


def test_bad_capture_folders(tmp_path, monkeypatch):
    folder = _copy_stray(tmp_path)
    import core.footage

    real_open = core.footage.open_footage
    monkeypatch.setattr(core.footage, "open_footage", lambda path: replace(real_open(path), rotation_deg=90))
    with pytest.raises(SidecarError, match="90 deg rotation.*sensor's frame"):  # a portrait phone video
        load_capture(folder)
    monkeypatch.setattr(core.footage, "open_footage", real_open)
    cv2.imwrite(str(folder / "depth" / "000002.png"), np.full((240, 320), 1000, np.uint16))
    with pytest.raises(SidecarError, match=r"000002.png: 320x240 depth map, the others are 256x192"):
        load_capture(folder)
    cv2.imwrite(str(folder / "depth" / "000002.png"), np.full((192, 256), 100, np.uint8))
    with pytest.raises(SidecarError, match="16-bit"):
        load_capture(folder)
    shutil.copyfile(FIXTURE / "stray" / "depth" / "000002.png", folder / "depth" / "000002.png")
    shutil.copyfile(folder / "depth" / "000002.png", folder / "depth" / "000077.png")
    with pytest.raises(SidecarError, match="frame 77 has no pose"):
        load_capture(folder)
    (folder / "depth" / "000077.png").unlink()
    lines = (folder / "odometry.csv").read_text().splitlines()
    lines[10] = lines[10].replace(lines[10].split(",")[2], " nan", 1)
    (folder / "odometry.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(SidecarError, match=r"odometry.csv, line 11: position \('x'\) is nan"):
        load_capture(folder)
    (folder / "odometry.csv").unlink()
    assert not is_capture_folder(folder)
    with pytest.raises(SidecarError, match="not a capture folder"):
        load_capture(folder)


def test_the_capture_a_path_means(tmp_path):
    stray = FIXTURE / "stray"
    for path in (stray, stray / "rgb.mp4", stray / "odometry.csv", stray / "imu.csv", stray / "depth" / "000000.png",
                 stray / "confidence" / "000000.png"):
        assert capture_folder_of(path) == stray
    other = _copy_stray(tmp_path)
    shutil.copy(other / "rgb.mp4", other / "edited.mp4")
    assert capture_folder_of(other / "edited.mp4") is None  # another video kept there is footage of its own
    assert capture_folder_of(FIXTURE / "poses.csv") is None
