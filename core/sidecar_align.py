"""Time alignment of a sidecar's clock with the footage's frames, and pose interpolation at frame times.

The phone's clock is the video's plus `offset_s` (sidecar_time = frame_time + offset_s). The offset is,
in order of trust: given; read from the sidecar's own frame numbers (Stray Scanner writes one pose per
video frame); found by cross-correlating the phone's angular speed (gyro or poses) with the image
tracker's when a Reconstruction is available; else the two starts are matched.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .errors import SidecarError

#: Weakest angular-speed correlation trusted to place the sidecar in time.
MIN_SPEED_CORRELATION = 0.5


@dataclass
class Alignment:
    """Per video frame (frames are 1-based Blender numbers): where it falls in the sidecar's samples.

    sample_index: fractional index into the sidecar's samples (NaN = not matched); residual_s: distance from the
    frame's sidecar time to the nearest sample; world_from_cv_cam: interpolated phone poses (align_track only).
    """

    frames: np.ndarray
    frame_times_s: np.ndarray
    offset_s: float
    method: str  # "given" | "frame_numbers" | "rotation_speed" | "start"
    sample_index: np.ndarray
    residual_s: np.ndarray
    correlation: float | None = None
    world_from_cv_cam: list | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def sidecar_times_s(self) -> np.ndarray:
        return self.frame_times_s + self.offset_s

    @property
    def matched(self) -> np.ndarray:
        return np.isfinite(self.sample_index)

    @property
    def fraction_matched(self) -> float:
        return float(self.matched.mean()) if len(self.matched) else 0.0

    @property
    def max_residual_s(self) -> float:
        r = self.residual_s[self.matched]
        return float(r.max()) if len(r) else float("nan")

    @property
    def median_residual_s(self) -> float:
        r = self.residual_s[self.matched]
        return float(np.median(r)) if len(r) else float("nan")

    def to_report(self) -> dict:
        return {"offset_s": float(self.offset_s), "method": self.method,
                "fraction_matched": self.fraction_matched, "max_residual_ms": 1e3 * self.max_residual_s,
                "median_residual_ms": 1e3 * self.median_residual_s,
                "correlation": None if self.correlation is None else float(self.correlation),
                "warnings": list(self.warnings)}


def angular_speed_from_poses(timestamps_s, world_from_cam) -> tuple[np.ndarray, np.ndarray]:
    """(interval mid times, rad/s) between consecutive poses."""
    t = np.asarray(timestamps_s, dtype=np.float64)
    rot = np.asarray(world_from_cam, dtype=np.float64)[:, :3, :3]
    rel = np.einsum("nji,njk->nik", rot[:-1], rot[1:])  # R_k^T R_{k+1}
    angle = Rotation.from_matrix(rel).magnitude()
    return 0.5 * (t[:-1] + t[1:]), angle / np.diff(t)


def angular_speed_from_gyro(imu) -> tuple[np.ndarray, np.ndarray]:
    """(sample times, rad/s) of an ImuLog's gyroscope."""
    return np.asarray(imu.timestamps_s, float), np.linalg.norm(imu.gyro_rad_s, axis=1)


