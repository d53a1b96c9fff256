"""Markerless camera tracker for video: KLT front end, keyframe SfM with self-calibration, tripod mode."""
from .options import TrackOptions
from .pipeline import track

__all__ = ["track", "TrackOptions"]
