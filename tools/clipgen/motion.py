"""Camera paths for the synthetic clips: a smooth path plus seeded handheld jitter.

Every pose is `world_from_cam` in Blender's camera convention (x right, y up, looking along −Z).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

MOTIONS = ("orbit", "walk", "pan", "rotate", "shake")

#: (translation RMS m, rotation RMS rad, lowest Hz, highest Hz) of the handheld jitter.
HANDHELD = (0.006, np.radians(0.35), 0.3, 2.5)
SHAKE = (0.02, np.radians(2.0), 2.0, 9.0)


def smooth_noise(rng: np.random.Generator, t_s: np.ndarray, dims: int, low_hz: float, high_hz: float,
                 terms: int = 7) -> np.ndarray:
    """(len(t_s), dims) band-limited noise of unit RMS: sinusoids with 1/f amplitudes and random phases."""
    freqs = np.exp(rng.uniform(np.log(low_hz), np.log(high_hz), size=(terms, dims)))
    phases = rng.uniform(0.0, 2.0 * np.pi, size=(terms, dims))
    amps = 1.0 / freqs
    waves = amps[None] * np.sin(2.0 * np.pi * freqs[None] * t_s[:, None, None] + phases[None])
    return waves.sum(axis=1) / np.sqrt(0.5 * (amps**2).sum(axis=0))


def look_at(eye: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """Blender-convention world_from_cam at `eye` looking at `target` with world Z up on screen."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -forward, eye
    if roll_rad:
        m[:3, :3] = m[:3, :3] @ Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix()
    return m


def _orbit_eyes(rng, t_s, target, radius, height, rate_rad_s):
    az0 = rng.uniform(0.0, 2.0 * np.pi)
    az = az0 + rate_rad_s * t_s
    z = height + 0.05 * np.sin(2.0 * np.pi * 0.3 * t_s + rng.uniform(0, 2 * np.pi))
    return np.stack([target[0] + radius * np.cos(az), target[1] + radius * np.sin(az), z], axis=1)


def camera_path(motion: str, frames: int, fps: float, rng: np.random.Generator,
                target: np.ndarray) -> np.ndarray:
    """(frames, 4, 4) world_from_cam of a phone held ~1.2–1.6 m high, aimed at `target`.

    orbit/shake arc around the target; walk translates forward and sideways; pan and rotate keep
    the camera centre exactly fixed (tripod) and only turn it.
    """
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; expected one of {MOTIONS}")
    target = np.asarray(target, float)
    t_s = np.arange(frames) / fps
    duration = max(t_s[-1], 1e-6)
    s = t_s / duration
    height = rng.uniform(1.25, 1.5)
    sign = rng.choice([-1.0, 1.0])
    jitter = SHAKE if motion == "shake" else HANDHELD
    trans_rms, rot_rms, low_hz, high_hz = jitter
    aim = target + 0.04 * smooth_noise(rng, t_s, 3, 0.1, 0.6) * [1.0, 1.0, 0.5]
    roll = np.zeros(frames)
    if motion in ("orbit", "shake"):
        rate = sign * np.radians(min(25.0, 90.0 / duration))
        eyes = _orbit_eyes(rng, t_s, target, rng.uniform(1.3, 1.6), height, rate)
    elif motion == "walk":
        az = rng.uniform(0.0, 2.0 * np.pi)
        start = target[:2] + 2.2 * np.array([np.cos(az), np.sin(az)])
        fwd = (target[:2] - start) / np.linalg.norm(target[:2] - start)
        side = np.array([-fwd[1], fwd[0]])
        along = min(0.3 * duration, 0.8) * s
        across = sign * min(0.3 * duration, 0.8) * (s - 0.5)
        xy = start + along[:, None] * fwd + across[:, None] * side
        bob = 0.015 * np.sin(2.0 * np.pi * 1.8 * t_s)
        eyes = np.column_stack([xy, height + bob])
    else:  # pan / rotate: fixed centre
        az = rng.uniform(0.0, 2.0 * np.pi)
        radius = rng.uniform(1.5, 1.8)
        eye = np.array([target[0] + radius * np.cos(az), target[1] + radius * np.sin(az), height])
        eyes = np.repeat(eye[None], frames, axis=0)
        sweep = np.radians(min(16.0, 12.0 * duration))
        yaw = sign * sweep * (2.0 * s - 1.0)
        pitch = np.zeros(frames)
        if motion == "rotate":
            pitch = np.radians(min(7.0, 6.0 * duration)) * np.sin(np.pi * s + rng.uniform(0, np.pi))
            roll = np.radians(min(12.0, 10.0 * duration)) * np.sin(2.0 * np.pi * s * 0.75)
        base_fwd = target - eye
        base_az = np.arctan2(base_fwd[1], base_fwd[0])
        base_el = np.arctan2(base_fwd[2], np.linalg.norm(base_fwd[:2]))
        aim = np.stack([
            eye[0] + np.cos(base_el + pitch) * np.cos(base_az + yaw),
            eye[1] + np.cos(base_el + pitch) * np.sin(base_az + yaw),
            eye[2] + np.sin(base_el + pitch),
        ], axis=1)
        trans_rms = 0.0  # a tripod: the centre never moves
    shake_t = trans_rms * smooth_noise(rng, t_s, 3, low_hz, high_hz)
    shake_r = rot_rms * smooth_noise(rng, t_s, 3, low_hz, high_hz)
    poses = np.empty((frames, 4, 4))
    for i in range(frames):
        m = look_at(eyes[i], aim[i], roll[i])
        m[:3, :3] = m[:3, :3] @ Rotation.from_rotvec(shake_r[i]).as_matrix()
        m[:3, 3] += shake_t[i]
        poses[i] = m
    return poses
