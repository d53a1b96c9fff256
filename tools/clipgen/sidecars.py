"""Phone sidecars simulated from a generated clip's exact ground truth.

From a clip folder (ground_truth.json, depth/%04d.npy) this writes what a phone app would have recorded
beside the video, with the phone's own errors:
  stray/        a Stray Scanner folder: rgb.mp4 (the clip), odometry.csv (ARKit poses with drift + jitter,
                one per frame, on the phone's clock), camera_matrix.csv, imu.csv (CoreMotion raw: device
                axes, g units, gravity-direction sign, noise + bias), depth/ (256×192 PNG mm with noise)
                and confidence/ (2, 1 near depth edges, 0 at jumps and where nothing was measured);
  poses.csv     generic 60 Hz poses (ARKit convention) starting `pose_late_s` after the video, so matching
                the starts gives a wrong offset;
  imu.csv       a generic 200 Hz IMU in OpenCV camera axes, m/s², specific force, with gravity columns,
                timestamps in ns on its own clock;
  truth.json    the phone world's transform from the clip world, every clock offset and noise setting.
The phone world is ARKit's: metres, +Y up, origin and yaw arbitrary.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from core.camera import opencv_from_blender_cam
from core.sidecars import CAM_FROM_IMU

G = 9.80665
DEPTH_SIZE = (256, 192)


@dataclass
class PhoneNoise:
    """The phone's tracking and sensor errors (defaults: a decent ARKit session)."""

    drift_m_per_s: float = 0.01  # position drift speed (random direction)
    yaw_drift_deg_per_s: float = 0.2  # VIO keeps gravity; only heading drifts
    jitter_m: float = 0.001
    jitter_deg: float = 0.05
    stray_offset_s: float = 8412.3125  # phone uptime at the first video frame
    pose_late_s: float = 0.1  # the generic pose file starts this long after the video
    pose_offset_s: float = 93.75  # clock of the generic pose file at the first video frame
    imu_offset_s: float = 17.5  # clock of the generic IMU at the first video frame
    accel_noise_m_s2: float = 0.03
    accel_bias_m_s2: float = 0.02
    gyro_noise_rad_s: float = 0.003
    gyro_bias_rad_s: float = 0.002
    depth_noise_m: float = 0.003
    depth_noise_rel: float = 0.003


def phone_world_from_clip_world(yaw_rad: float, origin_clip: np.ndarray) -> np.ndarray:
    """ARKit world (Y up) from the clip's Z-up world: origin at `origin_clip`, turned by `yaw_rad` about up."""
    z_up_to_y_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    yaw = Rotation.from_rotvec([0.0, yaw_rad, 0.0]).as_matrix()
    m = np.eye(4)
    m[:3, :3] = yaw @ z_up_to_y_up
    m[:3, 3] = -m[:3, :3] @ origin_clip
    return m


