"""Descriptor matching that re-finds tracks KLT lost (blur, occlusion, a cut, wide baselines).

A `View` holds the SIFT features of one frame and the track id each feature sits on (or -1);
matching a later frame against it continues those tracks: ratio test, one-to-one, then a
fundamental matrix fitted by MAGSAC. SIFT rather than ORB because photo sets and fast pans
change scale and perspective between frames far more than video does, and it is only run on
the frames where KLT broke.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_SIFT = None


def _sift():
    global _SIFT
    if _SIFT is None:
        _SIFT = cv2.SIFT_create(nfeatures=2000)
    return _SIFT


@dataclass
class View:
    frame: int
    xy: np.ndarray  # (N, 2) feature positions
    desc: np.ndarray  # (N, 128) SIFT descriptors
    track_ids: np.ndarray  # (N,) id of the track a feature lies on, -1 if none


def describe(frame: int, gray: np.ndarray, track_xy: np.ndarray | None = None,
             track_ids: np.ndarray | None = None) -> View:
    """SIFT features of a frame, snapped onto the live tracks given (see `snap`)."""
    kps, desc = _sift().detectAndCompute(gray, None)
    xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    if desc is None:
        desc = np.zeros((0, 128), np.float32)
    view = View(frame, xy, desc, np.full(len(xy), -1, np.int64))
    if track_xy is not None:
        snap(view, track_xy, track_ids)
    return view


def snap(view: View, track_xy: np.ndarray, track_ids: np.ndarray, snap_px: float = 2.0) -> None:
    """Features within snap_px of a track take its id and its sub-pixel KLT position."""
    free = np.flatnonzero(view.track_ids < 0)
    if not len(track_xy) or not len(free):
        return
    from scipy.spatial import cKDTree  # here, not at the top: only broken tracking needs it (0.25 s to import)

    dist, nearest = cKDTree(track_xy).query(view.xy[free], distance_upper_bound=snap_px)
    close = np.isfinite(dist)
    view.track_ids[free[close]] = track_ids[nearest[close]]
    view.xy[free[close]] = track_xy[nearest[close]]


def match(a: View, b: View, ratio: float = 0.8, threshold_px: float = 1.5,
          min_inliers: int = 30, exclude_b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) of geometrically verified matches; empty if fewer than min_inliers.

    exclude_b marks features of b already matched elsewhere (they are left out).
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    cand_b = np.arange(len(b.desc)) if exclude_b is None else np.flatnonzero(~exclude_b)
    if len(a.desc) < min_inliers or len(cand_b) < min_inliers:
        return empty
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.desc, b.desc[cand_b], k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn
             if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(pairs) < min_inliers:
        return empty
    ia, ib = np.array(pairs, np.int64).T
    ib = cand_b[ib]
    # one feature of b may be claimed once only
    _, first = np.unique(ib, return_index=True)
    ia, ib = ia[first], ib[first]
    if len(ia) < min_inliers:
        return empty
    F, mask = cv2.findFundamentalMat(a.xy[ia], b.xy[ib], cv2.USAC_MAGSAC, threshold_px, 0.999, 2000)
    if F is None or mask is None:
        return empty
    inl = mask.ravel().astype(bool)
    if inl.sum() < min_inliers:
        return empty
    return ia[inl], ib[inl]
