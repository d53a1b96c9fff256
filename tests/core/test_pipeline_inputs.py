"""Bad inputs to the pipeline are refused before the heavy work starts, not after it."""
from pathlib import Path

import pytest

from core import pipeline
from core.errors import FootageError, GalleryError, SidecarError
from core.footage import open_footage
from core.gallery import Gallery

CLIP = Path(__file__).resolve().parents[1] / "data" / "clips" / "orbit_320" / "clip.mp4"


@pytest.mark.parametrize("setup, message", [
    (lambda d: None, "no gallery at"),
    (lambda d: d.mkdir(), "no gallery at"),
    (lambda d: Gallery.create(d), "has no entries to fit"),
])
def test_a_bad_gallery_is_refused_before_tracking(tmp_path, monkeypatch, setup, message):
    def must_not_track(*args, **kwargs):
        raise AssertionError("tracked before the gallery was checked")

    monkeypatch.setattr(pipeline, "track", must_not_track)
    setup(tmp_path / "gallery")
    with pytest.raises(GalleryError, match=message):
        pipeline.run_core(CLIP, pipeline.ProcessOptions(gallery_dir=str(tmp_path / "gallery")))


def test_frame_ranges_the_tracker_cannot_use_are_refused_with_why():
    info = open_footage(CLIP)  # 40 frames
    with pytest.raises(FootageError, match=r"frame range 100: starts past the footage's last frame \(40\)"):
        pipeline.resolve_frame_range(info, (100, 0))
    with pytest.raises(FootageError, match=r"frame range 39:40 holds 2 frame\(s\); at least 3 are needed"):
        pipeline.resolve_frame_range(info, (39, 0))
    assert pipeline.resolve_frame_range(info, (38, 0)) == (38, 40)  # the tracker's minimum (core.tracking)


def test_a_sidecar_given_with_a_capture_folder_keeps_the_captures_report():
    """`--sidecar` on a capture folder replaced the report's record of the capture (its source and warnings)."""
    sidecars = CLIP.parents[2] / "sidecars" / "orbit_320"
    capture_only = pipeline.prepare(sidecars / "stray", pipeline.ProcessOptions())
    both = pipeline.prepare(sidecars / "stray", pipeline.ProcessOptions(sidecar=str(sidecars / "imu.csv")))
    assert both.sidecar["source"] == f"{capture_only.sidecar['source']}; sidecar {sidecars / 'imu.csv'} (replaces its IMU)"
    assert both.sidecar["warnings"] == capture_only.sidecar["warnings"]
    assert both.imu is not capture_only.imu and both.phone_track is not None


def test_a_capture_folder_as_the_sidecar_of_its_own_video_is_the_capture(tmp_path):
    """The UI imports a capture as its rgb.mp4 with the folder as phone data: that is the whole capture (depth and
    calibration too); another video's sidecar it is only poses and IMU, aligned by timestamps."""
    stray = CLIP.parents[2] / "sidecars" / "orbit_320" / "stray"
    whole = pipeline.prepare(stray, pipeline.ProcessOptions())
    own = pipeline.prepare(stray / "rgb.mp4", pipeline.ProcessOptions(sidecar=str(stray)))
    assert own.depth is not None and own.intrinsics_source == "capture" and own.sidecar == whole.sidecar
    alone = pipeline.prepare(stray / "rgb.mp4", pipeline.ProcessOptions())  # its video: the capture, as in the UI
    assert alone.depth is not None and alone.sidecar == whole.sidecar
    other = pipeline.prepare(CLIP, pipeline.ProcessOptions(sidecar=str(stray)))
    assert other.depth is None and other.intrinsics_source == "phone_default" and other.phone_track is not None
    with pytest.raises(SidecarError, match="is a capture folder: its convention cannot be given"):
        pipeline.prepare(stray / "rgb.mp4", pipeline.ProcessOptions(sidecar=str(stray),
                                                                    sidecar_options={"convention": "arkit"}))


def test_a_file_of_a_capture_folder_as_sidecar_is_the_capture():
    """As the UI reads Phone Data: `--sidecar stray/imu.csv` was loaded as a generic IMU log (specific force, camera
    axes), not Stray Scanner's CoreMotion one, and turned the scene's up 90 degrees."""
    stray = CLIP.parents[2] / "sidecars" / "orbit_320" / "stray"
    imu = pipeline.prepare(CLIP, pipeline.ProcessOptions(sidecar=str(stray / "imu.csv")))
    assert imu.sidecar == pipeline.prepare(CLIP, pipeline.ProcessOptions(sidecar=str(stray))).sidecar
    own = pipeline.prepare(stray / "rgb.mp4", pipeline.ProcessOptions(sidecar=str(stray / "odometry.csv")))
    assert own.depth is not None and own.intrinsics_source == "capture"
