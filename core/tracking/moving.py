"""Tracks that move independently of the camera (a person, a pushed object, a door).

A static scene point's track is explained by one 3D point seen through the solved cameras. The
mapper drops tracks that are not; among them, those that are long, smooth (KLT followed them
frame to frame) and badly explained by *any* static point, and that move together with other such
tracks nearby in the image, are on something that moved. Isolated ones are KLT failures.
"""
from __future__ import annotations

import numpy as np

from .bundle import CameraModel
from .observations import Observations


def moving_tracks(obs: Observations, poses: dict, cam: CameraModel, explained: np.ndarray, *,
                  min_frames: int = 8, min_error_px: float = 3.0, min_group: int = 10,
                  radius_frac: float = 0.1, max_candidates: int = 4000) -> np.ndarray:
    """Ids of the tracks on independently moving things.

    poses: frame → (R, t) cam_from_world of the registered frames (6-DoF solve; camera centres must
    move, a rotation-only solve cannot tell); explained: bool per track id, True where the solve has
    a static point for the track. A track is moving when its best static point (multi-view DLT over
    its registered observations) still misses them by min_error_px (median, tracking pixels), and in
    most of its frames at least min_group − 1 other such tracks lie within radius_frac of the image's
    long side and move alike. Motion along the camera's own direction of travel looks like a static
    point at another depth (the classic ambiguity) and is only found where the camera turns.
    """
    frames = np.array(sorted(poses))
    rows = np.flatnonzero(np.isin(obs.frame, frames) & ~explained[obs.track])
    if not len(rows):
        return np.zeros(0, np.int64)
    counts = np.bincount(obs.track[rows], minlength=obs.n_tracks)
    candidates = np.flatnonzero(counts >= min_frames)[:max_candidates]
    if len(candidates) < min_group:
        return np.zeros(0, np.int64)
    rows = rows[np.isin(obs.track[rows], candidates)]
    rows = rows[np.argsort(obs.track[rows], kind="stable")]
    tracks = obs.track[rows]
    starts = np.flatnonzero(np.r_[True, tracks[1:] != tracks[:-1]])
    ends = np.r_[starts[1:], len(rows)]
    xy = cam.undistort(obs.xy[rows])
    K = cam.K
    P = {int(f): K @ np.hstack([poses[f][0], np.asarray(poses[f][1]).reshape(3, 1)]) for f in frames.tolist()}
    dynamic = []
    for s, e in zip(starts.tolist(), ends.tolist()):
        Ps = np.stack([P[int(f)] for f in obs.frame[rows[s:e]]])
        if _static_error_px(Ps, xy[s:e]) > min_error_px:
            dynamic.append(int(tracks[s]))
    if len(dynamic) < min_group:
        return np.zeros(0, np.int64)
    found = _coherent(obs, np.array(dynamic), frames, radius_frac * max(cam.width, cam.height, 1), min_group)
    return found if len(found) >= min_group else np.zeros(0, np.int64)  # a moving thing carries a group


def _static_error_px(P: np.ndarray, xy: np.ndarray) -> float:
    """Median reprojection error of the best single 3D point (DLT) for one track; inf if behind."""
    A = np.concatenate([xy[:, 0, None] * P[:, 2] - P[:, 0], xy[:, 1, None] * P[:, 2] - P[:, 1]])
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    X = np.linalg.svd(A, full_matrices=False)[2][-1]  # not the (2n)² U of a long track
    proj = P @ X
    if np.any(proj[:, 2] * np.sign(X[3] or 1.0) <= 0):
        return float("inf")  # no point in front of every camera explains it
    uv = proj[:, :2] / proj[:, 2:3]
    return float(np.median(np.linalg.norm(uv - xy, axis=1)))


def _coherent(obs: Observations, dynamic: np.ndarray, frames: np.ndarray, radius_px: float, min_group: int,
              flow_tolerance_px: float = 2.0, min_aspect: float = 0.3) -> np.ndarray:
    """The dynamic tracks that, in at least half of their frames, have min_group − 1 dynamic neighbours
    moving alike: within radius_px in the image and within flow_tolerance_px in frame-to-frame motion
    (a lone bad track next to a moving object moves like the background, not like the object), and
    spread over an area, not along a line: tracks sliding along a thin edge (a table leg, the aperture
    problem) agree with each other too, but their group is min_aspect times as wide as it is long or less."""
    rows = np.flatnonzero(np.isin(obs.track, dynamic) & np.isin(obs.frame, frames))
    rows = rows[np.lexsort((obs.frame[rows], obs.track[rows]))]
    track, frame = obs.track[rows], obs.frame[rows]
    follows = np.r_[False, (track[1:] == track[:-1]) & (frame[1:] == frame[:-1] + 1)]
    flow = np.zeros((len(rows), 2))
    flow[follows] = obs.xy[rows[1:]][follows[1:]] - obs.xy[rows[:-1]][follows[1:]]
    features = np.column_stack([obs.xy[rows], flow * (radius_px / flow_tolerance_px)])
    grouped = np.zeros(len(rows), bool)
    for f in np.unique(frame[follows]).tolist():
        sel = np.flatnonzero((frame == f) & follows)
        if len(sel) < min_group:
            continue
        xy = obs.xy[rows[sel]]
        for i, nb in enumerate(_within(features[sel], radius_px)):
            if len(nb) >= min_group:  # the track itself plus min_group − 1 others
                spread = np.linalg.svd(xy[nb] - xy[nb].mean(axis=0), compute_uv=False)
                grouped[sel[i]] = spread[1] >= min_aspect * spread[0]
    share = (np.bincount(track, grouped, obs.n_tracks)[dynamic]
             / np.maximum(np.bincount(track[follows], minlength=obs.n_tracks)[dynamic], 1))
    return np.sort(dynamic[share >= 0.5])


def _within(points: np.ndarray, radius: float, chunk: int = 256) -> list[np.ndarray]:
    """Indices of the points within radius of each point (itself included), by brute force in chunks.

    A frame holds a few dozen such tracks (at most max_candidates): cheaper than importing a k-d tree
    (scipy.spatial: 0.25 s on every clip)."""
    out = []
    for lo in range(0, len(points), chunk):
        d2 = ((points[lo:lo + chunk, None, :] - points[None, :, :]) ** 2).sum(axis=2)
        out.extend(np.flatnonzero(row) for row in d2 <= radius * radius)
    return out
