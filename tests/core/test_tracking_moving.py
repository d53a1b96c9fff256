"""Independently moving tracks, on exact synthetic cameras: a box pushed across a static scene."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.tracking.bundle import CameraModel
from core.tracking.moving import moving_tracks
from core.tracking.observations import Observations

CAM = CameraModel(700.0, 479.5, 269.5, 0.0, 960, 540)


def _cameras(n_frames=40, step_deg=0.75, radius=6.5):
    poses = {}
    for i in range(n_frames):
        a = np.radians(step_deg * i)
        R = Rotation.from_euler("y", -a).as_matrix()
        centre = np.array([radius * np.sin(a), 0.0, radius - radius * np.cos(a)])
        poses[i + 1] = (R, -R @ centre)
    return poses


def _observations(poses, static, moving, velocity, rng, noise_px=0.3, glitches=0):
    """Tracks of static points, of points moving by `velocity` per frame, and a few lone bad tracks."""
    ids, frames, xy = [], [], []
    n_s = len(static)
    for f, (R, t) in poses.items():
        pts = np.vstack([static, moving + velocity * (f - 1)])
        uv = CAM.project(np.broadcast_to(R, (len(pts), 3, 3)), np.broadcast_to(t, (len(pts), 3)), pts)
        uv = uv + rng.normal(0, noise_px, uv.shape)
        ok = np.isfinite(uv).all(1)
        ids.append(np.flatnonzero(ok))
        frames.append(np.full(ok.sum(), f))
        xy.append(uv[ok])
    ids, frames, xy = np.concatenate(ids), np.concatenate(frames), np.concatenate(xy)
    if glitches:  # static tracks that KLT lost and re-attached elsewhere halfway through
        bad = rng.choice(n_s, glitches, replace=False)
        jump = np.isin(ids, bad) & (frames > 20)
        xy[jump] += rng.uniform(-40, 40, (glitches, 2))[np.searchsorted(np.sort(bad), ids[jump])]
    return Observations(ids, frames, xy, n_s + len(moving)), n_s


def test_a_pushed_box_is_found_and_the_static_scene_is_not():
    rng = np.random.default_rng(3)
    poses = _cameras()
    static = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (400, 3))
    box = rng.uniform([-0.3, 0.2, 5.5], [0.1, 0.6, 5.9], (30, 3))
    obs, n_s = _observations(poses, static, box, np.array([0.0, 0.01, 0.0]), rng, glitches=15)
    explained = np.zeros(obs.n_tracks, bool)  # test every track, as if the solve had dropped them all
    found = moving_tracks(obs, poses, CAM, explained)
    moving_ids = np.arange(n_s, obs.n_tracks)
    assert np.isin(moving_ids, found).mean() > 0.9
    assert not np.isin(found, np.arange(n_s)).any()  # neither static points nor lone KLT glitches


def test_a_still_scene_has_no_moving_tracks():
    rng = np.random.default_rng(4)
    poses = _cameras()
    static = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (300, 3))
    obs, _ = _observations(poses, static, np.zeros((0, 3)), np.zeros(3), rng)
    assert len(moving_tracks(obs, poses, CAM, np.zeros(obs.n_tracks, bool))) == 0


def test_explained_tracks_are_not_tested_and_slow_motion_is_not_flagged():
    rng = np.random.default_rng(5)
    poses = _cameras()
    static = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (300, 3))
    box = rng.uniform([-0.3, 0.2, 5.5], [0.1, 0.6, 5.9], (30, 3))
    obs, n_s = _observations(poses, static, box, np.array([0.0, 0.01, 0.0]), rng)
    explained = np.zeros(obs.n_tracks, bool)
    explained[n_s:] = True
    assert len(moving_tracks(obs, poses, CAM, explained)) == 0
    # 0.1 mm per frame (4 mm over the clip, ~0.5 px): within tracking noise, not reported
    obs, _ = _observations(poses, static, box, np.array([0.0, 0.0001, 0.0]), rng)
    assert len(moving_tracks(obs, poses, CAM, np.zeros(obs.n_tracks, bool))) == 0
