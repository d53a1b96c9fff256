"""KLT front end and affine patch alignment on exactly known image motions under sensor noise."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.tracking import patch_align
from core.tracking.frontend import FrontEnd
from tests.core.test_tracking_end_to_end import _texture


def _track_warped_texture(image_from_texture, n_frames: int = 30, noise: float = 12.0, at: int | None = None):
    """Median and 90th-percentile error (px) in frame `at` (default: the last) of tracks started in the
    first, and their count; image_from_texture(i) is the 2×3 affine map of frame i (0-based)."""
    tex = _texture(np.random.default_rng(0), 640)
    rng = np.random.default_rng(1)
    fe = FrontEnd(320, 180, 300, 10)
    for i in range(n_frames):
        img = cv2.warpAffine(tex, image_from_texture(i), (320, 180), flags=cv2.INTER_CUBIC)
        fe.add_frame(i + 1, np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8))
    ids, frames, xy = fe.table.arrays()
    at = at or n_frames
    first, last = image_from_texture(0), image_from_texture(at - 1)
    last_from_first = np.vstack([last, [0, 0, 1]]) @ np.linalg.inv(np.vstack([first, [0, 0, 1]]))
    start = {int(t): p for t, p in zip(ids[frames == 1], xy[frames == 1])}
    sel = frames == at
    err = [np.linalg.norm(p - (last_from_first[:2, :2] @ start[int(t)] + last_from_first[:2, 2]))
           for t, p in zip(ids[sel], xy[sel]) if int(t) in start]
    return float(np.median(err)), float(np.percentile(err, 90)), len(err)


def _shift(i):
    return np.float32([[1, 0, -40 - 0.73 * i], [0, 1, -30 - 0.41 * i]])


def test_tracks_do_not_random_walk_under_noise():
    # frame-to-frame KLT alone accumulates its per-frame error (0.20 px median after 29 noisy frames,
    # growing with the square root of the track's age); aligned to its first patch, a track's error stays put
    median, p90, n = _track_warped_texture(_shift)
    early, _, _ = _track_warped_texture(_shift, at=5)
    assert n > 150
    assert median < 0.17 and p90 < 0.4
    assert median < 1.15 * early


def test_tracks_follow_zoom_and_rotation_without_drift():
    # 12 % zoom and 6° of roll over the clip: a translation-only match against an older view drifts
    def warp(i):
        a, s = np.radians(0.2 * i), 1.0 + 0.004 * i
        c, d = s * np.cos(a), s * np.sin(a)
        return np.float32([[c, -d, -150 + 1.1 * i], [d, c, -120 + 0.3 * i]])
    median, p90, n = _track_warped_texture(warp, noise=4.0)
    assert n > 100
    assert median < 0.06 and p90 < 0.35  # without the affine warp: 0.19 / 0.36


def test_patch_alignment_recovers_affine_warp_and_gain():
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 2.0)
    xy = np.c_[rng.uniform(30, 290, 200), rng.uniform(30, 210, 200)].astype(np.float32)
    warp = np.float32([[1.05, 0.04, 3.3], [-0.03, 0.97, -2.1]])
    moved = cv2.warpAffine(img, warp, (320, 240), flags=cv2.INTER_CUBIC) * 1.3 + 12.0  # brighter, more contrast
    grid = patch_align.offsets(10, 2)
    true = xy @ warp[:, :2].T + warp[:, 2]
    guess = true + rng.normal(0, 0.7, true.shape).astype(np.float32)
    found, linear, zncc = patch_align.align(moved, patch_align.make(img, xy, grid), guess, grid, iterations=10)
    inside = (true > 15).all(axis=1) & (true[:, 0] < 305) & (true[:, 1] < 225)
    assert np.median(np.linalg.norm(found - true, axis=1)[inside]) < 0.03
    assert np.median(np.abs(linear[inside] - warp[:, :2]), axis=0).max() < 0.01
    assert np.nanmedian(zncc[inside]) > 0.99


def test_patch_alignment_reports_a_mismatch():
    rng = np.random.default_rng(4)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2.0)
    other = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2.0)
    grid = patch_align.offsets(10, 2)
    xy = np.float32([[60, 60], [100, 50]])
    _, _, zncc = patch_align.align(other, patch_align.make(img, xy, grid), xy, grid)
    assert not np.any(zncc >= FrontEnd.MIN_ZNCC)


def test_patch_scale_check_uses_the_singular_values():
    from core.tracking.frontend import _singular_values_2x2

    m = np.random.default_rng(5).normal(size=(500, 2, 2)).astype(np.float32)
    m[0] = [[2.0, 0.0], [0.0, 0.5]]  # an axis-aligned stretch: exactly its diagonal
    largest, smallest = _singular_values_2x2(m)
    expected = np.linalg.svd(m.astype(np.float64), compute_uv=False)
    assert np.allclose(largest, expected[:, 0], atol=1e-5) and np.allclose(smallest, expected[:, 1], atol=1e-5)
    assert largest[0] == pytest.approx(2.0) and smallest[0] == pytest.approx(0.5)


@pytest.mark.parametrize("radius,step", [(10, 2), (5, 1)])
def test_patch_shapes(radius, step):
    grid = patch_align.offsets(radius, step)
    assert len(grid) == (2 * radius // step + 1) ** 2
    patches = patch_align.make(np.zeros((50, 50), np.float32), np.float32([[25, 25], [20, 30]]), grid)
    assert patches.template.shape == (2, len(grid)) and patches.update.shape == (2, 6, len(grid))
    assert len(patches.take(np.array([True, False])).extend(patch_align.empty(grid))) == 1


def test_noise_is_measured_on_textured_images_and_picks_the_large_patch():
    from core.tracking.frontend import noise_sigma

    tex = cv2.cvtColor(_texture(np.random.default_rng(5), 320), cv2.COLOR_BGR2GRAY).astype(np.float64)
    smooth = cv2.GaussianBlur(tex, (0, 0), 2.0)
    rng = np.random.default_rng(6)
    for sigma in (3.0, 8.0):  # on smooth content the estimate is the noise itself
        assert noise_sigma(smooth + rng.normal(0, sigma, tex.shape)) == pytest.approx(sigma, rel=0.15)
    clean, noisy = FrontEnd(320, 180), FrontEnd(320, 180)
    clean.add_frame(1, smooth[:180].astype(np.uint8))
    noisy.add_frame(1, np.clip(smooth[:180] + rng.normal(0, 8.0, (180, 320)), 0, 255).astype(np.uint8))
    assert clean.patch_radius == 3 and noisy.patch_radius == 10


def test_track_table_hands_its_observations_over():
    """take_arrays gives the sorted, de-duplicated rows and keeps only the colours and ids (one copy in memory)."""
    from core.tracking.tracks import TrackTable

    table = TrackTable()
    ids = table.new_tracks(np.array([[1, 2, 3], [4, 5, 6]]))
    table.add(2, ids[::-1], np.array([[5.0, 6.0], [1.0, 2.0]]))
    table.add(1, ids, np.array([[0.5, 0.5], [3.0, 4.0]]))
    table.add(2, ids[:1], np.array([[1.0, 2.0]]))  # a re-found track written twice in one frame
    got_ids, got_frames, got_xy = table.take_arrays()
    assert got_frames.tolist() == [1, 1, 2, 2] and got_ids.tolist() == [0, 1, 0, 1]
    assert got_xy.tolist() == [[0.5, 0.5], [3.0, 4.0], [1.0, 2.0], [5.0, 6.0]]
    assert all(len(a) == 0 for a in table.arrays())
    assert table.next_id == 2 and table.colors.tolist() == [[1, 2, 3], [4, 5, 6]]


def _blur_clip(frontend: FrontEnd, blurred: int = 10, n_frames: int = 16, occlude: int | None = None):
    """A textured pan with frame `blurred` smeared by a 21 px motion blur (or, with `occlude`, a grey box over
    a corner in that frame instead); returns the track table's arrays and each frame's true shift."""
    tex = _texture(np.random.default_rng(0), 640)
    rng = np.random.default_rng(2)
    for i in range(n_frames):
        img = cv2.warpAffine(tex, _shift(i), (320, 180), flags=cv2.INTER_CUBIC).astype(np.float32)
        if i + 1 == blurred and occlude is None:
            img = cv2.filter2D(img, -1, np.full((1, 21), 1 / 21, np.float32))
        if i + 1 == blurred and occlude is not None:
            img[:occlude, :occlude] = 128
        frontend.add_frame(i + 1, np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8))
    return frontend.table.arrays()


def _continued(ids, frames, before: int, after: int) -> float:
    """Fraction of the tracks seen in frame `before` that are seen again in frame `after`."""
    seen = set(ids[frames == before].tolist())
    return len(seen & set(ids[frames == after].tolist())) / len(seen)


class _NoRetry(FrontEnd):
    RETRY_FRAMES = 0


def test_tracks_lost_to_a_blurred_frame_continue_after_it():
    ids, frames, xy = _blur_clip(FrontEnd(320, 180, 300, 10))
    plain_ids, plain_frames, _ = _blur_clip(_NoRetry(320, 180, 300, 10))
    assert _continued(plain_ids, plain_frames, 9, 11) < 0.6  # the blurred frame really breaks tracks
    assert _continued(ids, frames, 9, 11) > 0.85  # (33 % without the retry)
    assert _continued(ids, frames, 9, 11) > _continued(ids, frames, 9, 10) + 0.3  # a gap, not a guess, at 10
    # continued tracks are where the texture is: the pan's known shift since frame 9
    start = {int(t): p for t, p in zip(ids[frames == 9], xy[frames == 9])}
    moved = _shift(10)[:, 2] - _shift(8)[:, 2]
    err = [np.linalg.norm(p - start[int(t)] - moved) for t, p in zip(ids[frames == 11], xy[frames == 11])
           if int(t) in start]
    assert np.median(err) < 0.2 and np.percentile(err, 95) < 1.0
    assert len(np.unique(np.round(xy[frames == 11]), axis=0)) == np.sum(frames == 11)  # no doubled points


def test_a_local_loss_ends_its_tracks():
    """Tracks hidden in one frame by something in front (a few per cent of them) end there: a local cause
    (occlusion, a depth edge) is not waited out."""
    ids, frames, _ = _blur_clip(FrontEnd(320, 180, 300, 10), occlude=30)
    before = set(ids[frames == 9].tolist())
    lost = before - set(ids[frames == 10].tolist())
    assert 0 < len(lost) < FrontEnd.FRAME_WIDE_LOSS * len(before)
    assert not lost & set(ids[frames == 11].tolist())


def test_a_blurred_frame_raises_the_track_budget_and_a_local_loss_does_not():
    blurred, occluded = FrontEnd(320, 180, 300, 10), FrontEnd(320, 180, 300, 10)
    _blur_clip(blurred)
    ids, frames, _ = _blur_clip(occluded, occlude=30)
    assert occluded.max_tracks == 300 and not occluded.budget_raised
    assert blurred.budget_raised and blurred.max_tracks == 500 and blurred.per_cell > occluded.per_cell
    # the frames after the blur hold more tracks than before it
    b_ids, b_frames, _ = blurred.table.arrays()
    assert np.sum(b_frames == 16) > 1.2 * np.sum(b_frames == 9)
    assert np.sum(frames == 16) < 1.1 * np.sum(frames == 9)
