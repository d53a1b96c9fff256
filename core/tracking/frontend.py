"""2D front end: pyramidal KLT with anchor re-alignment and a forward-backward check, grid re-detection and descriptor
re-finding of lost tracks. Streams frames; keeps a short ring of recent frames and one remembered view.

Frame-to-frame KLT accumulates its per-frame error as a random walk (about 0.1 px per frame on
rendered or sensor-noisy footage, i.e. 0.5 px after 20 frames, enough to bias rotations by a few
per cent). Each track is therefore re-aligned against its anchor: the frame where it started or was
last re-anchored, at most `anchor_frames` back, so its error stays that of one KLT step per anchor.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from . import relocalize
from .tracks import TrackTable

_LK = dict(winSize=(21, 21), maxLevel=3,
           criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
# anchored refinement starts at the frame-to-frame result: one pyramid level, tighter convergence (the
# window is chosen per clip, see FrontEnd.anchor_window)
_LK_ANCHOR = dict(maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.003))


@dataclass
class FrontEndResult:
    tracks: TrackTable
    frames: list[int]
    textureless_frames: list[int] = field(default_factory=list)
    refound_frames: list[int] = field(default_factory=list)  # tracks continued by descriptor matching
    lost_frames: list[int] = field(default_factory=list)  # tracking broke and nothing was re-found


class FrontEnd:
    """Feeds frames one at a time; `finish()` returns the track table."""

    #: Anchor windows (px): the small one unless the footage is noisy. The anchor view is up to anchor_frames
    #: away, and a translation-only match of a large patch across that much change of viewpoint drifts with
    #: the patch's perspective distortion (bench/track_drift.py: 21 px windows drift about twice as far over
    #: 20-40 frames as 11 px ones); under heavy sensor noise a small window averages too few pixels.
    ANCHOR_WINDOWS = (11, 21)
    #: Median KLT residual (mean absolute grey-level difference per pixel) above which footage is noisy.
    NOISY_RESIDUAL = 4.0

    def __init__(self, width: int, height: int, max_tracks: int = 900, cells_long_side: int = 20,
                 fb_max_px: float = 0.7, relocalize_frames: int = 30, anchor_frames: int = 10,
                 anchor_agree_px: float = 1.0, described_views: int = 4, anchor_window: int | None = None) -> None:
        self.size = (width, height)
        self.cell = max(width, height) / cells_long_side
        self.grid = (int(np.ceil(width / self.cell)), int(np.ceil(height / self.cell)))
        self.per_cell = max(1, int(round(max_tracks / (self.grid[0] * self.grid[1]))))
        self.min_dist = max(4.0, self.cell / (2.0 * np.sqrt(self.per_cell)))
        self.max_tracks = max_tracks
        self._row_cell = np.minimum((np.arange(height) / self.cell).astype(int), self.grid[1] - 1)
        self._col_cell = np.minimum((np.arange(width) / self.cell).astype(int), self.grid[0] - 1)
        self.fb_max_px = fb_max_px
        self.relocalize_frames = relocalize_frames
        self.table = TrackTable()
        self.result = FrontEndResult(self.table, [])
        self.prev_gray = None
        self.prev_frame = None
        self.pts = np.zeros((0, 2), np.float32)
        self.ids = np.zeros(0, np.int64)
        self.prev_count = 0
        self.anchor_frames = anchor_frames
        self.anchor_agree_px = anchor_agree_px
        self.ring: dict[int, np.ndarray] = {}  # frame -> gray, the last anchor_frames frames
        self.anchor = np.zeros(0, np.int64)  # per live track: its anchor frame ...
        self.anchor_xy = np.zeros((0, 2), np.float32)  # ... and its position there
        self.remembered: relocalize.View | None = None  # last good view while tracking is broken
        self.described: list[relocalize.View] = []  # the last few frames described for re-finding
        self.described_views = described_views
        self.anchor_window = anchor_window or self.ANCHOR_WINDOWS[0]
        # anchor residuals until the window is decided (None: decided, or fixed by the caller)
        self._residuals: list[np.ndarray] | None = [] if anchor_window is None else None

    def add_frame(self, frame: int, bgr: np.ndarray) -> None:
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
        self.result.frames.append(frame)
        if self.prev_gray is not None and len(self.pts):
            self._flow(frame, gray)
        broken = self.prev_count >= 40 and len(self.pts) < 0.4 * self.prev_count
        cur_view = None
        if broken or self.remembered is not None:
            cur_view = relocalize.describe(frame, gray, self.pts, self.ids)
            self._refind(frame, bgr, cur_view, broken)
        self._detect(gray, bgr)
        if len(self.pts) < 10:
            self.result.textureless_frames.append(frame)
        self.table.add(frame, self.ids, self.pts)
        self.prev_gray, self.prev_frame, self.prev_count = gray, frame, len(self.pts)
        self.ring[frame] = gray
        for old in [f for f in self.ring if f <= frame - self.anchor_frames]:
            del self.ring[old]

    def finish(self) -> FrontEndResult:
        if self.remembered is not None:  # broken to the end (a cut, or blur until the clip ends)
            self.result.lost_frames.append(self.remembered.frame)
            self.remembered = None
        return self.result

    # -- steps ---------------------------------------------------------------------------------
    def _flow(self, frame: int, gray: np.ndarray) -> None:
        """Frame-to-frame KLT, anchor re-alignment, and a forward-backward check where needed.

        A track whose anchor re-alignment agrees with its frame-to-frame position has been
        measured twice, from two frames, and kept; only the others (anchored on the previous
        frame, or disagreeing) pay for the backward KLT pass, which drops the inconsistent ones.
        """
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev_gray, gray, self.pts.reshape(-1, 1, 2), None, **_LK)
        p1 = p1.reshape(-1, 2)
        w, h = self.size
        ok = (st.ravel() == 1) & (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        p0 = self.pts[ok]
        self.pts, self.ids = p1[ok].astype(np.float32), self.ids[ok]
        self.anchor, self.anchor_xy = self.anchor[ok], self.anchor_xy[ok]
        confirmed, disagreed = self._refine_from_anchors(gray)
        check = np.flatnonzero(~confirmed)
        keep = np.ones(len(self.pts), bool)
        if len(check):
            back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.prev_gray, self.pts[check].reshape(-1, 1, 2), None, **_LK)
            fb = np.linalg.norm(back.reshape(-1, 2) - p0[check], axis=1)
            keep[check] = (st2.ravel() == 1) & (fb < self.fb_max_px)
        self.anchor[disagreed] = frame  # appearance changed: continue from here
        self.anchor_xy[disagreed] = self.pts[disagreed]
        self.pts, self.ids = self.pts[keep], self.ids[keep]
        self.anchor, self.anchor_xy = self.anchor[keep], self.anchor_xy[keep]
        stale = self.anchor <= frame - self.anchor_frames + 1
        self.anchor[stale] = frame
        self.anchor_xy[stale] = self.pts[stale]

    def _refine_from_anchors(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Re-align tracks against their anchor frame: masks of tracks that agree with their
        frame-to-frame position (moved onto the anchored one) and of tracks that disagree."""
        confirmed = np.zeros(len(self.pts), bool)
        disagreed = np.zeros(len(self.pts), bool)
        for a in np.unique(self.anchor).tolist():
            if a == self.prev_frame or a not in self.ring:
                continue
            sel = np.flatnonzero(self.anchor == a)
            guess = self.pts[sel].reshape(-1, 1, 2).copy()
            p, st, err = cv2.calcOpticalFlowPyrLK(self.ring[a], gray, self.anchor_xy[sel].reshape(-1, 1, 2),
                                                  guess, winSize=(self.anchor_window,) * 2, **_LK_ANCHOR)
            p = p.reshape(-1, 2)
            if self._residuals is not None:
                self._residuals.append(err.ravel()[st.ravel() == 1])
            agree = (st.ravel() == 1) & (np.linalg.norm(p - self.pts[sel], axis=1) < self.anchor_agree_px)
            self.pts[sel[agree]] = p[agree]
            confirmed[sel[agree]] = True
            disagreed[sel[~agree]] = True
        self._choose_anchor_window()
        return confirmed, disagreed

    def _choose_anchor_window(self, samples: int = 300) -> None:
        """Once enough tracks were re-aligned, keep the small window or, on noisy footage, switch to the
        large one for the rest of the clip (one choice per clip: a track switching between the two would
        jump between their different errors)."""
        if self._residuals is None:
            return
        res = np.concatenate(self._residuals) if self._residuals else np.zeros(0)
        if len(res) < samples:
            return
        if np.median(res) > self.NOISY_RESIDUAL:
            self.anchor_window = self.ANCHOR_WINDOWS[1]
        self._residuals = None

    def _refind(self, frame: int, bgr: np.ndarray, cur: relocalize.View, broken: bool) -> None:
        """Continue lost tracks by SIFT matching against the previous frame or a remembered view,
        then against a few earlier described views (photo sets: tracks that skip an image)."""
        if broken and self.remembered is None:
            last = self.described[-1] if self.described else None
            if last is not None and last.frame == self.prev_frame:  # described last frame already
                self.remembered = last
            else:
                self.remembered = relocalize.describe(self.prev_frame, self.prev_gray)
            relocalize.snap(self.remembered, *self._prev_positions())
        view = self.remembered
        ia, ib = relocalize.match(view, cur)
        if len(ia):
            self._continue(frame, bgr, view, cur, ia, ib)
            self.result.refound_frames.append(frame)
            self.remembered = None
            used = np.zeros(len(cur.xy), bool)
            used[ib] = True
            for older in self.described:
                if older.frame in (view.frame, frame):
                    continue
                ja, jb = relocalize.match(older, cur, exclude_b=used | (cur.track_ids >= 0))
                if len(ja):
                    self._continue(frame, bgr, older, cur, ja, jb)
                    used[jb] = True
        elif frame - view.frame > self.relocalize_frames:
            self.result.lost_frames.append(view.frame)
            self.remembered = None
        self.described = ([v for v in self.described if v.frame != frame] + [cur])[-self.described_views:]

    def _prev_positions(self) -> tuple[np.ndarray, np.ndarray]:
        ids, frames, xy = self.table.arrays()
        sel = frames == self.prev_frame
        return xy[sel], ids[sel]

    def _continue(self, frame, bgr, view, cur, ia, ib) -> None:
        """Matched features continue the view's tracks here (or start one at the view's frame)."""
        live = set(self.ids.tolist())
        old_ids = view.track_ids[ia].copy()
        fresh = old_ids < 0
        if fresh.any():  # matched features with no track yet start one at the remembered frame
            new_ids = self.table.new_tracks(_sample_rgb(bgr, cur.xy[ib[fresh]]))
            old_ids[fresh] = new_ids
            view.track_ids[ia[fresh]] = new_ids
            self.table.add(view.frame, new_ids, view.xy[ia[fresh]])
        keep = np.array([i not in live for i in old_ids.tolist()], bool)
        if keep.any():
            self._append(frame, cur.xy[ib[keep]], old_ids[keep])
        cur.track_ids[ib] = old_ids

    def _detect(self, gray: np.ndarray, bgr: np.ndarray) -> None:
        """New corners in grid cells that hold fewer tracks than their share."""
        gx, gy = self.grid
        cx = np.clip((self.pts[:, 0] / self.cell).astype(int), 0, gx - 1)
        cy = np.clip((self.pts[:, 1] / self.cell).astype(int), 0, gy - 1)
        counts = np.bincount(cy * gx + cx, minlength=gx * gy).reshape(gy, gx)
        starving = counts < self.per_cell
        if not starving.any() or len(self.pts) >= self.max_tracks:
            return
        mask = starving[self._row_cell[:, None], self._col_cell[None, :]].astype(np.uint8) * 255
        for p in self.pts:  # keep new corners away from live tracks
            cv2.circle(mask, (int(round(p[0])), int(round(p[1]))), int(self.min_dist), 0, -1)
        want = int(starving.sum()) * self.per_cell
        corners = cv2.goodFeaturesToTrack(gray, want, 0.01, self.min_dist, mask=mask, blockSize=5)
        if corners is None:
            return
        corners = corners.reshape(-1, 2)
        ccx = np.clip((corners[:, 0] / self.cell).astype(int), 0, gx - 1)
        ccy = np.clip((corners[:, 1] / self.cell).astype(int), 0, gy - 1)
        cell = ccy * gx + ccx
        # limit each cell to its share (goodFeaturesToTrack returns strongest first)
        rank = np.zeros(len(cell), int)
        seen: dict[int, int] = {}
        for i, c in enumerate(cell.tolist()):
            rank[i] = seen.get(c, 0)
            seen[c] = rank[i] + 1
        room = self.per_cell - counts.ravel()[cell]
        corners = corners[rank < room]
        if len(corners):
            self._append(self.result.frames[-1], corners, self.table.new_tracks(_sample_rgb(bgr, corners)))

    def _append(self, frame: int, xy: np.ndarray, ids: np.ndarray) -> None:
        """Start tracking points of this frame (new or re-found tracks), anchored here."""
        xy = np.asarray(xy, np.float32).reshape(-1, 2)
        self.pts = np.vstack([self.pts, xy])
        self.ids = np.concatenate([self.ids, ids])
        self.anchor = np.concatenate([self.anchor, np.full(len(ids), frame, np.int64)])
        self.anchor_xy = np.vstack([self.anchor_xy, xy])


def _sample_rgb(bgr: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = bgr.shape[:2]
    x = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
    px = bgr[y, x]
    if px.ndim == 1:
        return np.repeat(px[:, None], 3, axis=1)
    return px[:, ::-1]
