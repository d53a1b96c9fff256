"""KLT front end on an exactly known image motion: sub-pixel shifts of a texture under sensor noise."""
from __future__ import annotations

import cv2
import numpy as np

from core.tracking.frontend import FrontEnd
from tests.core.test_tracking_end_to_end import _texture


def _track_shifted_texture(anchor_frames: int, n_frames: int = 30, noise: float = 12.0):
    """Median and 90th-percentile error (px) in the last frame of tracks started in the first."""
    tex = _texture(np.random.default_rng(0), 640)
    rng = np.random.default_rng(1)
    fe = FrontEnd(320, 180, 300, 10, anchor_frames=anchor_frames)
    shifts = np.array([[40 + 0.73 * i, 30 + 0.41 * i] for i in range(n_frames)])
    for i, s in enumerate(shifts):
        img = cv2.warpAffine(tex, np.float32([[1, 0, -s[0]], [0, 1, -s[1]]]), (320, 180), flags=cv2.INTER_CUBIC)
        fe.add_frame(i + 1, np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8))
    ids, frames, xy = fe.table.arrays()
    start = {int(t): p for t, p in zip(ids[frames == 1], xy[frames == 1])}
    last = frames == n_frames
    err = [np.linalg.norm(p - (start[int(t)] - (shifts[-1] - shifts[0])))
           for t, p in zip(ids[last], xy[last]) if int(t) in start]
    return float(np.median(err)), float(np.percentile(err, 90)), len(err)


def test_anchored_tracks_do_not_random_walk():
    # frame-to-frame KLT accumulates its per-frame error (0.20 px median after 29 noisy frames);
    # re-aligning against the anchor frame bounds it (0.13 px)
    median, p90, n = _track_shifted_texture(anchor_frames=10)
    assert n > 150
    assert median < 0.16 and p90 < 0.32


def test_anchor_window_is_small_on_clean_footage_and_large_on_noisy():
    tex = _texture(np.random.default_rng(0), 640)
    for noise, window in ((1.0, FrontEnd.ANCHOR_WINDOWS[0]), (12.0, FrontEnd.ANCHOR_WINDOWS[1])):
        rng = np.random.default_rng(2)
        fe = FrontEnd(320, 180, 300, 10)
        for i in range(8):
            img = cv2.warpAffine(tex, np.float32([[1, 0, -40 - 0.7 * i], [0, 1, -30]]), (320, 180), flags=cv2.INTER_CUBIC)
            fe.add_frame(i + 1, np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8))
        assert fe.anchor_window == window, noise
