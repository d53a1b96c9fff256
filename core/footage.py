"""Footage probing and streaming decode (video files and image sequences).

Frames are decoded one at a time with OpenCV's FFmpeg backend, never the whole clip in
memory. Phone rotation metadata is applied, so portrait clips come out upright. Frame
numbers are Blender's: the first footage frame is 1.
"""
from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass, field, asdict
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .errors import FootageError

#: The fewest frames the tracker solves a camera from (core.tracking refuses fewer).
MIN_TRACK_FRAMES = 3
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".bmp", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".mkv", ".avi", ".webm", ".mts", ".3gp")


@dataclass
class FootageInfo:
    """What the rest of the pipeline needs to know about a clip.

    width/height are of the upright (rotation-applied) frames. timestamps_s holds one
    presentation time per frame (variable frame rate keeps its real times); fps is the
    average rate. For image sequences, files lists every frame's path.
    """

    path: str
    kind: str  # "video" or "sequence"
    width: int
    height: int
    fps: float
    frame_count: int
    rotation_deg: int = 0  # clockwise rotation applied to decoded frames to make them upright
    codec: str = ""
    timestamps_s: list[float] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    nominal_fps: float = 0.0  # the container's frame rate: Blender plays the clip at this rate

    @property
    def playback_fps(self) -> float:
        return self.nominal_fps or self.fps

    def blender_frames(self) -> np.ndarray:
        """Blender's frame number for each decoded frame (1-based decode index → scene frame).

        Identity for constant-rate clips and image sequences. Blender's MovieClip plays a
        variable-rate video at its nominal rate, showing at frame f the last picture whose
        timestamp is ≤ (f − 1) / fps, so a decoded frame lands on round(t · fps) + 1.
        """
        n = self.frame_count
        if not self.variable_frame_rate:
            return np.arange(1, n + 1)
        t = np.asarray(self.timestamps_s[:n]) - self.timestamps_s[0]
        return np.round(t * self.playback_fps).astype(np.int64) + 1

    @property
    def variable_frame_rate(self) -> bool:
        if len(self.timestamps_s) < 3:
            return False
        dt = np.diff(self.timestamps_s)
        return bool(np.ptp(dt) > 0.1 * np.median(dt))

    def to_report(self) -> dict:
        d = asdict(self)
        d.pop("files")
        d.pop("timestamps_s")
        d["variable_frame_rate"] = self.variable_frame_rate
        d["nominal_fps"] = self.playback_fps
        return d


def _fourcc_name(value: float) -> str:
    code = int(value)
    name = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00 ")
    return {"avc1": "h264", "h264": "h264", "hev1": "hevc", "hvc1": "hevc", "hevc": "hevc"}.get(name.lower(), name.lower())


