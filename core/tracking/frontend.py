"""2D front end: pyramidal KLT from frame to frame, each track then aligned against its reference patch
(affine, gain/bias invariant), a forward-backward check where the two disagree, grid re-detection and
descriptor re-finding of lost tracks. Streams frames; keeps one remembered view.

A blurred frame (a jerk of a hand-held phone) loses many tracks at once; they are retried in the next few
frames from their last good view and re-confirmed on their reference patches, so a track spans the blur
instead of restarting after it (shake_960: ATE 0.115 -> 0.069 % of the path, as long tracks are what tie
distant frames together).

Frame-to-frame KLT accumulates its per-frame error as a random walk (about 0.1 px per frame on
rendered or sensor-noisy footage, 0.5 px after 20 frames, enough to bias rotations by a few per
cent), and a translation-only match against an older view drifts with the patch's perspective
distortion (bench/track_drift.py). Each track therefore keeps the patch where it started and is
aligned to it with an affine warp (core.tracking.patch_align), so its error stays that of one match.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from . import patch_align, relocalize
from .tracks import TrackTable

_LK = dict(winSize=(21, 21), maxLevel=3,
           criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))


@dataclass
class FrontEndResult:
    tracks: TrackTable
    frames: list[int]
    textureless_frames: list[int] = field(default_factory=list)
    refound_frames: list[int] = field(default_factory=list)  # tracks continued by descriptor matching
    lost_frames: list[int] = field(default_factory=list)  # tracking broke and nothing was re-found


@dataclass
class _Suspended:
    """Tracks lost at one frame (motion blur, a failed forward-backward check), kept for a retry: their
    last good positions, that frame's image and their reference patches."""

    frame: int
    gray: np.ndarray
    xy: np.ndarray
    ids: np.ndarray
    patches: patch_align.Patches
    next_id: int  # tracks with this id or larger started after the loss


