"""`track()`: footage in, `Reconstruction` out (front end → keyframes → 6-DoF or tripod solve)."""
from __future__ import annotations

import time
from contextlib import closing

import numpy as np

from ..blas import one_blas_thread
from ..camera import Intrinsics
from ..errors import TrackingError
from ..footage import MIN_TRACK_FRAMES, FootageInfo, iter_frames
from ..prefetch import prefetched
from ..progress import check_cancel, never_cancel, no_progress, sub_progress
from ..reconstruction import Reconstruction
from .bundle import CameraModel, reprojection_errors
from .frontend import FrontEnd
from .keyframes import max_motion_px, select_keyframes
from .mapper import MapperSettings, find_init_pair, solve_full
from .moving import moving_tracks
from .observations import Observations
from .options import TrackOptions
from .tripod import solve_tripod


@one_blas_thread
def track(info: FootageInfo, options: TrackOptions | None = None, progress=no_progress,
          should_cancel=never_cancel) -> Reconstruction:
    """Solve the camera of a clip; raises TrackingError when the footage cannot give a trustworthy track."""
    opt = options or TrackOptions()
    timings: dict[str, float] = {}
    warnings: list[str] = []
    start = opt.frame_start or 1
    end = opt.frame_end or info.frame_count
    if start < 1 or end > info.frame_count or start > end:
        raise TrackingError(f"frame range {start}..{end} is outside the footage (1..{info.frame_count})")
    if end - start + 1 < MIN_TRACK_FRAMES:
        raise TrackingError(f"only {end - start + 1} frame(s) in {start}..{end}: at least {MIN_TRACK_FRAMES} are "
                            "needed to track")
    scale = min(1.0, opt.proxy_max_side / max(info.width, info.height))
    prior = _prior_intrinsics(opt, info).scaled(scale)
    k1 = _held_k1(prior)

    t0 = time.perf_counter()
    proxy_w, proxy_h = round(info.width * scale), round(info.height * scale)
    front = FrontEnd(proxy_w, proxy_h, opt.max_tracks, opt.grid_cells_long_side,
                     relocalize_frames=opt.relocalize_frames)
    n_frames = end - start + 1
    report = sub_progress(progress, 0.0, 0.5)
    with closing(prefetched(iter_frames(info, range(start, end + 1), scale=scale))) as decoded:
        for i, (number, img) in enumerate(decoded):
            if i % 5 == 0:
                check_cancel(should_cancel)
                report(i / n_frames, f"tracking features, frame {number}")
            front.add_frame(number, img)
    fe = front.finish()
    timings["front_end"] = time.perf_counter() - t0

    frames = fe.frames
    if len(fe.textureless_frames) >= 0.5 * len(frames):
        raise TrackingError(f"frames {_ranges(fe.textureless_frames)} are black or textureless: nothing to track")
    if fe.textureless_frames:
        warnings.append(f"frames {_ranges(fe.textureless_frames)} are black or textureless and were not tracked")
    if fe.lost_frames:
        warnings.append(f"tracking broke after frame(s) {_ranges(fe.lost_frames)} (cut or heavy blur) and "
                        "the tracks were not re-found")

    t0 = time.perf_counter()
    ids, obs_frames, xy = fe.tracks.take_arrays()
    obs = Observations(ids, obs_frames, xy, fe.tracks.next_id)
    del ids, obs_frames, xy
    cam = CameraModel(prior.fx, prior.cx, prior.cy, k1, proxy_w, proxy_h)
    refine_focal = opt.refine_focal and opt.intrinsics is None  # a calibrated camera is held as given
    refine_distortion = opt.refine_distortion and opt.intrinsics is None
    long_side = max(proxy_w, proxy_h)
    keyframes = select_keyframes(obs, frames, opt.min_keyframe_parallax_frac * long_side, opt.max_keyframe_gap)
    if len(keyframes) < 2:
        raise TrackingError("fewer than two frames with enough trackable texture")
    motion = max_motion_px(obs, keyframes) / scale
    if motion < opt.static_motion_px / scale:
        raise TrackingError(f"camera does not move: tracked features move {motion:.1f} px at most "
                            "(a track needs camera translation or rotation)")
    init, best_angle = find_init_pair(obs, keyframes, cam.K, opt.min_init_angle_deg)
    timings["keyframes"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    solve_progress = sub_progress(progress, 0.5, 0.98)
    if init is not None:
        settings = MapperSettings(opt.max_reprojection_px, opt.min_triangulation_angle_deg, opt.min_init_angle_deg,
                                  refine_focal, refine_distortion, bundle_all_frames=opt.bundle_all_frames)
        m = solve_full(obs, cam, keyframes, init, settings, solve_progress, should_cancel, warnings)
        m.xy_und = None  # solved: the output's copy of every observation is built next, this one is not needed
        rec = _full_reconstruction(m, fe, scale, info)
        moving = moving_tracks(m.obs, m.poses, m.cam, m.point_of_track >= 0)
        if len(moving):
            rows = np.flatnonzero(np.isin(m.obs.track, moving) & np.isin(m.obs.frame, rec.frames))
            rec.moving_observations = np.column_stack([m.obs.track[rows], m.obs.frame[rows],
                                                       _to_full_px(m.obs.xy[rows], scale)])
            warnings.append(f"{len(moving)} tracks move by themselves (a moving object or person) in frames "
                            f"{_ranges(np.unique(m.obs.frame[rows]))}; they were left out of the solve")
        rec.quality["moving_tracks"] = int(len(moving))
        rec.quality.update(m.selection)
        rec.quality["focal_refined"] = m.selection["intrinsics_model"] != "prior"
        rec.quality["mode_reason"] = (f"parallax: initialised on frames {init.frame_a} and {init.frame_b} "
                                      f"(median triangulation angle {init.view.median_angle_deg:.1f} deg)")
    else:
        sol = solve_tripod(obs, cam, keyframes, refine_focal, refine_distortion, solve_progress,
                           should_cancel, opt.tripod_max_error_px)
        if sol is None:
            raise TrackingError(f"not enough parallax for a 3D solve (best triangulation angle {best_angle:.2f} deg "
                                f"< {opt.min_init_angle_deg} deg) and the motion is not a pure rotation")
        rec = _tripod_reconstruction(sol, obs, fe, scale, info)
        rec.quality["focal_refined"] = bool(refine_focal)
        rec.quality["mode_reason"] = (f"tripod: no keyframe pair reaches {opt.min_init_angle_deg} deg of parallax "
                                      f"(best {best_angle:.2f} deg); a pure rotation fits to {sol.mean_error_px / scale:.2f} px")
        warnings.append("rotation-only (tripod) solve: points lie at unit depth, no 3D layout")
    timings["solve"] = time.perf_counter() - t0

    registered = len(rec.frames)
    if registered < 3:
        raise TrackingError(f"only {registered} frame(s) could be solved")
    if registered < 0.9 * len(frames):
        missing = sorted(set(frames) - set(rec.frames.tolist()))
        warnings.append(f"{len(missing)} of {len(frames)} frames could not be solved: {_ranges(missing)}")
    rec.quality.update({
        "registered_frames": registered,
        "total_frames": len(frames),
        "keyframes": len(keyframes),
        "focal_prior_px": prior.fx / scale,
        "proxy_scale": scale,
        "refound_frames": list(fe.refound_frames),
        "warnings": warnings,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    })
    progress(1.0, f"solved {registered}/{len(frames)} frames")
    return rec


def _prior_intrinsics(opt: TrackOptions, info: FootageInfo) -> Intrinsics:
    """The given calibrated camera (resized to the footage if its aspect matches), else the phone default."""
    known = opt.intrinsics
    if known is None:
        return Intrinsics.phone_default(info.width, info.height, opt.focal_mm)
    if (known.width, known.height) == (info.width, info.height):
        return known
    if known.width <= 0 or abs(known.height / known.width - info.height / info.width) > 0.01:
        raise TrackingError(f"the given intrinsics are for {known.width}x{known.height} images, "
                            f"not the {info.width}x{info.height} footage")
    return known.scaled(info.width / known.width)


def _held_k1(intr: Intrinsics) -> float:
    """The radial term of a calibrated camera the tracker can hold (pinhole or radial_k1, square pixels)."""
    if abs(intr.fx / intr.fy - 1.0) > 0.01:
        raise TrackingError(f"the given intrinsics have non-square pixels (fx {intr.fx:.1f}, fy {intr.fy:.1f} px): "
                            "the tracker models one focal length")
    if intr.distortion_model == "pinhole":
        return 0.0
    if intr.distortion_model == "radial_k1":
        return float(intr.distortion_params[0])
    raise TrackingError(f"the given intrinsics' {intr.distortion_model} distortion cannot be held "
                        "(the tracker models pinhole or radial_k1)")


def _full_intrinsics(cam: CameraModel, scale: float, info: FootageInfo, distortion: bool) -> Intrinsics:
    model = "radial_k1" if distortion else "pinhole"
    return Intrinsics(cam.f / scale, cam.f / scale, (cam.cx + 0.5) / scale - 0.5, (cam.cy + 0.5) / scale - 0.5,
                      info.width, info.height, model, [cam.k1])


def _to_full_px(xy: np.ndarray, scale: float) -> np.ndarray:
    return (xy + 0.5) / scale - 0.5


def _assemble(intr, cam, frames, R, t, point_tracks, X, obs, rows_mask, fe, scale, mode) -> Reconstruction:
    """Common output: per-frame/per-point errors and observations in full-resolution pixels (frames sorted).

    Built a column at a time and the errors in runs of rows: this is the tracker's peak, with every observation
    of the clip held twice (the solver's and the output's), so temporaries per row are kept few."""
    point_of_track = np.full(obs.n_tracks, -1, np.int32)
    point_of_track[point_tracks] = np.arange(len(point_tracks))
    pts = point_of_track[obs.track]
    rows = np.flatnonzero(rows_mask & np.isin(obs.frame, frames) & (pts >= 0))
    pt_i = pts[rows]
    del pts
    observations = np.empty((len(rows), 4))
    observations[:, 0] = pt_i
    observations[:, 1] = obs.frame[rows]
    cam_i = np.searchsorted(frames, obs.frame[rows])
    err = np.empty(len(rows))
    for lo in range(0, len(rows), 65536):
        run = slice(lo, lo + 65536)
        xy = obs.xy[rows[run]]
        err[run] = reprojection_errors(cam, R, t, X, cam_i[run], pt_i[run], xy) / scale
        observations[run, 2:] = _to_full_px(xy, scale)
    del rows
    err[~np.isfinite(err)] = 0.0
    n_f = len(frames)
    counts = np.bincount(cam_i, minlength=n_f)
    frame_err = np.bincount(cam_i, err, n_f) / np.maximum(counts, 1)
    pcount = np.bincount(pt_i, minlength=len(X))
    point_err = np.bincount(pt_i, err, len(X)) / np.maximum(pcount, 1)
    world_from_cam = np.tile(np.eye(4), (n_f, 1, 1))
    world_from_cam[:, :3, :3] = np.transpose(R, (0, 2, 1))
    world_from_cam[:, :3, 3] = -np.einsum("nji,nj->ni", R, t)
    rgb = fe.tracks.colors[point_tracks]
    rec = Reconstruction(intr, np.array(frames), world_from_cam, frame_err, counts, X, rgb, point_err,
                         observations, mode)
    rec.quality["mean_reprojection_error_px"] = float(err.mean()) if len(err) else float("nan")
    rec.quality["focal_px"] = intr.fx
    rec.quality["k1"] = float(cam.k1)
    return rec


def _full_reconstruction(m, fe, scale, info) -> Reconstruction:
    frames = m.registered()
    R = np.stack([m.poses[f][0] for f in frames])
    t = np.stack([m.poses[f][1] for f in frames])
    live = np.flatnonzero(m.alive)
    intr = _full_intrinsics(m.cam, scale, info, m.cam.k1 != 0.0)
    return _assemble(intr, m.cam, frames, R, t, m.point_track[live], m.X[live], m.obs, ~m.bad_obs, fe, scale, "full")


def _tripod_reconstruction(sol, obs, fe, scale, info) -> Reconstruction:
    frames = sorted(sol.rotations)
    R = np.stack([sol.rotations[f] for f in frames])
    t = np.zeros((len(frames), 3))
    intr = _full_intrinsics(sol.cam, scale, info, sol.cam.k1 != 0.0)
    # outliers are the observations a rotation does not explain
    point_of_track = np.full(obs.n_tracks, -1, np.int64)
    point_of_track[sol.track_ids] = np.arange(len(sol.track_ids))
    ok = np.isin(obs.frame, frames) & (point_of_track[obs.track] >= 0)
    rows = np.flatnonzero(ok)
    err = reprojection_errors(sol.cam, R, t, sol.directions, np.searchsorted(frames, obs.frame[rows]),
                              point_of_track[obs.track[rows]], obs.xy[rows])
    good = np.zeros(len(obs.track), bool)
    good[rows] = err < 3.0
    return _assemble(intr, sol.cam, frames, R, t, sol.track_ids, sol.directions, obs, good, fe, scale, "tripod")


def _ranges(frames) -> str:
    """'3-7, 12' style summary of frame numbers."""
    frames = sorted(int(f) for f in frames)
    parts, i = [], 0
    while i < len(frames):
        j = i
        while j + 1 < len(frames) and frames[j + 1] == frames[j] + 1:
            j += 1
        parts.append(str(frames[i]) if i == j else f"{frames[i]}-{frames[j]}")
        i = j + 1
    return ", ".join(parts[:8]) + (" …" if len(parts) > 8 else "")
