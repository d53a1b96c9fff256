"""The batch pipeline's core half: footage → reconstruction → planes → fits, no Blender.

`run_core` computes everything that needs no bpy and returns a `CoreResult`; the add-on's
job layer then writes Blender data from it on the main thread. Cancelling raises
`core.errors.Cancelled` before anything is written.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from .camera import Intrinsics
from .errors import ARSceneError, FootageError
from .footage import FootageInfo, open_footage
from .progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress
from .reconstruction import Reconstruction
from .report import StageStatus

#: Stages whose code has not landed yet: reported as skipped, never faked.
NOT_BUILT = {
    "tracking": "camera tracking is not built in this version (issue #3)",
    "orient": "planes, up and scale are not built in this version (issue #4)",
    "gallery_fit": "gallery fitting is not built in this version (issue #5)",
    "occluders": "occluders are not built in this version (issue #6)",
    "physics": "physics is not built in this version (issue #6)",
    "preview": "the composite preview is not built in this version (issue #6)",
}


@dataclass
class ProcessOptions:
    frames: tuple[int, int] | None = None  # inclusive, 1-based; None = the whole clip
    focal_mm: float | None = None  # 35 mm-equivalent prior; None = phone default
    gallery_dir: str | None = None
    preview: bool = False
    simulate: bool = False
    track_only: bool = False


@dataclass
class CoreResult:
    footage: FootageInfo
    intrinsics: Intrinsics
    intrinsics_source: str
    frame_range: tuple[int, int]
    reconstruction: Reconstruction | None = None
    orientation: dict | None = None
    planes: list = field(default_factory=list)
    objects: list = field(default_factory=list)
    stages: dict[str, StageStatus] = field(default_factory=dict)


def parse_frame_range(text: str, frame_count: int | None = None) -> tuple[int, int]:
    """'A:B' (inclusive, 1-based; either side may be empty) → (A, B)."""
    start, sep, end = text.partition(":")
    if not sep:
        raise ValueError(f"frame range {text!r} must look like A:B, e.g. 1:120")
    try:
        a = int(start) if start.strip() else 1
        b = int(end) if end.strip() else (frame_count or 0)
    except ValueError:
        raise ValueError(f"frame range {text!r}: A and B must be whole numbers") from None
    if a < 1 or (b and b < a):
        raise ValueError(f"frame range {text!r}: need 1 <= A <= B")
    return a, b


def resolve_frame_range(info: FootageInfo, frames: tuple[int, int] | None) -> tuple[int, int]:
    if frames is None:
        return 1, info.frame_count
    a, b = frames
    b = b or info.frame_count
    if b > info.frame_count:
        raise FootageError(f"frame range {a}:{b} is past the footage's last frame ({info.frame_count})")
    if b - a + 1 < 2:
        raise FootageError(f"frame range {a}:{b} holds fewer than 2 frames")
    return a, b


def run_core(footage_path: str | Path, options: ProcessOptions | None = None,
             progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> CoreResult:
    options = options or ProcessOptions()
    t0 = time.perf_counter()
    progress(0.0, "Reading footage")
    info = open_footage(footage_path)
    frame_range = resolve_frame_range(info, options.frames)
    intrinsics = Intrinsics.phone_default(info.width, info.height, options.focal_mm)
    source = "user_focal_mm" if options.focal_mm else "phone_default"
    result = CoreResult(info, intrinsics, source, frame_range)
    result.stages["footage"] = StageStatus("done", seconds=time.perf_counter() - t0)
    check_cancel(should_cancel)
    for name, reason in NOT_BUILT.items():
        result.stages.setdefault(name, StageStatus("skipped", reason))
    progress(1.0, "Done")
    return result


__all__ = ["ProcessOptions", "CoreResult", "run_core", "parse_frame_range", "ARSceneError"]
