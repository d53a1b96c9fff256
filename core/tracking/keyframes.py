"""Keyframe selection by parallax and the clip-wide motion measure used to detect a static camera."""
from __future__ import annotations

import numpy as np

from .observations import Observations


def median_motion_px(obs: Observations, frame_a: int, frame_b: int) -> tuple[float, int]:
    """Median image displacement of the tracks two frames share, and how many they share."""
    ra, rb = obs.common(frame_a, frame_b)
    if not len(ra):
        return 0.0, 0
    return float(np.median(np.linalg.norm(obs.xy[rb] - obs.xy[ra], axis=1))), len(ra)


def select_keyframes(obs: Observations, frames: list[int], parallax_px: float, max_gap: int,
                     min_shared: float = 0.5) -> list[int]:
    """Greedy: a new keyframe once tracks moved parallax_px, half the tracks are gone, or max_gap.

    Frames with fewer than 20 tracks are never keyframes.
    """
    usable = [f for f in frames if obs.count(f) >= 20]
    if not usable:
        return []
    keys = [usable[0]]
    for f in usable[1:]:
        last = keys[-1]
        motion, shared = median_motion_px(obs, last, f)
        if motion >= parallax_px or shared < min_shared * obs.count(last) or f - last >= max_gap:
            keys.append(f)
    if keys[-1] != usable[-1]:
        keys.append(usable[-1])
    return keys


def max_motion_px(obs: Observations, keyframes: list[int]) -> float:
    """Largest median track motion between any keyframe and the keyframes after it that share tracks."""
    best = 0.0
    for i, a in enumerate(keyframes):
        for b in keyframes[i + 1:]:
            motion, shared = median_motion_px(obs, a, b)
            if shared < 10:
                break
            best = max(best, motion)
    return best
