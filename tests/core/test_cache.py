"""Camera solves are cached per footage and settings: a later-step change never re-tracks."""
from pathlib import Path

import numpy as np
import pytest

from core import pipeline

CLIP = Path(__file__).resolve().parents[1] / "data" / "clips" / "orbit_320" / "clip.mp4"


def test_second_run_is_served_from_the_cache(tmp_path, monkeypatch):
    options = pipeline.ProcessOptions(cache_dir=str(tmp_path), track_only=True)
    first = pipeline.prepare(CLIP, options)
    pipeline.run_tracking(first, options)
    assert len(list(tmp_path.glob("track_*.npz"))) == 1

    def must_not_track(*args, **kwargs):
        raise AssertionError("re-tracked although the footage and settings are unchanged")

    monkeypatch.setattr(pipeline, "track", must_not_track)
    second = pipeline.prepare(CLIP, pipeline.ProcessOptions(cache_dir=str(tmp_path), dilation_mm=5.0))
    pipeline.run_tracking(second, pipeline.ProcessOptions(cache_dir=str(tmp_path)))
    assert np.allclose(second.tracked.world_from_cv_cam, first.tracked.world_from_cv_cam)
    assert second.tracked.intrinsics == first.tracked.intrinsics
    # a setting that changes the solve is a different key: it tracks again
    with pytest.raises(AssertionError, match="re-tracked"):
        pipeline.run_tracking(second, pipeline.ProcessOptions(cache_dir=str(tmp_path), focal_mm=30.0))


def test_a_damaged_cache_entry_is_rebuilt(tmp_path):
    options = pipeline.ProcessOptions(cache_dir=str(tmp_path))
    result = pipeline.prepare(CLIP, options)
    pipeline.run_tracking(result, options)
    (entry,) = tmp_path.glob("track_*.npz")
    entry.write_bytes(b"garbage")
    again = pipeline.prepare(CLIP, options)
    pipeline.run_tracking(again, options)
    assert len(again.tracked.frames) == len(result.tracked.frames)


def test_frames_overwritten_in_place_are_another_sequence(tmp_path):
    import cv2

    from core.cache import tracking_key
    from core.footage import open_footage

    seq = tmp_path / "seq"
    seq.mkdir()
    for i in range(4):
        cv2.imwrite(str(seq / f"f_{i + 1:04d}.png"), np.full((20, 30, 3), 10 * i, np.uint8))
    folder_mtime = seq.stat().st_mtime_ns
    keys = {given: tracking_key(open_footage(given), {}) for given in (seq, seq / "f_0002.png")}
    assert tracking_key(open_footage(seq), {}) == keys[seq]  # unchanged: the same key
    cv2.imwrite(str(seq / "f_0003.png"), np.random.default_rng(0).integers(0, 255, (20, 30, 3), np.uint8))
    assert seq.stat().st_mtime_ns == folder_mtime  # the folder itself looks untouched
    for given, key in keys.items():
        assert tracking_key(open_footage(given), {}) != key, given
