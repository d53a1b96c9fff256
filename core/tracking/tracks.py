"""The 2D track table the front end fills and the geometric back end reads.

Only track observations are kept (16 bytes per track and frame: int32 id and frame, float32
pixels, which is KLT's own precision), never images, so memory grows with the number of
observations and not with the clip's pixels. They are copied into large preallocated blocks:
keeping the front end's small per-frame arrays instead pinned the heap between temporaries, and
the process grew by 0.1 MB a frame where the rows themselves take 15 kB.
"""
from __future__ import annotations

import numpy as np

BLOCK_ROWS = 1 << 16  # 1 MiB a block: above malloc's mmap threshold, so a block is its own mapping


class TrackTable:
    """Observations (track id, frame, x, y) in tracking-proxy pixels, plus each track's colour."""

    def __init__(self) -> None:
        self._blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (ids, frames, xy), BLOCK_ROWS each
        self._used = BLOCK_ROWS  # rows filled in the last block
        self._rgb: list[np.ndarray] = []
        self.next_id = 0

    def new_tracks(self, rgb: np.ndarray) -> np.ndarray:
        """Allocate ids for len(rgb) new tracks with their colours (uint8 RGB)."""
        ids = np.arange(self.next_id, self.next_id + len(rgb))
        self.next_id += len(rgb)
        self._rgb.append(np.asarray(rgb, np.uint8).reshape(-1, 3))
        return ids

    def add(self, frame: int, ids: np.ndarray, xy: np.ndarray) -> None:
        ids, xy = np.asarray(ids), np.asarray(xy).reshape(-1, 2)
        done = 0
        while done < len(ids):
            if self._used == BLOCK_ROWS:
                self._blocks.append((np.empty(BLOCK_ROWS, np.int32), np.empty(BLOCK_ROWS, np.int32),
                                     np.empty((BLOCK_ROWS, 2), np.float32)))
                self._used = 0
            n = min(len(ids) - done, BLOCK_ROWS - self._used)
            block_ids, block_frames, block_xy = self._blocks[-1]
            rows = slice(self._used, self._used + n)
            block_ids[rows] = ids[done:done + n]
            block_frames[rows] = frame
            block_xy[rows] = xy[done:done + n]
            self._used += n
            done += n

    def _filled(self):
        for k, block in enumerate(self._blocks):
            n = self._used if k == len(self._blocks) - 1 else BLOCK_ROWS
            yield tuple(a[:n] for a in block)

    def in_frame(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(xy, track ids) of the observations in one frame (a re-found track may appear twice)."""
        xy_parts, id_parts = [np.zeros((0, 2), np.float32)], [np.zeros(0, np.int32)]
        for ids, frames, xy in self._filled():
            here = frames == frame
            xy_parts.append(xy[here])
            id_parts.append(ids[here])
        return np.concatenate(xy_parts), np.concatenate(id_parts)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(track ids, frames, xy) of every observation, sorted by frame then track id; one row per pair."""
        filled = list(self._filled())
        if not filled:
            return np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 2), np.float32)
        ids, frames, xy = (np.concatenate([f[i] for f in filled]) for i in range(3))
        order = np.lexsort((ids, frames))
        ids, frames, xy = ids[order], frames[order], xy[order]
        keep = np.ones(len(ids), bool)  # a re-found track may be written twice in one frame
        keep[1:] = (ids[1:] != ids[:-1]) | (frames[1:] != frames[:-1])
        return ids[keep], frames[keep], xy[keep]

    def take_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`arrays()`, handed over: the table keeps its colours and ids but no longer holds the observations
        (the back end's copy is the only one, which keeps a long clip's peak memory down)."""
        out = self.arrays()
        self._blocks, self._used = [], BLOCK_ROWS
        return out

    @property
    def colors(self) -> np.ndarray:
        return np.concatenate(self._rgb) if self._rgb else np.zeros((0, 3), np.uint8)