class FrontEnd:
    """Feeds frames one at a time; `finish()` returns the track table."""

    #: A track is kept on its reference patch only while the aligned patch still correlates this well
    #: with it (zero-normalised cross-correlation); below it the appearance changed and the track
    #: restarts its patch where it is.
    MIN_ZNCC = 0.8
    #: Largest change of scale of a reference patch (its affine warp's singular values) before restarting it.
    MAX_PATCH_SCALE = 1.6
    #: Sensor noise (grey levels) above which footage gets the large reference patch whatever its size.
    NOISY_SIGMA = 2.0
    #: When a frame loses this fraction of the live tracks at once (motion blur, a jerk: a cause the whole frame
    #: shares), its lost tracks are retried in the next RETRY_FRAMES frames from their last good view before they
    #: end. Ordinary losses are local (occlusion, a patch across a depth edge) and end at once: clean clips lose
    #: 1-4 % of their tracks a frame, shake_960's blurred frames 5-70 % (median 16 %).
    FRAME_WIDE_LOSS = 0.08
    RETRY_FRAMES = 4
    #: From the first frame-wide loss on, the front end keeps this many times more tracks: a blurred frame keeps
    #: only a fraction of them, and the poses around it rest on what survives (shake_960: ATE 0.080 -> 0.061 %
    #: of the path, COLMAP's 0.068 %, for about twice the tracking time). Clips without blur never reach it.
    BLUR_BUDGET_FACTOR = 5.0 / 3.0

    def __init__(self, width: int, height: int, max_tracks: int = 900, cells_long_side: int = 20,
                 fb_max_px: float = 0.7, relocalize_frames: int = 30, agree_px: float = 1.0,
                 described_views: int = 4, patch_radius: int | None = None, patch_step: int | None = None) -> None:
        self.size = (width, height)
        self.cell = max(width, height) / cells_long_side
        self.grid = (int(np.ceil(width / self.cell)), int(np.ceil(height / self.cell)))
        self._set_budget(max_tracks)
        self.budget_raised = False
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
        self.agree_px = agree_px
        self._patch_shape = (patch_radius, patch_step)  # chosen on the first frame where not given
        self.patch_radius: int | None = None
        self.patch_grid: np.ndarray | None = None
        self.patches: patch_align.Patches | None = None  # per live track: its reference patch
        self.gray_f: np.ndarray | None = None  # the current frame as float32 (patch sampling)
        self.remembered: relocalize.View | None = None  # last good view while tracking is broken
        self.described: list[relocalize.View] = []  # the last few frames described for re-finding
        self.described_views = described_views
        self.suspended: list[_Suspended] = []

    def add_frame(self, frame: int, bgr: np.ndarray) -> None:
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
        self.result.frames.append(frame)
        # a slight blur: patches are sampled every other pixel, and it averages sensor noise
        self.gray_f = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 0.8)
        if self.patch_grid is None:
            self._choose_patch(gray)
        if self.prev_gray is not None and len(self.pts):
            self._flow(gray)
        if self.suspended:
            self._retry(frame, gray)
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

    def finish(self) -> FrontEndResult:
        if self.remembered is not None:  # broken to the end (a cut, or blur until the clip ends)
            self.result.lost_frames.append(self.remembered.frame)
            self.remembered = None
        return self.result

    # -- steps ---------------------------------------------------------------------------------
    def _flow(self, gray: np.ndarray) -> None:
        """Frame-to-frame KLT, alignment against the reference patches, and a forward-backward check
        where needed.

        A track whose aligned reference patch agrees with its frame-to-frame position has been
        measured twice and is kept at the aligned position; only the others pay for the backward
        KLT pass, which drops the inconsistent ones, and the survivors restart their patch here.
        """
        start_xy, start_ids, start_patches = self.pts, self.ids, self.patches  # the lost rows keep these
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev_gray, gray, self.pts.reshape(-1, 1, 2), None, **_LK)
        p1 = p1.reshape(-1, 2)
        w, h = self.size
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
        ok = (st.ravel() == 1) & inside
        lost = ~ok & inside  # over the tracks at the frame's start; those that left the image do not count
        p0 = self.pts[ok]
        self.pts, self.ids = p1[ok].astype(np.float32), self.ids[ok]
        if not ok.all():
            self.patches = self.patches.take(ok)
        confirmed = self._align_patches()
        check = np.flatnonzero(~confirmed)
        keep = np.ones(len(self.pts), bool)
        if len(check):
            back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.prev_gray, self.pts[check].reshape(-1, 1, 2), None, **_LK)
            fb = np.linalg.norm(back.reshape(-1, 2) - p0[check], axis=1)
            keep[check] = (st2.ravel() == 1) & (fb < self.fb_max_px)
            restart = check[keep[check]]
            if len(restart):  # appearance changed: continue from here with a new reference patch
                self.patches.put(restart, patch_align.make(self.gray_f, self.pts[restart], self.patch_grid))
        if not keep.all():
            lost[np.flatnonzero(ok)[~keep]] = True
            self.pts, self.ids = self.pts[keep], self.ids[keep]
            self.patches = self.patches.take(keep)
        if lost.sum() >= self.FRAME_WIDE_LOSS * len(start_xy):  # a batch `_retry` can continue
            if not self.budget_raised:
                self._set_budget(int(round(self.max_tracks * self.BLUR_BUDGET_FACTOR)))
                self.budget_raised = True
            self.suspended.append(_Suspended(self.prev_frame, self.prev_gray, start_xy[lost], start_ids[lost],
                                             start_patches.take(lost), self.table.next_id))

    def _set_budget(self, max_tracks: int) -> None:
        """Up to max_tracks live tracks, spread over the grid cells (`per_cell` each, `min_dist` apart)."""
        self.max_tracks = max_tracks
        self.per_cell = max(1, int(round(max_tracks / (self.grid[0] * self.grid[1]))))
        self.min_dist = max(4.0, self.cell / (2.0 * np.sqrt(self.per_cell)))

    def _retry(self, frame: int, gray: np.ndarray) -> None:
        """Track each suspended batch from its last good view into this frame and re-confirm it against its
        reference patches, as a live track is confirmed (`_align_patches`); the confirmed ones continue
        their ids here (their lost frames stay a gap), replacing any newer track started on the same spot.
        The others wait for the next frame, until RETRY_FRAMES have passed."""
        w, h = self.size
        waiting = []
        for batch in self.suspended:
            if batch.frame == self.prev_frame:  # lost just now: tried from the next frame on
                waiting.append(batch)
                continue
            if frame - batch.frame > self.RETRY_FRAMES + 1:
                continue  # retried long enough: these tracks end
            p1, st, _ = cv2.calcOpticalFlowPyrLK(batch.gray, gray, batch.xy.reshape(-1, 1, 2), None, **_LK)
            p1 = p1.reshape(-1, 2)
            tracked = np.flatnonzero((st.ravel() == 1) & (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1)
                                     & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
                                     & ~np.isin(batch.ids, self.ids))  # not re-found meanwhile by descriptors
            found = np.zeros(len(p1), bool)
            if len(tracked):
                patches = batch.patches.take(tracked)
                xy, linear, zncc = patch_align.align(self.gray_f, patches, p1[tracked], self.patch_grid)
                agree = self._agrees(p1[tracked], xy, linear, zncc)
                found[tracked[agree]] = True
                if agree.any():
                    self._rejoin(xy[agree], batch.ids[found], patches.take(agree), linear[agree], batch.next_id)
            if not found.all():
                rest = ~found
                waiting.append(_Suspended(batch.frame, batch.gray, batch.xy[rest], batch.ids[rest],
                                          batch.patches.take(rest), batch.next_id))
        self.suspended = waiting

    def _rejoin(self, xy, ids, patches, linear, started_after: int) -> None:
        """Live tracks again; a track started since the loss within 1.5 px of one is the same point and ends."""
        if len(self.pts):
            near = np.linalg.norm(self.pts[:, None] - xy[None], axis=2).min(axis=1) < 1.5
            dup = near & (self.ids >= started_after)
            if dup.any():
                self.pts, self.ids = self.pts[~dup], self.ids[~dup]
                self.patches = self.patches.take(~dup)
        patches.linear[:] = linear
        self.pts = np.vstack([self.pts, np.asarray(xy, np.float32)])
        self.ids = np.concatenate([self.ids, ids])
        self.patches = self.patches.extend(patches)

    def _align_patches(self) -> np.ndarray:
        """Align every live track's reference patch, starting from its frame-to-frame position: the
        mask of tracks that agree with it (moved onto the aligned position)."""
        if not len(self.pts):
            return np.zeros(0, bool)
        xy, linear, zncc = patch_align.align(self.gray_f, self.patches, self.pts, self.patch_grid)
        agree = self._agrees(self.pts, xy, linear, zncc)
        self.pts[agree] = xy[agree]
        self.patches.linear[agree] = linear[agree]
        return agree

    def _agrees(self, start: np.ndarray, xy: np.ndarray, linear: np.ndarray, zncc: np.ndarray) -> np.ndarray:
        """Mask of aligned reference patches that confirm the positions they started from: the patch still
        correlates, the alignment stayed within agree_px, its scale change is plausible, it is in the image."""
        largest, smallest = _singular_values_2x2(linear)
        w, h = self.size
        return ((zncc >= self.MIN_ZNCC) & (np.linalg.norm(xy - start, axis=1) < self.agree_px)
                & (largest < self.MAX_PATCH_SCALE) & (smallest > 1 / self.MAX_PATCH_SCALE)
                & (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1))

    def _choose_patch(self, gray: np.ndarray) -> None:
        """Reference patches 21 px wide at 960 px and in proportion on smaller frames, unless the footage is
        noisy: a large patch averages noise away, a small one straddles fewer depth edges and stays closer to
        affine (bench/track_drift.py). Patches 13 px wide or more are sampled every other pixel: on 640 px
        clips that costs the front end 30 % less time than every pixel, at the same accuracy (quick_orbit_640
        ATE 0.027 -> 0.026 % of the path, drift 0.033 -> 0.025 px; quick_pan_640 jitter 0.014 -> 0.019 px)."""
        radius, step = self._patch_shape
        if radius is None:
            radius = int(np.clip(round(10 * max(self.size) / 960), 3, 10))
            if noise_sigma(gray) > self.NOISY_SIGMA:
                radius = 10
        step = step or (2 if radius >= 6 else 1)
        self.patch_radius = radius
        self.patch_grid = patch_align.offsets(radius, step)
        self.patches = patch_align.empty(self.patch_grid)

    def _refind(self, frame: int, bgr: np.ndarray, cur: relocalize.View, broken: bool) -> None:
        """Continue lost tracks by SIFT matching against the previous frame or a remembered view,
        then against a few earlier described views (photo sets: tracks that skip an image)."""
        if broken and self.remembered is None:
            last = self.described[-1] if self.described else None
            if last is not None and last.frame == self.prev_frame:  # described last frame already
                self.remembered = last
            else:
                self.remembered = relocalize.describe(self.prev_frame, self.prev_gray)
            relocalize.snap(self.remembered, *self.table.in_frame(self.prev_frame))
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
            self._append(cur.xy[ib[keep]], old_ids[keep])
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
            self._append(corners, self.table.new_tracks(_sample_rgb(bgr, corners)))

    def _append(self, xy: np.ndarray, ids: np.ndarray) -> None:
        """Start tracking points of the current frame (new or re-found tracks), their reference patches here."""
        xy = np.asarray(xy, np.float32).reshape(-1, 2)
        self.pts = np.vstack([self.pts, xy])
        self.ids = np.concatenate([self.ids, ids])
        self.patches = self.patches.extend(patch_align.make(self.gray_f, xy, self.patch_grid))


def _singular_values_2x2(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest and smallest singular values of (N, 2, 2) matrices in closed form (a batched SVD of
    tiny matrices costs more than the rest of the check)."""
    e = 0.5 * (m[:, 0, 0] + m[:, 1, 1])
    f = 0.5 * (m[:, 0, 0] - m[:, 1, 1])
    g = 0.5 * (m[:, 1, 0] + m[:, 0, 1])
    h = 0.5 * (m[:, 1, 0] - m[:, 0, 1])
    q, r = np.hypot(e, h), np.hypot(f, g)
    return q + r, np.abs(q - r)


def noise_sigma(gray: np.ndarray) -> float:
    """Sensor noise (grey levels) of an image from the median response of a filter that cancels
    smooth image content (Immerkær 1996, with a median for robustness to texture)."""
    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    response = cv2.filter2D(gray.astype(np.float32), -1, kernel)[1:-1, 1:-1]
    return float(1.4826 * np.median(np.abs(response)) / 6.0)


def _sample_rgb(bgr: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = bgr.shape[:2]
    x = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
    px = bgr[y, x]
    if px.ndim == 1:
        return np.repeat(px[:, None], 3, axis=1)
    return px[:, ::-1]