def _sequence_files(path: Path) -> list[str]:
    """Files of an image sequence given a folder, a printf pattern or one member file."""
    if path.is_dir():
        files = sorted(str(p) for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise FootageError(f"{path}: folder holds no images ({', '.join(IMAGE_EXTENSIONS)})")
        return files
    text = str(path)
    if "%" in text:  # name_%04d.jpg
        pattern = re.sub(r"%0?\d*d", "*", text)
    elif "#" in text:  # name_####.jpg (Blender style)
        pattern = re.sub(r"#+", "*", text)
    else:  # one member: name_0001.jpg → every file with the same stem and digits
        m = re.match(r"^(.*?)(\d+)(\.[^.]+)$", path.name)
        if not m:
            return [text]
        pattern = str(path.parent / (glob.escape(m.group(1)) + "[0-9]" * len(m.group(2)) + glob.escape(m.group(3))))
    files = sorted(glob.glob(pattern))
    if not files:
        raise FootageError(f"{path}: no images match this sequence pattern")
    return files


def _is_sequence(path: Path) -> bool:
    return path.is_dir() or "%" in path.name or "#" in path.name or path.suffix.lower() in IMAGE_EXTENSIONS


def open_footage(path: str | os.PathLike) -> FootageInfo:
    """Probe a clip or image sequence; raise FootageError with the reason if it is not usable."""
    path = Path(path)
    if not path.exists() and not ("%" in path.name or "#" in path.name):
        raise FootageError(f"{path}: no such file or folder")
    if path.is_dir() and not os.access(path, os.R_OK | os.X_OK):
        raise FootageError(f"{path}: folder is not readable")
    info = _probe_sequence(path) if _is_sequence(path) else _probe_video(path)
    if info.frame_count < MIN_TRACK_FRAMES:
        raise FootageError(f"{path}: footage has {info.frame_count} frame(s); at least {MIN_TRACK_FRAMES} are needed "
                           "to track")
    return info


def _probe_sequence(path: Path) -> FootageInfo:
    files = _sequence_files(path)
    first = cv2.imread(files[0], cv2.IMREAD_COLOR)
    if first is None:
        raise FootageError(f"{files[0]}: not a readable image")
    h, w = first.shape[:2]
    fps = 24.0
    return FootageInfo(str(path), "sequence", w, h, fps, len(files), 0, Path(files[0]).suffix.lstrip(".").lower(),
                       [i / fps for i in range(len(files))], files)


def _probe_video(path: Path) -> FootageInfo:
    if not os.access(path, os.R_OK):
        raise FootageError(f"{path}: file is not readable")
    if path.stat().st_size == 0:
        raise FootageError(f"{path}: file is empty")
    cap = _open_capture(path)
    try:
        if not cap.isOpened():
            raise FootageError(f"{path}: not a video FFmpeg can open (unknown container or unsupported codec)")
        rotation = int(round(cap.get(cv2.CAP_PROP_ORIENTATION_META) or 0)) % 360
        declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        codec = _fourcc_name(cap.get(cv2.CAP_PROP_FOURCC))
        ok, frame = cap.read()
        if not ok:
            raise FootageError(f"{path}: no frame could be decoded (corrupt file or unsupported codec {codec!r})")
        height, width = frame.shape[:2]
        stamps = _packet_stamps(path)
        if stamps is None:  # the backend cannot hand out raw packets: decode the stream once instead
            stamps = [cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0] + _remaining_stamps(cap)
    finally:
        cap.release()
    if declared > 1 and len(stamps) < declared * 0.98:
        raise FootageError(f"{path}: truncated or corrupt: the container declares {declared} frames "
                           f"but only {len(stamps)} are in the file")
    fps = _average_fps(stamps)
    return FootageInfo(str(path), "video", int(width), int(height), fps, len(stamps), rotation, codec, stamps,
                       nominal_fps=_nominal_fps(stamps) or fps)


def _packet_stamps(path: Path) -> list[float] | None:
    """Exact per-frame timestamps (s) from the demuxed packets, without decoding them (variable frame
    rate, truncated files): a tenth of a decoding walk's time on 1080p. Packets come in decode order,
    so B-frames are put back in presentation order. None where raw packets are not available or carry no
    usable times (repeated stamps: a stream without presentation times)."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    try:
        if not cap.isOpened() or not cap.set(cv2.CAP_PROP_FORMAT, -1):
            return None
        stamps = sorted(_remaining_stamps(cap))
    finally:
        cap.release()
    return stamps if stamps and len(set(stamps)) == len(stamps) else None


def _remaining_stamps(cap: cv2.VideoCapture) -> list[float]:
    """The timestamps (s) of the frames (or packets) the capture has left."""
    stamps = []
    while cap.grab():
        stamps.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
    return stamps


def _nominal_fps(stamps: list[float]) -> float | None:
    """The stream's base rate (what Blender plays it at): the shortest regular frame interval.

    For variable-rate clips the container's average rate is not it; the 10th percentile of the
    intervals is robust to the odd duplicated timestamp."""
    dt = np.diff(stamps)
    dt = dt[dt > 0]
    return round(1.0 / float(np.percentile(dt, 10)), 3) if len(dt) else None


def _open_capture(path) -> cv2.VideoCapture:
    """FFmpeg capture that applies the display-matrix rotation, as players (and Blender) do."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if cap.isOpened():
        cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return cap


def _average_fps(stamps: list[float]) -> float:
    if len(stamps) < 2 or stamps[-1] <= stamps[0]:
        return 30.0
    return round((len(stamps) - 1) / (stamps[-1] - stamps[0]), 3)


def iter_frames(info: FootageInfo, frames: Iterator[int] | None = None, scale: float = 1.0,
                gray: bool = False) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (frame number, image) in increasing frame order, decoding as a stream.

    `frames` selects Blender frame numbers (1-based); `scale` < 1 gives downscaled proxy
    frames (INTER_AREA); `gray` gives single-channel uint8 images, else BGR uint8.
    """
    wanted = None if frames is None else sorted(set(int(f) for f in frames))
    if wanted is not None and wanted and (wanted[0] < 1 or wanted[-1] > info.frame_count):
        raise FootageError(f"frames {wanted[0]}..{wanted[-1]} are outside the footage (1..{info.frame_count})")

    def finish(img: np.ndarray) -> np.ndarray:
        if gray and img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if scale != 1.0:
            img = cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        return img

    if info.kind == "sequence":
        for number in wanted if wanted is not None else range(1, info.frame_count + 1):
            img = cv2.imread(info.files[number - 1], cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
            if img is None:
                raise FootageError(f"{info.files[number - 1]}: not a readable image")
            if img.shape[:2] != (info.height, info.width):  # the tracker needs one frame size throughout
                raise FootageError(f"{info.files[number - 1]}: frame {number} is {img.shape[1]}x{img.shape[0]}, the "
                                   f"sequence's first frame {info.width}x{info.height}: all frames must be one size")
            yield number, finish(img)
        return

    cap = _open_capture(info.path)
    if not cap.isOpened():
        raise FootageError(f"{info.path}: could not be reopened")
    try:
        wanted_set = None if wanted is None else set(wanted)
        last = info.frame_count if wanted is None else wanted[-1]
        for number in range(1, last + 1):
            if wanted_set is not None and number not in wanted_set:
                if not cap.grab():
                    raise FootageError(f"{info.path}: stream ended at frame {number} of {info.frame_count}")
                continue
            ok, img = cap.read()
            if not ok:
                raise FootageError(f"{info.path}: stream ended at frame {number} of {info.frame_count}")
            yield number, finish(img)
    finally:
        cap.release()


def read_frame(info: FootageInfo, frame: int, scale: float = 1.0, gray: bool = False) -> np.ndarray:
    """Decode one frame (seeking a video decodes from the start: use iter_frames for many)."""
    for _, img in iter_frames(info, [frame], scale=scale, gray=gray):
        return img
    raise FootageError(f"frame {frame} could not be read")
