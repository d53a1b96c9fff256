"""Incremental 6-DoF structure from motion over the track table.

Keyframes are solved first (two-view init, PnP registration, triangulation, local and periodic
global bundle adjustment with focal/k1 self-calibration); every other frame is then registered
by PnP against the map and refined, and a final bundle adjustment polishes the whole track.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import numpy as np

from ..progress import check_cancel
from . import geometry
from .bundle import CameraModel, bundle_adjust, reprojection_errors
from .observations import Observations

#: A frame's PnP pose is accepted when at least this share of its 2D-3D matches agree with it ...
MIN_INLIER_SHARE = 0.5
#: ... or when at least BLURRED_MIN_INLIERS agree and they are at least BLURRED_MIN_SHARE of the matches: in a
#: blurred stretch, half of the tracks drift past the inlier threshold while a hundred still fix the pose, and
#: rejecting such a keyframe left every later one without triangulated points (shake_b_960: 39 of 60 frames
#: registered, 60 of 60 with it; no clean clip has a keyframe below half).
BLURRED_MIN_INLIERS = 60
BLURRED_MIN_SHARE = 0.3


@dataclass
class MapperSettings:
    max_reprojection_px: float = 2.0
    min_triangulation_angle_deg: float = 1.0
    min_init_angle_deg: float = 2.0
    refine_focal: bool = True
    refine_k1: bool = True
    local_window: int = 6
    local_constant: int = 30  # nearest outside keyframes held constant in a local adjustment
    global_window: int = 40  # keyframes a "global" adjustment varies: bounds its memory on long clips
    bundle_all_frames: bool = True
    final_window: int = 120  # frames one final adjustment varies: bounds its memory on long clips
    final_iterations: int = 10  # the final adjustment starts near its optimum: more changed no pose
    final_thin: int = 2  # observations of in-between frames the final adjustment solves with: 1 in final_thin
    final_thin_min_side_px: int = 640  # frames smaller than this are not thinned (each track's noise counts)
    #: The final adjustment's Cauchy loss scale over the median reprojection error before it. A fixed 1 px is
    #: several times these footages' typical residual (0.17-0.33 px median), so their outlying observations
    #: still bent the track; at half the median they are discounted (ATE, % of the path: orbit_320 0.172 ->
    #: 0.090, walk_320 0.222 -> 0.145, demo_480 0.050 -> 0.028, orbit_960d 0.014 -> 0.011; drift lower on every
    #: clip, jitter 0.03 -> 0.04 px; shake and photo sets within +-5 %).
    final_loss_per_median: float = 0.5


@dataclass
class InitPair:
    frame_a: int
    frame_b: int
    view: geometry.TwoView
    rows_a: np.ndarray
    rows_b: np.ndarray


def find_init_pair(obs: Observations, keyframes: list[int], K: np.ndarray, min_angle_deg: float,
                   max_candidates: int = 6) -> tuple[InitPair | None, float]:
    """The first keyframe pair with a clear 6-DoF signal; also returns the best angle seen.

    Each start keyframe's farthest candidate is tried first: parallax grows with the baseline, so
    when it is degenerate, sees less than half the angle needed, or a homography explains it (a
    rotation, or a plane), the nearer candidates are not tried: a tripod clip then costs one
    two-view solve per start keyframe instead of max_candidates."""
    best_angle = 0.0
    for i, a in enumerate(keyframes[:-1]):
        candidates = []
        for b in keyframes[i + 1: i + 1 + max_candidates]:
            ra, rb = obs.common(a, b)
            if len(ra) < 50:
                break
            candidates.append((b, ra, rb))
        best = None
        for j, (b, ra, rb) in enumerate(reversed(candidates)):
            view = geometry.two_view(obs.xy[ra], obs.xy[rb], K)
            if view is not None:
                best_angle = max(best_angle, view.median_angle_deg)
            if j == 0 and (view is None or view.median_angle_deg < 0.5 * min_angle_deg
                           or view.homography_ratio > 0.95):
                break
            if view is None:
                continue
            if view.median_angle_deg < min_angle_deg or view.inliers.sum() < 50 or view.homography_ratio > 0.95:
                continue
            score = view.inliers.sum() * min(view.median_angle_deg, 2 * min_angle_deg)
            if best is None or score > best[0] or score == best[0] and b < best[1].frame_b:
                best = (score, InitPair(a, b, view, ra, rb))
        if best is not None:
            return best[1], best_angle
        if i >= 20:  # 20 starting keyframes without parallax: give up on a 6-DoF solve
            break
    return None, best_angle


@dataclass
class Map:
    cam: CameraModel
    obs: Observations
    settings: MapperSettings
    poses: dict = field(default_factory=dict)  # frame -> (R, t) cam_from_world
    point_of_track: np.ndarray = None
    X: np.ndarray = None
    point_track: np.ndarray = None
    alive: np.ndarray = None
    bad_obs: np.ndarray = None
    xy_und: np.ndarray = None
    keyframes: set = field(default_factory=set)
    selection: dict = field(default_factory=dict)  # which intrinsics model the data supports
    points_per_chunk: int = 2000
    loss_scale_px: float = 1.0  # Cauchy loss scale of the adjustments (`final_adjust` sets it from the residuals)

    def __post_init__(self) -> None:
        self.point_of_track = np.full(self.obs.n_tracks, -1, np.int64)
        self.X = np.zeros((0, 3))
        self.point_track = np.zeros(0, np.int64)
        self.alive = np.zeros(0, bool)
        self.bad_obs = np.zeros(len(self.obs.track), bool)
        self.update_undistorted()

    def update_undistorted(self) -> None:
        self.xy_und = self.cam.undistort(self.obs.xy)

    # -- points ------------------------------------------------------------------------------------
    def add_points(self, tracks: np.ndarray, X: np.ndarray) -> None:
        base = len(self.X)
        self.X = np.vstack([self.X, X])
        self.point_track = np.concatenate([self.point_track, tracks])
        self.alive = np.concatenate([self.alive, np.ones(len(tracks), bool)])
        self.point_of_track[tracks] = np.arange(base, base + len(tracks))

    def rows_with_points(self, frames) -> np.ndarray:
        """Good observation rows of the given frames whose track has a live point."""
        rows = np.concatenate([self.obs.rows(f) for f in frames]) if len(frames) else np.zeros(0, np.int64)
        pts = self.point_of_track[self.obs.track[rows]]
        return rows[(pts >= 0) & ~self.bad_obs[rows]]

    def triangulate_new(self, frame: int, candidates) -> int:
        """Triangulate tracks seen in `frame` and in another registered frame of `candidates`."""
        s = self.settings
        rows = self.obs.rows(frame)
        rows = rows[(self.point_of_track[self.obs.track[rows]] < 0) & ~self.bad_obs[rows]]
        if not len(rows):
            return 0
        K = self.cam.K
        others = [f for f in candidates if f != frame and f in self.poses]
        if not others:
            return 0
        # for each track the registered frame farthest in time from `frame` (widest baseline)
        other_rows = np.concatenate([self.obs.rows(f) for f in others])
        other_rows = other_rows[np.isin(self.obs.track[other_rows], self.obs.track[rows]) & ~self.bad_obs[other_rows]]
        if not len(other_rows):
            return 0
        dist = np.abs(self.obs.frame[other_rows] - frame)
        order = np.lexsort((-dist, self.obs.track[other_rows]))
        other_rows = other_rows[order]
        first = np.ones(len(other_rows), bool)
        first[1:] = self.obs.track[other_rows][1:] != self.obs.track[other_rows][:-1]
        other_rows = other_rows[first]
        lookup = dict(zip(self.obs.track[other_rows].tolist(), other_rows.tolist()))
        rows = np.array([r for r in rows if int(self.obs.track[r]) in lookup], np.int64)
        if not len(rows):
            return 0
        orows = np.array([lookup[int(self.obs.track[r])] for r in rows], np.int64)
        R0, t0 = self.poses[frame]
        R1 = np.stack([self.poses[int(f)][0] for f in self.obs.frame[orows]])
        t1 = np.stack([self.poses[int(f)][1] for f in self.obs.frame[orows]])
        n = len(rows)
        X = geometry.triangulate_pairs(K, np.broadcast_to(R0, (n, 3, 3)), np.broadcast_to(t0, (n, 3)),
                                       R1, t1, self.xy_und[rows], self.xy_und[orows])
        c0 = -R0.T @ t0
        c1 = -np.einsum("nji,nj->ni", R1, t1)
        angle = geometry.triangulation_angle_deg(c0, c1, X)
        ok = np.isfinite(X).all(axis=1) & (angle >= s.min_triangulation_angle_deg)
        for Rv, tv, rr in ((np.broadcast_to(R0, (n, 3, 3)), np.broadcast_to(t0, (n, 3)), rows), (R1, t1, orows)):
            cam_pts = np.einsum("nij,nj->ni", Rv, np.nan_to_num(X)) + tv
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = cam_pts[:, :2] / cam_pts[:, 2:3] * self.cam.f + [self.cam.cx, self.cam.cy]
            ok &= (cam_pts[:, 2] > 0) & (np.linalg.norm(uv - self.xy_und[rr], axis=1) < s.max_reprojection_px)
        self.add_points(self.obs.track[rows[ok]], X[ok])
        return int(ok.sum())

    # -- registration ------------------------------------------------------------------------------
    def register(self, frame: int, min_inliers: int = 12, seed_from_neighbour: bool = False) -> bool:
        """PnP against the map; seed_from_neighbour starts from the nearest registered frame's pose."""
        rows = self.rows_with_points([frame])
        if len(rows) < min_inliers:
            return False
        X = self.X[self.point_of_track[self.obs.track[rows]]]
        seed = None
        if seed_from_neighbour and self.poses:
            seed = self.poses[min(self.poses, key=lambda f: abs(f - frame))]
        res = geometry.pnp(X, self.xy_und[rows], self.cam.K, self.settings.max_reprojection_px, min_inliers, seed)
        if res is None:
            return False
        R, t, inliers = res
        share = inliers.mean()
        if share < MIN_INLIER_SHARE and not (inliers.sum() >= BLURRED_MIN_INLIERS and share >= BLURRED_MIN_SHARE):
            return False
        self.poses[frame] = (R, t)
        self.bad_obs[rows[~inliers]] = True
        return True

    # -- bundle adjustment -------------------------------------------------------------------------
    def constant_neighbours(self, window, solved, limit: int | None = None) -> list[int]:
        """Solved frames outside the window that see its points (they hold the window in place).

        With a limit, only the nearest in time: long KLT tracks make every keyframe of a long clip
        a neighbour, and far ones add residuals (and time) without holding the window any better.
        """
        seen = np.unique(self.obs.track[self.rows_with_points(window)])
        inside = set(window)
        found = [f for f in solved if f not in inside and np.isin(self.obs.tracks_in(f), seen).any()]
        if limit is not None and len(found) > limit:
            lo, hi = min(window), max(window)
            found = sorted(sorted(found, key=lambda f: max(lo - f, f - hi))[:limit])
        return found

    def adjust(self, variable_frames, constant_frames=(), refine_intrinsics: bool = False,
               max_iterations: int = 30, fix_gauge: bool = True, point_ids: np.ndarray | None = None,
               thin: int = 1) -> None:
        """Bundle-adjust the points seen in variable_frames (or the given points); constant_frames only constrain.

        thin > 1 solves with about 1/thin of the observations outside the keyframes (`_thinned`);
        the outlier filter still judges every row.
        """
        s = self.settings
        if not len(variable_frames) and point_ids is not None and len(point_ids) > self.points_per_chunk:
            for chunk in np.array_split(point_ids, int(np.ceil(len(point_ids) / self.points_per_chunk))):
                self.adjust([], constant_frames, point_ids=chunk, max_iterations=max_iterations)
            return  # structure only: every point is independent, so chunks bound the problem size
        if point_ids is None:
            var_rows = self.rows_with_points(variable_frames)
            point_ids = np.unique(self.point_of_track[self.obs.track[var_rows]])
        point_ids = point_ids[self.alive[point_ids]]
        frames = list(variable_frames) + [f for f in constant_frames if f not in set(variable_frames)]
        rows = self.rows_with_points(frames)
        rows = rows[np.isin(self.point_of_track[self.obs.track[rows]], point_ids)]
        if not len(rows):
            return
        frame_index = {f: i for i, f in enumerate(frames)}
        point_index = np.full(len(self.X), -1, np.int64)
        point_index[point_ids] = np.arange(len(point_ids))
        frames_arr = np.array(frames)
        order = np.argsort(frames_arr)
        obs_cam = order[np.searchsorted(frames_arr[order], self.obs.frame[rows])]
        obs_pt = point_index[self.point_of_track[self.obs.track[rows]]]
        R = np.stack([self.poses[f][0] for f in frames])
        t = np.stack([self.poses[f][1] for f in frames])
        constant = np.zeros(len(frames), bool)
        constant[len(variable_frames):] = True
        refine = refine_intrinsics and (s.refine_focal or s.refine_k1)
        solve = np.ones(len(rows), bool)
        if thin > 1:
            solve = self._thinned(rows, thin)
        cam, R, t, X = bundle_adjust(
            self.cam, R, t, self.X[point_ids], obs_cam[solve], obs_pt[solve], self.obs.xy[rows[solve]],
            constant_cams=constant, refine_focal=refine and s.refine_focal, refine_k1=refine and s.refine_k1,
            max_iterations=max_iterations, fix_gauge=fix_gauge, loss_scale_px=self.loss_scale_px)
        for f, i in frame_index.items():
            self.poses[f] = (R[i], t[i])
        self.X[point_ids] = X
        if refine:
            self.cam = cam
            self.update_undistorted()
        self.filter(rows, obs_cam, obs_pt, point_ids, R, t)

    def _thinned(self, rows: np.ndarray, thin: int) -> np.ndarray:
        """Mask of the rows a thinned adjustment solves with.

        Consecutive video frames see a track almost alike, so most of its observations add time, not
        constraint. Kept: every keyframe row; each track's first and last row (its whole baseline);
        and pairs of consecutive rows, one pair in thin, staggered by track, so each frame keeps 1/thin
        of its tracks and neighbouring frames share some (every other row alone would split the frames
        into two sets with no track in common, each with a gauge of its own).
        """
        track, frame = self.obs.track[rows], self.obs.frame[rows]
        first = np.full(self.obs.n_tracks, np.iinfo(np.int64).max)
        last = np.full(self.obs.n_tracks, -1)
        np.minimum.at(first, track, frame)
        np.maximum.at(last, track, frame)
        return (np.isin(frame, list(self.keyframes)) | ((frame + track) % (2 * thin) < 2)
                | (frame == first[track]) | (frame == last[track]))

    def filter(self, rows, obs_cam, obs_pt, point_ids, R, t) -> None:
        """Drop observations beyond the reprojection threshold and points left with < 2 views."""
        err = reprojection_errors(self.cam, R, t, self.X[point_ids], obs_cam, obs_pt, self.obs.xy[rows])
        self.bad_obs[rows[err > self.settings.max_reprojection_px]] = True
        good = ~self.bad_obs[rows]
        counts = np.bincount(obs_pt[good], minlength=len(point_ids))
        dead = point_ids[counts < 2]
        self.alive[dead] = False
        self.point_of_track[self.point_track[dead]] = -1

    def refine_motion(self, frames) -> None:
        """Motion-only refinement of each frame's pose on all its good observations (map held)."""
        for f in frames:
            rows = self.rows_with_points([f])
            if len(rows) >= 6:
                X = self.X[self.point_of_track[self.obs.track[rows]]]
                self.poses[f] = geometry.refine_pose(X, self.xy_und[rows], self.cam.K, *self.poses[f])

    def refine_structure(self, frames, rows_per_run: int = 131072) -> None:
        """Structure-only refinement of the live points on all good observations of frames (poses held).

        The points are independent, so they are worked in runs of consecutive ids with about rows_per_run
        observations each: a whole clip's row indices, pixels and camera indices at once took ~60 bytes per
        observation (30 MB on a 600-frame clip, the tracker's peak)."""
        point = self.point_of_track[self.obs.track].astype(np.int32)
        good = (point >= 0) & ~self.bad_obs & np.isin(self.obs.frame, np.asarray(frames))
        good[good] = self.alive[point[good]]
        if not good.any():
            return
        ends = np.cumsum(np.bincount(point[good], minlength=len(self.X)))
        frames_arr = np.array(sorted(self.poses))
        R = np.stack([self.poses[int(f)][0] for f in frames_arr])
        t = np.stack([self.poses[int(f)][1] for f in frames_arr])
        for lo, hi in geometry.point_runs(ends, rows_per_run):
            rows = np.flatnonzero(good & (point >= lo) & (point < hi))
            if not len(rows):
                continue
            point_ids, obs_pt = np.unique(point[rows], return_inverse=True)
            obs_cam = np.searchsorted(frames_arr, self.obs.frame[rows])
            self.X[point_ids] = geometry.refine_points(self.cam.K, R, t, self.X[point_ids], obs_cam, obs_pt,
                                                       self.xy_und[rows])
            self.filter(rows, obs_cam, obs_pt, point_ids, R, t)

    def median_error_px(self, frames, max_rows: int = 100_000) -> float:
        """Median reprojection error (px) of the good observations of `frames` (every k-th row of at most about
        max_rows: a median needs no more, and memory stays bounded on long clips)."""
        rows = self.rows_with_points(frames)
        rows = rows[::max(1, len(rows) // max_rows)]
        frames_arr = np.array(sorted(frames))
        R = np.stack([self.poses[int(f)][0] for f in frames_arr])
        t = np.stack([self.poses[int(f)][1] for f in frames_arr])
        err = reprojection_errors(self.cam, R, t, self.X, np.searchsorted(frames_arr, self.obs.frame[rows]),
                                  self.point_of_track[self.obs.track[rows]], self.obs.xy[rows])
        err = err[np.isfinite(err)]
        return float(np.median(err)) if len(err) else 1.0

    def registered(self) -> list[int]:
        return sorted(self.poses)

    def copy(self) -> "Map":
        c = copy.copy(self)
        c.poses = dict(self.poses)
        c.keyframes = set(self.keyframes)
        for name in ("point_of_track", "X", "point_track", "alive", "bad_obs"):
            setattr(c, name, getattr(self, name).copy())
        return c  # xy_und is shared: it is only ever replaced (update_undistorted), never written into

    def truncated_cost(self, rows: np.ndarray, cap_px: float) -> float:
        """Mean squared reprojection error over rows, each capped at cap_px (outliers count alike)."""
        pts = self.point_of_track[self.obs.track[rows]]
        err = np.full(len(rows), cap_px)
        ok = (pts >= 0) & self.alive[np.maximum(pts, 0)]
        r = rows[ok]
        R = np.stack([self.poses[int(f)][0] for f in self.obs.frame[r]])
        t = np.stack([self.poses[int(f)][1] for f in self.obs.frame[r]])
        uv = self.cam.project(R, t, self.X[pts[ok]])
        err[ok] = np.nan_to_num(np.linalg.norm(uv - self.obs.xy[r], axis=1), nan=cap_px)
        return float(np.mean(np.minimum(err, cap_px) ** 2))


def view_span_deg(m: Map, frames) -> float:
    """Largest angle between the viewing directions of two frames (roll about the axis does not count)."""
    axes = np.stack([m.poses[f][0][2] for f in frames])
    return float(np.degrees(np.arccos(np.clip((axes @ axes.T).min(), -1.0, 1.0))))


def select_intrinsics(m: Map, prior: CameraModel, frames: list[int], focal_gain: float = 0.02,
                      k1_gain: float = 0.1, min_span_deg: float = 10.0, max_points: int = 1200):
    """Choose between the focal prior, a free focal and a free focal + k1.

    The cost of a focal error is shallow (focal trades with depth relief), so a cost gain is a
    poor test: on a 30 deg orbit a focal 8 % off costs under 1 % more, yet the free focal lands
    within about 1 % of the truth from either side. The free focal is therefore taken whenever
    the views turn by min_span_deg (rotation is what makes focal observable) and it fits no worse,
    or else when it lowers the cost by focal_gain. k1 must lower the cost by a further k1_gain:
    with focal free, k1 absorbs depth and track errors and is kept only on clear evidence.
    Each candidate starts from its own intrinsics (the focal-only fit has k1 = 0), so a k1 picked
    up on the way cannot leak into a simpler model.

    The candidates are compared on an evenly strided subset of at most max_points points (the
    cameras and intrinsics are what is being compared, and they are fixed by far fewer points);
    the chosen model then gets one bundle adjustment over every point. Returns the chosen map
    and a summary dict.
    """
    s = m.settings
    live = np.unique(m.point_of_track[m.obs.track[m.rows_with_points(frames)]])
    subset = live[:: max(1, int(np.ceil(len(live) / max_points)))]
    rows = m.rows_with_points(frames)
    rows = rows[np.isin(m.point_of_track[m.obs.track[rows]], subset)]
    cap = 3.0 * s.max_reprojection_px
    span = view_span_deg(m, frames)
    candidates = [("prior", prior, False, False, 0.0)]  # as given: k1 = 0 unless a calibrated camera holds one
    if s.refine_focal:
        candidates.append(("focal", replace(m.cam, k1=0.0), True, False, focal_gain))
        if s.refine_k1:
            candidates.append(("focal+k1", None, True, True, k1_gain))
    best, best_cost, best_name, costs, focals = None, np.inf, "", {}, {}
    for name, start, focal, k1, gain in candidates:
        c = (best if start is None else m).copy()
        c.settings = replace(s, refine_focal=focal, refine_k1=k1)
        if start is not None:
            c.cam = start
            c.update_undistorted()
        c.adjust(frames, refine_intrinsics=focal, max_iterations=30, point_ids=subset)
        cost = c.truncated_cost(rows, cap)
        costs[name], focals[name] = cost, (c.cam.f, c.cam.k1)
        plausible = 0.5 < c.cam.f / prior.f < 2.0
        observable = name == "focal" and span >= min_span_deg and cost <= best_cost
        if best is None or plausible and (cost < (1.0 - gain) * best_cost or observable):
            best, best_cost, best_name = c, cost, name
    rest = np.setdiff1d(live, subset)
    if len(rest):  # the other points, with the chosen cameras and intrinsics held
        best.adjust([], frames, point_ids=rest, max_iterations=10)
    return best, {"intrinsics_model": best_name, "view_span_deg": round(span, 2),
                  "intrinsics_costs_px2": {k: round(v, 4) for k, v in costs.items()},
                  "intrinsics_candidates": {k: [round(f, 2), round(k1, 4)] for k, (f, k1) in focals.items()}}


def solve_full(obs: Observations, cam: CameraModel, keyframes: list[int], init: InitPair,
               settings: MapperSettings, progress, should_cancel, warnings: list) -> Map:
    """Keyframe SfM from the init pair, then every other frame; returns the solved map."""
    m = Map(cam, obs, replace(settings, refine_k1=False))  # k1 only through select_intrinsics
    a, b = init.frame_a, init.frame_b
    m.poses[a] = (np.eye(3), np.zeros(3))
    m.poses[b] = (init.view.R, init.view.t)
    m.keyframes.update((a, b))
    m.triangulate_new(b, [a])
    m.adjust([a, b], fix_gauge=True)

    later = [k for k in keyframes if k > a and k != b]
    earlier = [k for k in reversed(keyframes) if k < a]
    order = later + earlier
    last_global = 2
    failed = []
    for n, k in enumerate(order):
        check_cancel(should_cancel)
        progress(0.6 * n / max(len(order), 1), f"solving keyframe {k}")
        if not m.register(k):
            failed.append(k)
            continue
        m.keyframes.add(k)
        solved = sorted(m.keyframes)
        m.triangulate_new(k, solved)
        if len(m.keyframes) >= 1.5 * last_global:  # "global": every keyframe, or the nearest on long clips
            window = sorted(solved, key=lambda f: abs(f - k))[: settings.global_window]
            m.adjust(window, m.constant_neighbours(window, solved), refine_intrinsics=len(solved) >= 5,
                     max_iterations=30)
            last_global = len(m.keyframes)
        elif len(m.keyframes) % 2 == 0:  # local adjustment every second keyframe: the window holds both
            window = sorted(solved, key=lambda f: abs(f - k))[: settings.local_window]
            m.adjust(window, m.constant_neighbours(window, solved, settings.local_constant), max_iterations=15)
    if failed:
        warnings.append(f"{len(failed)} keyframe(s) could not be registered: {failed[:10]}")
    solved = sorted(m.keyframes)
    m.settings = settings
    m, m.selection = select_intrinsics(m, cam, solved)

    # every other frame: PnP against the keyframe map, then motion-only refinement
    others = [f for f in obs.frames.tolist() if f not in m.poses]
    for n, f in enumerate(others):
        if n % 20 == 0:
            check_cancel(should_cancel)
            progress(0.6 + 0.25 * n / max(len(others), 1), f"registering frame {f}")
        m.register(f, seed_from_neighbour=True)
    frames = m.registered()
    n_points = len(m.X)
    for f in frames:  # tracks that never spanned two keyframes, refined with the cameras held
        if f not in m.keyframes:
            m.triangulate_new(f, frames[:: max(1, len(frames) // 60)])
    progress(0.85, "final bundle adjustment")
    check_cancel(should_cancel)
    if settings.bundle_all_frames:
        final_adjust(m, frames)
    elif len(m.X) > n_points:
        m.adjust([], frames, point_ids=np.arange(n_points, len(m.X)), max_iterations=10)
    return m


def final_adjust(m: Map, frames: list[int]) -> None:
    """Bundle-adjust every registered frame with every point (not just the keyframes).

    Motion-only poses of the in-between frames and points seen from keyframes only leave the
    cloud up to ~2x off on narrow orbits and photo sets (bench/results/tracking.md); adjusting all
    observations together removes that. Long clips are adjusted in consecutive windows of final_window
    frames, each holding the half-window before it constant (already adjusted: the outlier filter may
    then judge its observations), so memory stays bounded; intrinsics are refined only when one window
    holds the whole clip. (Windows overlapping by half cost twice the time for no better track: ATE
    0.0071 vs 0.0072 % on a 240-frame orbit.) The adjustment solves with a thinned set of
    the in-between frames' observations (`Map.adjust`); each of those frames then gets a motion-only
    refinement on all of its observations, which gives back the pose precision thinning cost
    (jitter 0.06 -> 0.03 px on walk_960) at a fraction of the joint solve's time, and every point a
    structure-only one (the cloud: walk_960's worst plane normal 1.20 -> 0.71 deg, for 0.05 s).
    Its robust loss is scaled to the footage's own residuals (`MapperSettings.final_loss_per_median`).
    """
    s = m.settings
    m.loss_scale_px = s.final_loss_per_median * m.median_error_px(frames)
    between = [f for f in frames if f not in m.keyframes]
    # Not on photo sets (mostly keyframes, far apart: nothing to gain, and each view's observations count,
    # ATE 0.017 -> 0.022 % thinned) nor on small frames, where a track's pixel noise is a larger share of
    # the view (320 px orbit and walk: ATE +12-17 % thinned; 960 px: within +-10 % either way).
    video = len(between) >= 2 * (len(frames) - len(between))
    thin = s.final_thin if video and max(m.cam.width, m.cam.height) >= s.final_thin_min_side_px else 1
    if len(frames) <= s.final_window:
        m.adjust(frames, refine_intrinsics=True, max_iterations=s.final_iterations, thin=thin)
    else:
        held = max(1, s.final_window // 2)
        for start in range(0, len(frames), s.final_window):
            m.adjust(frames[start:start + s.final_window], frames[max(0, start - held):start],
                     max_iterations=s.final_iterations, thin=thin)
    if thin > 1:
        m.refine_motion(between)
        m.refine_structure(frames)
