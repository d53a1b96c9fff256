"""Footage probing and decoding: codecs, rotation, VFR, sequences, and every bad-input case."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.errors import FootageError
from core.footage import iter_frames, open_footage, read_frame

DATA = Path(__file__).resolve().parents[1] / "data"
RED_BGR = np.array([0, 0, 255])


def _is_red(pixel) -> bool:
    return np.abs(pixel.astype(int) - RED_BGR).max() < 30


@pytest.mark.parametrize("name,codec", [("h264.mp4", "h264"), ("hevc.mp4", "hevc")])
def test_probe_video(name, codec):
    info = open_footage(DATA / name)
    assert (info.width, info.height, info.frame_count, info.codec) == (96, 64, 12, codec)
    assert info.fps == pytest.approx(24.0, abs=0.01)
    assert not info.variable_frame_rate
    assert len(info.timestamps_s) == 12


@pytest.mark.parametrize("name", ["h264.mp4", "hevc.mp4", "vfr.mp4", "portrait_rot90.mov"])
def test_timestamps_read_from_packets_match_decoding_every_frame(name):
    # the probe reads the demuxed packets' times without decoding them; decoding each frame is the reference
    cap = cv2.VideoCapture(str(DATA / name), cv2.CAP_FFMPEG)
    decoded = []
    while cap.grab():
        decoded.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
    cap.release()
    assert open_footage(DATA / name).timestamps_s == pytest.approx(decoded, abs=1e-6)


def test_frames_stream_in_order_with_their_content():
    info = open_footage(DATA / "h264.mp4")
    seen = list(iter_frames(info, gray=True))
    assert [n for n, _ in seen] == list(range(1, 13))
    # the test pattern's patch brightness is 20 × (frame − 1)
    brightness = [float(img[45:55, 65:85].mean()) for _, img in seen]
    assert np.allclose(brightness, [min(255, 20 * i) for i in range(12)], atol=6)


def test_frame_selection_and_proxy_scale():
    info = open_footage(DATA / "h264.mp4")
    got = list(iter_frames(info, frames=[9, 3], scale=0.5))
    assert [n for n, _ in got] == [3, 9]
    assert got[0][1].shape == (32, 48, 3)
    assert read_frame(info, 9, gray=True)[50, 70] == pytest.approx(160, abs=6)


def test_portrait_clip_comes_out_upright():
    info = open_footage(DATA / "portrait_rot90.mov")
    assert (info.width, info.height) == (64, 96)
    assert info.rotation_deg in (90, 270)
    img = read_frame(info, 1)
    assert img.shape[:2] == (96, 64)
    # the stored frame has red top-left; the display matrix turns it a quarter turn
    corners = [img[3, 3], img[3, -4], img[-4, 3], img[-4, -4]]
    assert sum(_is_red(c) for c in corners) == 1 and not _is_red(img[3, 3])


def test_variable_frame_rate_keeps_timestamps():
    info = open_footage(DATA / "vfr.mp4")
    assert info.variable_frame_rate
    dt = np.diff(info.timestamps_s)
    assert dt[:5] == pytest.approx([1 / 24] * 5, abs=1e-3)
    assert dt[-1] == pytest.approx(2 / 24, abs=1e-3)
    assert info.fps == pytest.approx((12 - 1) / info.timestamps_s[-1], rel=1e-3)


def _write_sequence(folder: Path, n: int, name="shot_{:04d}.png") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / name.format(i + 1)), np.full((20, 30, 3), 10 * i, np.uint8))


def test_image_sequence_from_folder_pattern_or_member(tmp_path):
    _write_sequence(tmp_path / "seq", 5)
    (tmp_path / "seq" / "notes.txt").write_text("not an image")
    for given in (tmp_path / "seq", tmp_path / "seq" / "shot_%04d.png", tmp_path / "seq" / "shot_0003.png",
                  tmp_path / "seq" / "shot_####.png"):
        info = open_footage(given)
        assert (info.kind, info.frame_count, info.width, info.height) == ("sequence", 5, 30, 20)
    frames = dict(iter_frames(open_footage(tmp_path / "seq"), gray=True))
    assert frames[4][0, 0] == 30


@pytest.mark.parametrize("name,message", [
    ("missing.mp4", "no such file"),
    ("not_a_video.mp4", "not a video"),
    ("truncated_nomoov.mp4", "not a video"),
    ("truncated.mp4", "truncated or corrupt"),
])
def test_bad_video_gets_a_specific_error(name, message):
    with pytest.raises(FootageError, match=message):
        open_footage(DATA / name)


def test_empty_file(tmp_path):
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(FootageError, match="empty"):
        open_footage(tmp_path / "empty.mp4")


def test_footage_too_short_to_track_is_refused(tmp_path):
    for n in (1, 2):
        _write_sequence(tmp_path / str(n), n)
        with pytest.raises(FootageError, match=rf"{n} frame\(s\); at least 3 are needed"):
            open_footage(tmp_path / str(n))
    _write_sequence(tmp_path / "3", 3)
    assert open_footage(tmp_path / "3").frame_count == 3  # the tracker's minimum (core.tracking)


def test_empty_and_unreadable_folders(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FootageError, match="no images"):
        open_footage(tmp_path / "empty")
    _write_sequence(tmp_path / "locked", 3)
    (tmp_path / "locked" / "shot_0002.png").write_bytes(b"garbage")
    info = open_footage(tmp_path / "locked")
    with pytest.raises(FootageError, match="shot_0002.png: not a readable image"):
        list(iter_frames(info))


def test_a_sequence_frame_of_another_size_is_named(tmp_path):
    _write_sequence(tmp_path / "seq", 5)
    cv2.imwrite(str(tmp_path / "seq" / "shot_0004.png"), np.zeros((24, 30, 3), np.uint8))
    info = open_footage(tmp_path / "seq")
    assert [n for n, _ in iter_frames(info, frames=[1, 2, 3])] == [1, 2, 3]
    with pytest.raises(FootageError, match=r"shot_0004.png: frame 4 is 30x24, the sequence's first frame 30x20"):
        list(iter_frames(info, gray=True))


def test_frames_outside_the_clip_are_refused():
    info = open_footage(DATA / "h264.mp4")
    with pytest.raises(FootageError, match="outside the footage"):
        list(iter_frames(info, frames=[0, 13]))


def test_variable_frame_rate_maps_to_blender_frames():
    """Blender plays a VFR clip at its nominal rate: frame f shows the last picture with t ≤ (f − 1)/fps
    (measured with Blender 5.0's MovieClip on this fixture: frames 7, 9, 11 … repeat the previous picture)."""
    info = open_footage(DATA / "vfr.mp4")
    assert info.playback_fps == pytest.approx(24.0)
    assert list(info.blender_frames()) == [1, 2, 3, 4, 5, 6, 8, 10, 12, 14, 16, 18]
    cfr = open_footage(DATA / "h264.mp4")
    assert list(cfr.blender_frames()) == list(range(1, 13))
