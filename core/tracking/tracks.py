"""The 2D track table the front end fills and the geometric back end reads.

Only track observations are kept (16 bytes per track and frame: int32 id and frame, float32
pixels, which is KLT's own precision), never images, so memory grows with the number of
observations and not with the clip's pixels.
"""
from __future__ import annotations

import numpy as np


class TrackTable:
    """Observations (track id, frame, x, y) in tracking-proxy pixels, plus each track's colour."""

    def __init__(self) -> None:
        self._ids: list[np.ndarray] = []
        self._frames: list[np.ndarray] = []
        self._xy: list[np.ndarray] = []
        self._rgb: list[np.ndarray] = []
        self.next_id = 0
        self._frozen = None

    def new_tracks(self, rgb: np.ndarray) -> np.ndarray:
        """Allocate ids for len(rgb) new tracks with their colours (uint8 RGB)."""
        ids = np.arange(self.next_id, self.next_id + len(rgb))
        self.next_id += len(rgb)
        self._rgb.append(np.asarray(rgb, np.uint8).reshape(-1, 3))
        return ids

    def add(self, frame: int, ids: np.ndarray, xy: np.ndarray) -> None:
        if len(ids):
            self._ids.append(np.asarray(ids, np.int32))
            self._frames.append(np.full(len(ids), frame, np.int32))
            self._xy.append(np.asarray(xy, np.float32).reshape(-1, 2))
            self._frozen = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(track ids, frames, xy) of every observation, sorted by frame then track id; one row per pair."""
        if self._frozen is None:
            if not self._ids:
                self._frozen = (np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 2), np.float32))
            else:
                ids, frames, xy = np.concatenate(self._ids), np.concatenate(self._frames), np.concatenate(self._xy)
                order = np.lexsort((ids, frames))
                ids, frames, xy = ids[order], frames[order], xy[order]
                keep = np.ones(len(ids), bool)  # a re-found track may be written twice in one frame
                keep[1:] = (ids[1:] != ids[:-1]) | (frames[1:] != frames[:-1])
                self._frozen = (ids[keep], frames[keep], xy[keep])
                self._ids, self._frames, self._xy = [self._frozen[0]], [self._frozen[1]], [self._frozen[2]]
        return self._frozen

    def take_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`arrays()`, handed over: the table keeps its colours and ids but no longer holds the observations
        (the back end's copy is the only one, which keeps a long clip's peak memory down)."""
        out = self.arrays()
        self._ids, self._frames, self._xy, self._frozen = [], [], [], None
        return out

    @property
    def colors(self) -> np.ndarray:
        return np.concatenate(self._rgb) if self._rgb else np.zeros((0, 3), np.uint8)
