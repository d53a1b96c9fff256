"""User-facing tracker options (defaults suit hand-held phone footage)."""
from __future__ import annotations

from dataclasses import dataclass

from ..camera import Intrinsics


@dataclass
class TrackOptions:
    """frame_start/frame_end are 1-based and inclusive (None: the clip's ends).

    focal_mm is the 35 mm-equivalent prior (None: the 26 mm phone default); proxy_max_side is
    the longer side of the downscaled frames the tracker works on (poses and intrinsics are
    reported for the full resolution). intrinsics: a calibrated camera (a phone capture's camera matrix):
    its focal length, principal point and radial_k1 term are used as given and not self-calibrated
    (square pixels and pinhole or radial_k1 only: that is the tracker's camera model).
    """

    frame_start: int | None = None
    frame_end: int | None = None
    focal_mm: float | None = None
    intrinsics: Intrinsics | None = None
    refine_focal: bool = True
    refine_distortion: bool = True
    proxy_max_side: int = 960
    max_tracks: int = 900
    grid_cells_long_side: int = 20
    min_keyframe_parallax_frac: float = 0.025  # median track motion between keyframes / long side
    max_keyframe_gap: int = 15
    min_init_angle_deg: float = 2.0
    min_triangulation_angle_deg: float = 1.0
    max_reprojection_px: float = 2.0  # in tracking pixels: outlier threshold after bundle adjustment
    static_motion_px: float = 1.5  # below this median track motion over the clip the camera is static
    tripod_max_error_px: float = 1.0
    relocalize_frames: int = 30  # how long a lost view is remembered for re-finding its tracks
    bundle_all_frames: bool = True  # final BA over every frame; False: keyframes + motion-only (faster)