class TruePath:
    """The camera's true motion in the phone world, smooth between frames (C² splines)."""

    def __init__(self, frame_times_s: np.ndarray, world_from_blender_cam: np.ndarray):
        self.t = frame_times_s
        self.pos = CubicSpline(frame_times_s, world_from_blender_cam[:, :3, 3])
        self.rot = RotationSpline(frame_times_s, Rotation.from_matrix(world_from_blender_cam[:, :3, :3]))

    def poses(self, t: np.ndarray) -> np.ndarray:
        """world_from_cam (ARKit/Blender camera convention) at times t."""
        m = np.tile(np.eye(4), (len(t), 1, 1))
        m[:, :3, :3] = self.rot(t).as_matrix()
        m[:, :3, 3] = self.pos(t)
        return m

    def imu(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(specific force, body rate) in OpenCV camera axes at times t; ARKit's world has −Y gravity."""
        world_from_cv = opencv_from_blender_cam(self.poses(t))[:, :3, :3]
        force_world = self.pos(t, 2) + np.array([0.0, G, 0.0])
        force = np.einsum("nji,nj->ni", world_from_cv, force_world)
        h = 1e-4
        a = opencv_from_blender_cam(self.poses(np.clip(t - h, self.t[0], self.t[-1])))[:, :3, :3]
        b = opencv_from_blender_cam(self.poses(np.clip(t + h, self.t[0], self.t[-1])))[:, :3, :3]
        span = np.clip(t + h, self.t[0], self.t[-1]) - np.clip(t - h, self.t[0], self.t[-1])
        rate = Rotation.from_matrix(np.einsum("nji,njk->nik", a, b)).as_rotvec() / span[:, None]
        return force, rate


def drifted(poses: np.ndarray, t: np.ndarray, noise: PhoneNoise, rng: np.random.Generator) -> np.ndarray:
    """Phone estimates: heading and position drift growing with time, plus per-pose jitter."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    yaw_sign = rng.choice([-1.0, 1.0])
    out = poses.copy()
    c0 = poses[0, :3, 3]
    for k, tk in enumerate(t - t[0]):
        drift = np.eye(4)
        drift[:3, :3] = Rotation.from_rotvec([0.0, yaw_sign * np.radians(noise.yaw_drift_deg_per_s) * tk, 0]).as_matrix()
        drift[:3, 3] = c0 - drift[:3, :3] @ c0 + noise.drift_m_per_s * tk * direction
        jitter = np.eye(4)
        jitter[:3, :3] = Rotation.from_rotvec(rng.normal(scale=np.radians(noise.jitter_deg), size=3)).as_matrix()
        out[k] = drift @ poses[k] @ jitter
        out[k, :3, 3] += rng.normal(scale=noise.jitter_m, size=3)
    return out


def _pose_rows(t: np.ndarray, poses: np.ndarray) -> list[list[float]]:
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    return [[tk, *p[:3, 3], *q] for tk, p, q in zip(t, poses, quat)]


def _depth_png(depth: np.ndarray, noise: PhoneNoise, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(uint16 mm, uint8 confidence) at DEPTH_SIZE from a float metric depth map (inf = no hit)."""
    h, w = depth.shape
    sx, sy = DEPTH_SIZE[0] / w, DEPTH_SIZE[1] / h
    # nearest source pixel of each depth pixel centre, matching the per-axis scaled intrinsics
    map_x = np.tile(((np.arange(DEPTH_SIZE[0]) + 0.5) / sx - 0.5).astype(np.float32), (DEPTH_SIZE[1], 1))
    map_y = np.tile(((np.arange(DEPTH_SIZE[1]) + 0.5) / sy - 0.5).astype(np.float32)[:, None], (1, DEPTH_SIZE[0]))
    d = cv2.remap(np.where(np.isfinite(depth), depth, 0.0).astype(np.float32), np.rint(map_x), np.rint(map_y),
                  cv2.INTER_NEAREST)
    valid = (d > 0) & (d < 65.0)
    noisy = d + rng.normal(size=d.shape) * (noise.depth_noise_m + noise.depth_noise_rel * d)
    mm = np.where(valid, np.clip(np.rint(noisy * 1000.0), 1, 65535), 0).astype(np.uint16)
    span = cv2.dilate(d, np.ones((3, 3))) - cv2.erode(np.where(valid, d, 1e3).astype(np.float32), np.ones((3, 3)))
    conf = np.full(d.shape, 2, np.uint8)
    conf[span > 0.05] = 1
    conf[(span > 0.2) | ~valid] = 0
    return mm, conf


def write_sidecars(clip_dir, out_dir, seed: int = 0, noise: PhoneNoise | None = None,
                   frames: int | None = None) -> dict:
    """Write stray/, poses.csv, imu.csv and truth.json for `clip_dir` into `out_dir`; returns the truth.

    frames: keep only the first N frames' depth maps (small fixtures); poses and IMU cover the whole clip."""
    noise = noise or PhoneNoise()
    rng = np.random.default_rng(seed)
    clip_dir, out_dir = Path(clip_dir), Path(out_dir)
    gt = json.loads((clip_dir / "ground_truth.json").read_text())
    fps, n = float(gt["fps"]), int(gt["frame_count"])
    t_video = np.arange(n) / fps
    clip_poses = np.array([f["world_from_cam"] for f in gt["frames"]], float)
    phone_from_clip = phone_world_from_clip_world(rng.uniform(-np.pi, np.pi), clip_poses[0, :3, 3])
    path = TruePath(t_video, phone_from_clip @ clip_poses)

    stray = out_dir / "stray"
    for sub in ("depth", "confidence"):
        (stray / sub).mkdir(parents=True, exist_ok=True)
    shutil.copyfile(clip_dir / gt["video"], stray / "rgb.mp4")
    intr = gt["intrinsics"]
    k = [[intr["fx"], 0.0, intr["cx"]], [0.0, intr["fy"], intr["cy"]], [0.0, 0.0, 1.0]]
    (stray / "camera_matrix.csv").write_text("\n".join(",".join(f"{v:.10g}" for v in row) for row in k) + "\n")

    phone = drifted(path.poses(t_video), t_video, noise, rng)
    stamps = t_video + noise.stray_offset_s
    lines = ["timestamp, frame, x, y, z, qx, qy, qz, qw, fx, fy, cx, cy"]
    for i, row in enumerate(_pose_rows(stamps, phone)):
        lines.append(", ".join([f"{row[0]:.6f}", f"{i:06d}", *(f"{v:.7f}" for v in row[1:]),
                                *(f"{intr[c]:.6f}" for c in ("fx", "fy", "cx", "cy"))]))
    (stray / "odometry.csv").write_text("\n".join(lines) + "\n")

    t_imu = np.arange(t_video[0], t_video[-1], 1.0 / 100.0)
    force, rate = path.imu(t_imu)
    dev_from_cv = CAM_FROM_IMU["ios_device"].T
    acc_bias, gyro_bias = rng.normal(scale=noise.accel_bias_m_s2, size=3), rng.normal(scale=noise.gyro_bias_rad_s, size=3)
    acc = (force @ dev_from_cv.T) + acc_bias + rng.normal(scale=noise.accel_noise_m_s2, size=force.shape)
    gyro = (rate @ dev_from_cv.T) + gyro_bias + rng.normal(scale=noise.gyro_noise_rad_s, size=rate.shape)
    lines = ["timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z"]
    for tk, a, w in zip(t_imu + noise.stray_offset_s, -acc / G, gyro):  # CoreMotion: g units, gravity-direction sign
        lines.append(", ".join([f"{tk:.6f}", *(f"{v:.6f}" for v in a), *(f"{v:.6f}" for v in w)]))
    (stray / "imu.csv").write_text("\n".join(lines) + "\n")

    for i in range(n if frames is None else min(frames, n)):
        depth = np.load(clip_dir / (gt["passes"]["depth"] % (i + 1)))
        mm, conf = _depth_png(depth, noise, rng)
        cv2.imwrite(str(stray / "depth" / f"{i:06d}.png"), mm)
        cv2.imwrite(str(stray / "confidence" / f"{i:06d}.png"), conf)

    t_pose = np.arange(t_video[0] + noise.pose_late_s, t_video[-1], 1.0 / 60.0)
    generic = drifted(path.poses(t_pose), t_pose, noise, rng)
    lines = ["time,pos_x,pos_y,pos_z,qw,qx,qy,qz"]
    for row in _pose_rows(t_pose + noise.pose_offset_s, generic):
        lines.append(",".join([f"{row[0]:.6f}", *(f"{v:.7f}" for v in row[1:4]), f"{row[7]:.7f}",
                               *(f"{v:.7f}" for v in row[4:7])]))
    (out_dir / "poses.csv").write_text("\n".join(lines) + "\n")

    t_imu2 = np.arange(t_video[0], t_video[-1], 1.0 / 200.0)
    force2, rate2 = path.imu(t_imu2)
    acc2 = force2 + acc_bias + rng.normal(scale=noise.accel_noise_m_s2, size=force2.shape)
    gyro2 = rate2 + gyro_bias + rng.normal(scale=noise.gyro_noise_rad_s, size=rate2.shape)
    world_from_cv = opencv_from_blender_cam(path.poses(t_imu2))[:, :3, :3]
    gravity_up = np.einsum("nji,j->ni", world_from_cv, np.array([0.0, G, 0.0]))  # Android sign: points up
    lines = ["time_ns,acc_x,acc_y,acc_z,gyro_x,gyro_y,gyro_z,gravity_x,gravity_y,gravity_z"]
    for tk, a, w, g in zip(t_imu2 + noise.imu_offset_s, acc2, gyro2, gravity_up):
        lines.append(",".join([f"{int(round(tk * 1e9))}", *(f"{v:.5f}" for v in a), *(f"{v:.6f}" for v in w),
                               *(f"{v:.5f}" for v in g)]))
    (out_dir / "imu.csv").write_text("\n".join(lines) + "\n")

    truth = {"clip": str(clip_dir), "seed": seed, "noise": asdict(noise), "fps": fps, "frame_count": n,
             "phone_world_from_clip_world": phone_from_clip.tolist(), "down_phone_world": [0.0, -1.0, 0.0],
             "stray_offset_s": noise.stray_offset_s, "pose_offset_s": noise.pose_offset_s,
             "imu_offset_s": noise.imu_offset_s, "pose_convention": "arkit", "imu_frame": "opencv_camera"}
    (out_dir / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    return truth
