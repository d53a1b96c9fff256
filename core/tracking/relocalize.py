"""Descriptor matching that re-finds tracks KLT lost (blur, occlusion, a cut, wide baselines).

A `View` holds the ORB features of one frame and the track id each feature sits on (or -1);
matching a later frame against it continues those tracks, verified by a fundamental matrix.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_ORB = None


def _orb():
    global _ORB
    if _ORB is None:
        _ORB = cv2.ORB_create(nfeatures=2000, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    return _ORB


@dataclass
class View:
    frame: int
    xy: np.ndarray  # (N, 2) feature positions
    desc: np.ndarray  # (N, 32) ORB descriptors
    track_ids: np.ndarray  # (N,) id of the track a feature lies on, -1 if none


def describe(frame: int, gray: np.ndarray, track_xy: np.ndarray | None = None,
             track_ids: np.ndarray | None = None, snap_px: float = 2.0) -> View:
    """ORB features of a frame; features within snap_px of a live track take its id."""
    kps, desc = _orb().detectAndCompute(gray, None)
    xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    if desc is None:
        desc = np.zeros((0, 32), np.uint8)
    ids = np.full(len(xy), -1, np.int64)
    if track_xy is not None and len(track_xy) and len(xy):
        d2 = ((xy[:, None, :] - track_xy[None, :, :]) ** 2).sum(axis=2)
        nearest = d2.argmin(axis=1)
        close = d2[np.arange(len(xy)), nearest] <= snap_px**2
        ids[close] = track_ids[nearest[close]]
        xy[close] = track_xy[nearest[close]]  # continue the track from its sub-pixel KLT position
    return View(frame, xy, desc, ids)


def match(a: View, b: View, ratio: float = 0.8, threshold_px: float = 1.5,
          min_inliers: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) of geometrically verified matches; empty if fewer than min_inliers."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(a.desc) < min_inliers or len(b.desc) < min_inliers:
        return empty
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a.desc, b.desc, k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn
             if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(pairs) < min_inliers:
        return empty
    ia, ib = np.array(pairs, np.int64).T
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
