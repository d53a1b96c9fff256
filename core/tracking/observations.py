"""Frame- and track-indexed views of the observation arrays the back end works on."""
from __future__ import annotations

import numpy as np


class Observations:
    """Observations sorted by frame: (track id, frame, xy) with per-frame row ranges.

    Ids and frame numbers are int32 (a clip's whole observation table is held: 8 bytes a row less), xy float64
    (the solver's precision)."""

    def __init__(self, track_ids: np.ndarray, frames: np.ndarray, xy: np.ndarray, n_tracks: int) -> None:
        order = np.lexsort((track_ids, frames))
        self.track = np.asarray(track_ids, np.int32)[order]
        self.frame = np.asarray(frames, np.int32)[order]
        self.xy = np.asarray(xy, np.float64)[order]
        self.n_tracks = int(n_tracks)
        self.frames = np.unique(self.frame)
        starts = np.searchsorted(self.frame, self.frames)
        ends = np.searchsorted(self.frame, self.frames, side="right")
        self._range = {int(f): (int(s), int(e)) for f, s, e in zip(self.frames, starts, ends)}

    def rows(self, frame: int) -> np.ndarray:
        s, e = self._range.get(int(frame), (0, 0))
        return np.arange(s, e)

    def tracks_in(self, frame: int) -> np.ndarray:
        s, e = self._range.get(int(frame), (0, 0))
        return self.track[s:e]

    def common(self, frame_a: int, frame_b: int) -> tuple[np.ndarray, np.ndarray]:
        """Row indices (in a, in b) of tracks seen in both frames."""
        ra, rb = self.rows(frame_a), self.rows(frame_b)
        _, ia, ib = np.intersect1d(self.track[ra], self.track[rb], assume_unique=True, return_indices=True)
        return ra[ia], rb[ib]

    def count(self, frame: int) -> int:
        s, e = self._range.get(int(frame), (0, 0))
        return e - s