def tracker_angular_speed(rec, frame_timestamps_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(interval starts, ends, rad/s) between the tracker's consecutive registered frames (video clock)."""
    frames = np.asarray(rec.frames)
    order = np.argsort(frames)
    frames, poses = frames[order], rec.world_from_cv_cam[order]
    keep = np.flatnonzero((np.diff(frames) == 1) & (frames[1:] <= len(frame_timestamps_s)))
    t = np.asarray(frame_timestamps_s, float)
    start, end = t[frames[keep] - 1], t[frames[keep]]
    rel = np.einsum("nji,njk->nik", poses[keep, :3, :3], poses[keep + 1, :3, :3])
    return start, end, Rotation.from_matrix(rel).magnitude() / (end - start)


def align_to_frames(sidecar_timestamps, frame_timestamps_s, offset_s: float | None = None, *,
                    sidecar_frames=None, sidecar_angular_speed=None, rec=None, min_fraction: float = 0.5,
                    source: str = "sidecar") -> Alignment:
    """Match every video frame to the sidecar's samples.

    sidecar_frames: the sidecar's 0-based frame number per sample (video frame f ↔ sidecar frame f − 1).
    sidecar_angular_speed: (times_s, rad/s) in the sidecar clock, used with `rec` (a Reconstruction whose
    frames index `frame_timestamps_s`) to find the offset by cross-correlation.
    Raises SidecarError when fewer than `min_fraction` of the frames can be matched (another clip's sidecar).
    """
    ts = np.asarray(sidecar_timestamps, dtype=np.float64).reshape(-1)
    tf = np.asarray(frame_timestamps_s, dtype=np.float64).reshape(-1)
    if len(ts) < 2 or len(tf) < 1:
        raise SidecarError(f"{source}: {len(ts)} samples for {len(tf)} frames: nothing to align")
    frames = np.arange(1, len(tf) + 1)
    warnings: list[str] = []
    correlation = None
    if sidecar_frames is not None:
        return _align_by_frame_numbers(ts, tf, np.asarray(sidecar_frames, np.int64), offset_s, min_fraction, source)
    if offset_s is not None:
        method = "given"
    elif rec is not None and sidecar_angular_speed is not None:
        offset_s, correlation = _offset_from_rotation_speed(ts, tf, sidecar_angular_speed, rec, min_fraction)
        method = "rotation_speed"
        if correlation is None or correlation < MIN_SPEED_CORRELATION:
            warnings.append(f"rotation speeds correlate weakly ({correlation}); offset from the starts instead")
            offset_s, method = ts[0] - tf[0], "start"
    else:
        offset_s, method = ts[0] - tf[0], "start"
    index, residual = _match(ts, tf + offset_s)
    alignment = Alignment(frames, tf, float(offset_s), method, index, residual, correlation, None, warnings)
    _check_fraction(alignment, ts, tf, min_fraction, source)
    return alignment


def _align_by_frame_numbers(ts, tf, sidecar_frames, offset_s, min_fraction, source) -> Alignment:
    n = len(tf)
    row_of_frame = np.full(n, -1)
    inside = (sidecar_frames >= 0) & (sidecar_frames < n)
    row_of_frame[sidecar_frames[inside]] = np.flatnonzero(inside)
    have = row_of_frame >= 0
    if not have.any():
        raise SidecarError(f"{source}: none of its frame numbers ({sidecar_frames.min()}..{sidecar_frames.max()}) "
                           f"falls within the footage's {n} frames: is it from another clip?")
    method = "given" if offset_s is not None else "frame_numbers"
    if offset_s is None:
        offset_s = float(np.median(ts[row_of_frame[have]] - tf[have]))
    index = np.where(have, row_of_frame, np.nan).astype(np.float64)
    residual = np.where(have, np.abs(ts[np.maximum(row_of_frame, 0)] - (tf + offset_s)), np.nan)
    alignment = Alignment(np.arange(1, n + 1), tf, float(offset_s), method, index, residual)
    if len(sidecar_frames) > 1.1 * n + 2:
        raise SidecarError(f"{source}: {len(sidecar_frames)} frames for a {n}-frame footage: is it from another clip?")
    _check_fraction(alignment, ts, tf, min_fraction, source)
    return alignment


def _check_fraction(alignment: Alignment, ts, tf, min_fraction: float, source: str) -> None:
    if alignment.fraction_matched < min_fraction:
        raise SidecarError(
            f"{source}: only {100 * alignment.fraction_matched:.0f}% of the footage's frames fall within the sidecar "
            f"(sidecar {ts[0]:.3f}..{ts[-1]:.3f} s, footage {tf[0]:.3f}..{tf[-1]:.3f} s at offset "
            f"{alignment.offset_s:+.3f} s): is it from another clip?")


def _match(ts: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fractional sample index and nearest-sample residual of times `tau`; NaN outside the samples or in gaps."""
    dt = float(np.median(np.diff(ts)))
    tol, max_gap = 0.5 * dt, 3.0 * dt
    clipped = np.clip(tau, ts[0], ts[-1])
    hi = np.clip(np.searchsorted(ts, clipped, side="right"), 1, len(ts) - 1)
    lo = hi - 1
    gap = ts[hi] - ts[lo]
    frac = np.clip((clipped - ts[lo]) / gap, 0.0, 1.0)
    residual = np.minimum(np.abs(tau - ts[lo]), np.abs(tau - ts[hi]))
    ok = (tau >= ts[0] - tol) & (tau <= ts[-1] + tol) & ((gap <= max_gap) | (residual <= tol))
    return np.where(ok, lo + frac, np.nan), np.where(ok, residual, np.nan)


def _offset_from_rotation_speed(ts, tf, speed, rec, min_fraction) -> tuple[float, float | None]:
    """Offset maximising the correlation of the phone's and the tracker's angular speeds (coarse, then fine)."""
    s_t, s_w = (np.asarray(a, float).reshape(-1) for a in speed)
    start, end, w_track = tracker_angular_speed(rec, tf)
    if len(w_track) < 5 or np.std(w_track) < 1e-9:
        return ts[0] - tf[0], None
    # mean phone speed over each tracker interval, from the running integral of its speed
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (s_w[1:] + s_w[:-1]) * np.diff(s_t))])
    duration = tf[-1] - tf[0]
    slack = (1.0 - min_fraction) * duration
    lo, hi = s_t[0] - tf[0] - slack, s_t[-1] - tf[-1] + slack
    if hi < lo:
        return ts[0] - tf[0], None
    frame_dt = float(np.median(np.diff(tf))) if len(tf) > 1 else 1.0 / 30.0

    def score(offsets: np.ndarray) -> np.ndarray:
        a, b = start[None, :] + offsets[:, None], end[None, :] + offsets[:, None]
        valid = (a >= s_t[0]) & (b <= s_t[-1])
        phone = (np.interp(b, s_t, cum) - np.interp(a, s_t, cum)) / (b - a)
        n = valid.sum(axis=1)
        x = np.where(valid, phone, 0.0)
        y = np.where(valid, w_track[None, :], 0.0)
        mx, my = x.sum(1) / np.maximum(n, 1), y.sum(1) / np.maximum(n, 1)
        cov = (np.where(valid, (phone - mx[:, None]) * (w_track - my[:, None]), 0.0)).sum(1)
        vx = (np.where(valid, (phone - mx[:, None]) ** 2, 0.0)).sum(1)
        vy = (np.where(valid, (w_track - my[:, None]) ** 2, 0.0)).sum(1)
        r = cov / np.sqrt(np.maximum(vx * vy, 1e-30))
        return np.where(n >= max(5, min_fraction * len(w_track)), r, -np.inf)

    step = max(frame_dt / 4.0, (hi - lo) / 4000.0)
    best = lo
    for _ in range(4):  # coarse to fine
        grid = np.arange(lo, hi + step, step)
        for chunk in range(0, len(grid), 512):
            part = grid[chunk: chunk + 512]
            r = score(part)
            k = int(np.argmax(r))
            if chunk == 0 or r[k] > best_r:
                best, best_r = part[k], r[k]
        lo, hi, step = best - 2 * step, best + 2 * step, step / 8.0
        if step < 1e-4:
            break
    if not np.isfinite(best_r):
        return ts[0] - tf[0], None
    return float(best), float(best_r)


def interpolate_poses(timestamps_s, world_from_cam, alignment: Alignment) -> list:
    """Per video frame: the pose at its sidecar time (linear position, slerp rotation) or None if unmatched."""
    ts = np.asarray(timestamps_s, dtype=np.float64)
    poses = np.asarray(world_from_cam, dtype=np.float64)
    out: list = [None] * len(alignment.frames)
    idx = alignment.sample_index
    ok = np.flatnonzero(np.isfinite(idx))
    if not len(ok):
        return out
    lo = np.minimum(np.floor(idx[ok]).astype(int), len(ts) - 2)
    frac = idx[ok] - lo
    t_query = ts[lo] + frac * (ts[lo + 1] - ts[lo])
    rotations = Slerp(ts, Rotation.from_matrix(poses[:, :3, :3]))(t_query).as_matrix()
    positions = (1.0 - frac)[:, None] * poses[lo, :3, 3] + frac[:, None] * poses[lo + 1, :3, 3]
    for k, i in enumerate(ok):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rotations[k], positions[k]
        out[i] = m
    return out


def align_track(track, frame_timestamps_s, offset_s: float | None = None, rec=None, imu=None,
                min_fraction: float = 0.5) -> Alignment:
    """Align a PhoneTrack with the footage and interpolate its pose at every matched frame.

    The track's frame numbers win when it has them; else, with a Reconstruction `rec`, the angular speed of
    the IMU's gyro (if `imu`, on the same clock) or of the phone poses is correlated with the tracker's.
    """
    speed = None
    if rec is not None and offset_s is None and track.frame_numbers is None:
        speed = angular_speed_from_gyro(imu) if imu is not None else angular_speed_from_poses(
            track.timestamps_s, track.world_from_cam)
    alignment = align_to_frames(track.timestamps_s, frame_timestamps_s, offset_s,
                                sidecar_frames=track.frame_numbers if offset_s is None else None,
                                sidecar_angular_speed=speed, rec=rec, min_fraction=min_fraction,
                                source=track.source or "pose sidecar")
    alignment.world_from_cv_cam = interpolate_poses(track.timestamps_s, track.world_from_cam, alignment)
    return alignment
