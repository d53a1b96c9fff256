"""report.json: the contract between the stages and with scripts (documented in docs/report.md).

Every stage writes its section, or null / [] plus a reason in `stages`. Poses here are in the
Blender camera convention (−Z forward, +Y up), converted once by `core.camera`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Intrinsics, blender_from_opencv_cam
from .footage import FootageInfo
from .reconstruction import Reconstruction

SCHEMA_VERSION = 1
GENERATOR = "AR Scene Author"

#: Pipeline stages in order; each gets an entry in report["stages"].
STAGE_NAMES = ("footage", "tracking", "orient", "gallery_fit", "occluders", "physics", "preview")


@dataclass
class StageStatus:
    status: str  # "done" | "skipped" | "failed" | "degraded"
    reason: str = ""
    seconds: float = 0.0

    def to_report(self) -> dict:
        return {"status": self.status, "reason": self.reason or None}


@dataclass
class ReportInputs:
    """What the stages produced; any of them may be missing."""

    footage: FootageInfo
    intrinsics: Intrinsics
    intrinsics_source: str
    version: str
    frame_range: tuple[int, int]
    reconstruction: Reconstruction | None = None
    points_file: str | None = None
    orientation: dict | None = None  # {"up": {...}, "scale": {...}}
    planes: list[dict] = field(default_factory=list)
    objects: list[dict] = field(default_factory=list)
    occluders: list[dict] = field(default_factory=list)
    sidecar: dict | None = None
    stages: dict[str, StageStatus] = field(default_factory=dict)
    outputs: dict[str, str | None] = field(default_factory=dict)


def _matrix(m: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(m)]


def frame_entries(footage: FootageInfo, rec: Reconstruction | None) -> list[dict]:
    """One entry per decoded footage frame (`index`, 1-based) at its Blender frame number (`frame`:
    the same for constant-rate clips); unregistered frames carry nulls."""
    by_frame = {}
    if rec is not None:
        poses = blender_from_opencv_cam(rec.world_from_cv_cam)
        for i, f in enumerate(rec.frames):
            by_frame[int(f)] = (poses[i], float(rec.frame_error_px[i]), int(rec.frame_track_count[i]))
    out = []
    blender_frames = footage.blender_frames()
    for f in range(1, footage.frame_count + 1):
        pose = by_frame.get(f)
        out.append({
            "frame": int(blender_frames[f - 1]),
            "index": f,
            "time_s": float(footage.timestamps_s[f - 1]) if f - 1 < len(footage.timestamps_s) else None,
            "registered": pose is not None,
            "world_from_cam": _matrix(pose[0]) if pose else None,
            "reprojection_error_px": pose[1] if pose else None,
            "track_count": pose[2] if pose else 0,
        })
    return out


def build_report(inp: ReportInputs) -> dict:
    rec = inp.reconstruction
    intr = inp.intrinsics.to_dict()
    intr.update(focal_mm=inp.intrinsics.focal_mm(), sensor_width_mm=36.0, source=inp.intrinsics_source)
    stages = {name: inp.stages.get(name, StageStatus("skipped", "not run")).to_report() for name in STAGE_NAMES}
    timings = {name: round(s.seconds, 3) for name, s in inp.stages.items() if s.seconds}
    quality = None
    if rec is not None:
        quality = dict(rec.quality)
        quality.update(
            mode=rec.mode,
            registered_frames=int(len(rec.frames)),
            total_frames=int(inp.frame_range[1] - inp.frame_range[0] + 1),
            mean_reprojection_error_px=float(np.mean(rec.frame_error_px)) if len(rec.frames) else None,
        )
    return {
        "schema_version": SCHEMA_VERSION,
        "generator": {"name": GENERATOR, "version": inp.version},
        "footage": {**inp.footage.to_report(), "frame_range": list(inp.frame_range)},
        "intrinsics": intr,
        "frames": frame_entries(inp.footage, rec),
        "points": {"count": int(len(rec.points_xyz)), "file": inp.points_file} if rec is not None and inp.points_file else None,
        "up": (inp.orientation or {}).get("up"),
        "scale": (inp.orientation or {}).get("scale"),
        "planes": inp.planes,
        "objects": inp.objects,
        "occluders": inp.occluders,
        "sidecar": inp.sidecar,
        "outputs": inp.outputs,
        "stages": stages,
        "timings": timings,
        "quality": quality,
    }
