"""What the phone's sidecars give the scene: gravity, metric scale and pose priors for the tracker.

The phone's world (ARKit: metres, +Y up) and the tracker's (arbitrary scale and gauge) are related by a
similarity found from camera centres matched by frame (Umeyama). Gravity comes from the phone's world when
the app aligns it with gravity (ARKit, ARCore), else from the IMU, expressed in either world through that
world's camera rotations (`sidecar_gravity` picks); orientation (`core.orient`) takes it as
`orient_scene(..., gravity=down)` and the scale as `ScaleHint(sidecar_cam_centres_m=...)`.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation, Slerp

from .camera import invert_rigid, umeyama
from .errors import SidecarError
from .reconstruction import Reconstruction
from .sidecar_align import Alignment, interpolate_poses
from .sidecar_table import STANDARD_GRAVITY_M_S2

#: Longest stretch integrated at once when solving for gravity (IMU biases grow quadratically).
GRAVITY_WINDOW_S = 3.0


def phone_pose_prior(track, alignment: Alignment) -> list:
    """Per video frame (index = frame − 1): the phone's world_from_cv_cam (phone world, metres) or None.

    For the tracker: map them into its world with `phone_from_tracker(...)`'s inverse and weigh them as
    priors in bundle adjustment (see the module docstring of core.sidecar_use for the recipe)."""
    if alignment.world_from_cv_cam is not None:
        return list(alignment.world_from_cv_cam)
    return interpolate_poses(track.timestamps_s, track.world_from_cam, alignment)


def _matched_pairs(track, rec, alignment: Alignment | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(rec frame numbers, tracker poses, phone poses, the frames' times in seconds) of frames both have."""
    if alignment is not None:
        prior = phone_pose_prior(track, alignment)
        phone_of = {int(f): (p, float(t)) for f, p, t in zip(alignment.frames, prior, alignment.frame_times_s)
                    if p is not None}
    elif track.frame_numbers is not None:
        phone_of = {int(n) + 1: (p, float(t)) for n, p, t in zip(track.frame_numbers, track.world_from_cam,
                                                                  track.timestamps_s)}
    else:
        raise SidecarError(f"{track.source or 'pose sidecar'}: no frame numbers; align it with the footage first")
    keep = [i for i, f in enumerate(rec.frames) if int(f) in phone_of]
    frames = rec.frames[keep]
    phone = np.array([phone_of[int(f)][0] for f in frames]).reshape(-1, 4, 4)
    return frames, rec.world_from_cv_cam[keep], phone, np.array([phone_of[int(f)][1] for f in frames])


#: Half the time window over which the phone's camera centres are smoothed before they become priors.
#: VIO poses jitter from frame to frame (the benchmark's simulated phone: 1 mm), while a hand-held camera's path
#: over 0.3 s is close to a quadratic; what the smoothing takes from real fast motion, the images give back
#: (the priors are soft). Measured on the sidecar benchmark's three clips, seeds 0-2: refined ATE 15-23 %
#: lower on the 320 px clips with a 7-9 frame window (30 fps), -22 to +6 % on orbit_960d; wider windows
#: flatten walk_320's bob (11 frames: 0.74-0.84 mm against 0.62-0.64 at 9; 15 frames: 42 % worse than none).
PHONE_SMOOTH_HALF_S = 0.15


def smoothed_centres(times_s: np.ndarray, centres: np.ndarray, half_window_s: float = PHONE_SMOOTH_HALF_S):
    """Each centre (N, 3) replaced by the value at its own time of the quadratic fitted to the centres within
    ±half_window_s (Savitzky-Golay on uneven samples); a window holding fewer than 5 samples keeps the raw one."""
    order = np.argsort(times_s, kind="stable")
    t = np.asarray(times_s, dtype=np.float64)[order]
    c = np.asarray(centres, dtype=np.float64)[order]
    lo = np.searchsorted(t, t - half_window_s - 1e-9, side="left")
    hi = np.searchsorted(t, t + half_window_s + 1e-9, side="right")
    smooth = c.copy()
    for i in np.flatnonzero(hi - lo >= 5):
        dt = t[lo[i]:hi[i]] - t[i]
        coef, *_ = np.linalg.lstsq(np.stack([np.ones_like(dt), dt, dt**2], axis=1), c[lo[i]:hi[i]], rcond=None)
        smooth[i] = coef[0]
    out = np.empty_like(smooth)
    out[order] = smooth
    return out


def _centre_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Similarity dst_from_src of camera centres, its RMS residual and the pairs used. Two passes: the second
    drops pairs more than 3× the median residual off (tracking glitches)."""
    keep = np.ones(len(src), bool)
    for _ in range(2):
        m = umeyama(src[keep], dst[keep])
        err = np.linalg.norm(src @ m[:3, :3].T + m[:3, 3] - dst, axis=1)
        keep = err <= max(3.0 * np.median(err), 1e-9)
    err = np.linalg.norm(src[keep] @ m[:3, :3].T + m[:3, 3] - dst[keep], axis=1)
    return m, float(np.sqrt(np.mean(err**2))), int(keep.sum())


def phone_from_tracker(track, rec, alignment: Alignment | None = None) -> tuple[np.ndarray, float, int]:
    """Similarity `phone_world_from_tracker_world`, RMS centre residual (metres) and the frames used.

    The phone's centres are smoothed first (`smoothed_centres`). Two passes: the second drops frames more than
    3× the median residual off (tracking glitches)."""
    _, ours, phone_centres = _smoothed_pairs(track, rec, alignment)
    return _centre_similarity(ours[:, :3, 3], phone_centres)


def _smoothed_pairs(track, rec, alignment: Alignment | None, with_raw: bool = False):
    """(frame numbers, tracker poses, smoothed phone centres) of the frames both have, and with `with_raw` the
    raw phone centres and the frames' times too; raises the reasons a track cannot be matched to the phone's."""
    if rec.mode != "full":
        raise SidecarError("the camera track is rotation-only (tripod): its scale cannot be matched to the phone's")
    frames, ours, phone, times = _matched_pairs(track, rec, alignment)
    if len(ours) < 3:
        raise SidecarError(f"{track.source or 'pose sidecar'}: only {len(ours)} tracked frames have a phone pose")
    src = ours[:, :3, 3]
    if np.linalg.norm(src - src.mean(axis=0), axis=1).max() < 1e-9:
        raise SidecarError("the tracked camera did not move: no scale can be matched to the phone's")
    smooth = smoothed_centres(times, phone[:, :3, 3])
    return (frames, ours, smooth, phone[:, :3, 3], times) if with_raw else (frames, ours, smooth)


def metric_scale_from_phone(track, rec, alignment: Alignment | None = None) -> tuple[float, float]:
    """(metres per tracker unit, RMS residual of the matched camera centres in metres)."""
    m, residual, _ = phone_from_tracker(track, rec, alignment)
    return float(np.cbrt(np.linalg.det(m[:3, :3]))), residual


def scale_hint_centres(track, rec, alignment: Alignment | None = None) -> np.ndarray:
    """(F, 3) metric centres, one per registered frame, for `ScaleHint(sidecar_cam_centres_m=...)`.

    They are the tracker's centres mapped by the fitted similarity, so orient's spread ratio is the
    Umeyama scale and frames the phone lost still count."""
    m, _, _ = phone_from_tracker(track, rec, alignment)
    return rec.world_from_cv_cam[:, :3, 3] @ m[:3, :3].T + m[:3, 3]


def sidecar_gravity(track, imu, alignment: Alignment, rec) -> tuple[np.ndarray | None, str | None]:
    """Down (tracker world, unit) from the best source the sidecars hold, and the source's name.

    In order: the phone world's own gravity axis ("phone_world": ARKit/ARCore poses), the IMU's gravity
    column ("imu_gravity"), the accelerometer ("accelerometer"). The apps' visual-inertial odometry
    estimates gravity and the accelerometer's bias over the whole session; a clip's worth of raw
    accelerometer samples cannot separate the two, and a bias of 0.02 m/s² per axis alone tilts it by
    0.2-0.4 deg on a 40-frame orbit (bench/results/sidecars.md).
    """
    if track is not None and track.world_up is not None and alignment.world_from_cv_cam is not None:
        return rotation_tracker_from_phone(alignment, rec) @ -_unit(track.world_up), "phone_world"
    if imu is not None:
        return gravity_from_imu(imu, alignment, rec=rec), "accelerometer" if imu.gravity is None else "imu_gravity"
    return None, None


def gravity_from_imu(imu, alignment: Alignment, rec=None, imu_offset_s: float = 0.0,
                     scale_m_per_unit: float | None = None) -> np.ndarray:
    """Unit world vector pointing down, in the phone's world (rec None) or the tracker's (`rec`).

    With a gravity column it is rotated into the world and averaged. Otherwise the accelerometer's specific
    force f is rotated into the world and the metric camera path p(t) is fitted per window,
    p(t) = p0 + v0·t + ½·g·t² + ∬f with |g| = 9.81, so the motion's own accelerations do not tilt gravity.
    With `rec` and phone poses in the alignment (align_track), gravity is found in the phone's metric world
    and turned into the tracker's by the rotation that best maps the phone's camera orientations onto the
    tracker's (works for tripod shots too). With `rec` and no phone poses the tracker's path is used, scaled
    by `scale_m_per_unit` — or with a fitted scale, which short clips determine poorly.
    imu_offset_s: IMU clock − the alignment's sidecar clock (0 when they share one, as in Stray Scanner).
    """
    if rec is not None and alignment.world_from_cv_cam is not None:
        down_phone = gravity_from_imu(imu, alignment, None, imu_offset_s)
        return rotation_tracker_from_phone(alignment, rec) @ down_phone
    times, poses = _world_poses(alignment, rec)
    if len(times) < 2:
        raise SidecarError(f"{imu.source or 'IMU'}: fewer than 2 frames have a pose to express gravity in")
    t_imu = np.asarray(imu.timestamps_s, float) - imu_offset_s
    inside = (t_imu >= times[0]) & (t_imu <= times[-1])
    if inside.sum() < 10:
        raise SidecarError(f"{imu.source or 'IMU'}: only {int(inside.sum())} IMU samples fall within the aligned "
                           f"frames ({times[0]:.3f}..{times[-1]:.3f} s): wrong clip or offset?")
    slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
    t = t_imu[inside]
    world_from_imu = slerp(t).as_matrix() @ imu.cam_from_imu
    if imu.gravity is not None:
        down = np.einsum("nij,nj->ni", world_from_imu, imu.gravity[inside])
        return _unit(down.mean(axis=0))
    force = np.einsum("nij,nj->ni", world_from_imu, imu.accel_m_s2[inside])
    metric = rec is None or scale_m_per_unit is not None
    centres = poses[:, :3, 3] * (1.0 if rec is None or scale_m_per_unit is None else scale_m_per_unit)
    estimates, weights = [], []
    n_windows = max(1, int(np.ceil((times[-1] - times[0]) / GRAVITY_WINDOW_S)))
    edges = np.linspace(times[0], times[-1], n_windows + 1)
    for a, b in zip(edges[:-1], edges[1:]):
        sel_p = (times >= a) & (times <= b)
        sel_i = (t >= a) & (t <= b)
        if sel_p.sum() < 4 or sel_i.sum() < 10:
            continue
        g = _gravity_in_window(t[sel_i], force[sel_i], times[sel_p], centres[sel_p], metric)
        if g is not None:
            estimates.append(_unit(g))
            weights.append(sel_p.sum())
    if not estimates:  # too short to fit a path: the mean specific force points up
        return _unit(-force.mean(axis=0))
    return _unit(np.average(np.array(estimates), axis=0, weights=weights))


def rotation_tracker_from_phone(alignment: Alignment, rec) -> np.ndarray:
    """3×3 rotation best mapping the phone's camera orientations onto the tracker's (frames both have)."""
    m = np.zeros((3, 3))
    for f, pose in zip(rec.frames, rec.world_from_cv_cam):
        i = int(f) - 1
        if 0 <= i < len(alignment.world_from_cv_cam) and alignment.world_from_cv_cam[i] is not None:
            m += pose[:3, :3] @ alignment.world_from_cv_cam[i][:3, :3].T
    if not np.any(m):
        raise SidecarError("no tracked frame has a phone pose: the phone's world cannot be related to the track")
    u, _, vt = np.linalg.svd(m)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def _world_poses(alignment: Alignment, rec) -> tuple[np.ndarray, np.ndarray]:
    """(sidecar-clock times, world_from_cv_cam) of the matched frames, from the tracker or the phone."""
    times, poses = [], []
    sidecar_t = alignment.sidecar_times_s
    if rec is not None:
        for f, pose in zip(rec.frames, rec.world_from_cv_cam):
            i = int(f) - 1
            if 0 <= i < len(sidecar_t) and alignment.matched[i]:
                times.append(sidecar_t[i])
                poses.append(pose)
    else:
        if alignment.world_from_cv_cam is None:
            raise SidecarError("the alignment carries no phone poses: use align_track, or pass the Reconstruction")
        for i, pose in enumerate(alignment.world_from_cv_cam):
            if pose is not None:
                times.append(sidecar_t[i])
                poses.append(pose)
    order = np.argsort(times)
    return np.asarray(times)[order], np.asarray(poses).reshape(-1, 4, 4)[order]


def _gravity_in_window(t_imu, force_world, t_pose, centres, metric: bool) -> np.ndarray | None:
    """g (world, m/s², pointing down) from the linear fit s·p_k − p0 − v0·τ − ½·g·τ² = ∬f (s = 1 if metric)."""
    t0 = t_pose[0]
    tau_i = t_imu - t0
    dt = np.diff(tau_i)
    vel = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (force_world[1:] + force_world[:-1]) * dt[:, None], 0)])
    disp = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt[:, None], 0)])
    # the integrals start at the first IMU sample; shift them to the first pose time
    tau = t_pose - t0
    d = np.stack([np.interp(tau, tau_i, disp[:, j]) for j in range(3)], axis=1)
    v_start = np.array([np.interp(0.0, tau_i, vel[:, j]) for j in range(3)])
    d = d - d[0] - v_start * tau[:, None]
    n = len(tau)
    eye = np.eye(3)
    rows = []
    for k in range(n):
        block = [-eye, -tau[k] * eye, -0.5 * tau[k] ** 2 * eye]
        if not metric:
            block.append(centres[k][:, None])
        rows.append(np.hstack(block))
    a = np.vstack(rows)
    rhs = d.reshape(-1) - centres.reshape(-1) if metric else d.reshape(-1)
    sol, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    if not np.all(np.isfinite(sol)) or np.linalg.norm(sol[6:9]) < 1e-6:
        return None
    # gravity's size is known: enforcing it separates g from the path's own curvature (and the scale)
    weight = 10.0 * np.sqrt(len(rhs)) * max(float(np.abs(rhs).max()), 1e-3) / STANDARD_GRAVITY_M_S2
    fit = least_squares(lambda x: np.append(a @ x - rhs, weight * (np.linalg.norm(x[6:9]) - STANDARD_GRAVITY_M_S2)),
                        sol, method="lm")
    g = fit.x[6:9]
    return g if np.all(np.isfinite(g)) else None


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise SidecarError("the IMU gives no gravity direction (zero or invalid accelerations)")
    return v / n


def phone_drift(times_s: np.ndarray, phone_centres: np.ndarray, tracked_centres: np.ndarray,
                up: np.ndarray | None) -> np.ndarray:
    """(N, 3) the phone's drift at each frame: phone − tracked centres (both in the phone's world, matched by
    the similarity) fitted by a position drift linear in time and, with the world's up axis, a heading drift
    linear in time (a rotation about up, growing with time, of the path about its centroid).

    Visual-inertial odometry observes gravity and (through the accelerometer) metric motion, not its global
    position and heading: those four directions are where its estimate drifts, slowly, over a clip's seconds.
    What the images see as the phone's error beyond that is its jitter, which the priors' σ measures."""
    t = np.asarray(times_s, float) - float(np.mean(times_s))
    y = np.asarray(tracked_centres, float)
    n = len(t)
    cols = []
    for a in range(3):
        v = np.zeros((n, 3))
        v[:, a] = t
        cols.append(v.reshape(-1))
    if up is not None:
        u = np.asarray(up, float) / np.linalg.norm(up)
        cols.append((t[:, None] * np.cross(u, y - y.mean(axis=0))).reshape(-1))
    basis = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(basis, (np.asarray(phone_centres, float) - y).reshape(-1), rcond=None)
    return (basis @ coef).reshape(n, 3)


def phone_jitter_m(times_s: np.ndarray, phone_centres: np.ndarray, tracked_centres: np.ndarray) -> float:
    """Per-axis σ (metres) of the phone's frame-to-frame jitter: robust spread (MAD) of the second differences
    in time of phone − tracked centres, over √6 (a white error's second difference has 6 σ² variance). The
    difference removes what both share; the second difference removes drift and the tracked path's own
    smooth errors, which change little from frame to frame (benchmark: 0.9-1.26 mm for the simulated 1 mm)."""
    order = np.argsort(times_s, kind="stable")
    r = (np.asarray(phone_centres, float) - np.asarray(tracked_centres, float))[order]
    if len(r) < 3:
        return 0.0
    d2 = r[2:] - 2.0 * r[1:-1] + r[:-2]
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2, axis=0))) / np.sqrt(6.0))


def refine_with_phone_priors(track, rec, alignment: Alignment | None = None, min_std_m: float = 0.0001):
    """The camera track bundle-adjusted with the phone's camera centres as weighted priors.

    Returns (Reconstruction in the phone's metric world, phone_world_from_tracker_world similarity, report dict).
    The track is first moved onto the phone's (smoothed) centres by the similarity `phone_from_tracker` fits, so
    the result keeps the phone's metric scale and world. The priors are the smoothed centres less the phone's
    drift (`phone_drift`: linear position and heading drift fitted against the moved track), so they carry the
    path's shape where the phone knows it and leave where it drifts to the images. Both kinds of residual are
    weighed by their own noise: a prior with σ = the phone's jitter (`phone_jitter_m`, at least min_std_m), a
    reprojection with the footage's pixel noise (σ_px from the track's median reprojection error; the adjuster
    counts pixels as σ = 1, so the prior's σ is passed as σ / σ_px), under the Cauchy loss the tracker's final
    adjustment uses (`MapperSettings.final_loss_per_median` × that median). Sharp footage is thus barely pulled
    by the phone and soft footage more, with no weight tuned per clip.
    """
    from .tracking.bundle import CameraModel, bundle_adjust_with_position_priors, reprojection_errors
    from .tracking.mapper import MapperSettings

    frames, ours, phone_centres, raw_centres, times = _smoothed_pairs(track, rec, alignment, with_raw=True)
    m, residual, used = _centre_similarity(ours[:, :3, 3], phone_centres)
    moved = rec.transformed(m)
    tracked = ours[:, :3, 3] @ m[:3, :3].T + m[:3, 3]
    up = None if track.world_up is None else np.asarray(track.world_up, float)
    drift = phone_drift(times, phone_centres, tracked, up)
    jitter = max(phone_jitter_m(times, raw_centres, tracked), float(min_std_m))
    prior = np.full((len(rec.frames), 3), np.nan)
    index = {int(f): i for i, f in enumerate(rec.frames)}
    for f, centre in zip(frames, phone_centres - drift):
        prior[index[int(f)]] = centre
    intr = moved.intrinsics
    k1 = float(intr.distortion_params[0]) if intr.distortion_params else 0.0
    cam = CameraModel(intr.fx, intr.cx, intr.cy, k1, intr.width, intr.height)
    cam_from_world = invert_rigid(moved.world_from_cv_cam)
    obs = moved.observations
    frame_index = np.searchsorted(moved.frames, obs[:, 1].astype(np.int64))
    err = reprojection_errors(cam, cam_from_world[:, :3, :3], cam_from_world[:, :3, 3], moved.points_xyz,
                              frame_index, obs[:, 0].astype(np.int64), obs[:, 2:4])
    median_px = float(np.median(err[np.isfinite(err)])) if np.isfinite(err).any() else 1.0
    median_px = max(median_px, 1e-3)
    pixel_sigma = median_px / np.sqrt(2.0 * np.log(2.0))  # per axis: the median of a 2-D Gaussian error's norm
    std = jitter / pixel_sigma
    loss_px = MapperSettings.final_loss_per_median * median_px
    _, R, t, X = bundle_adjust_with_position_priors(
        cam, cam_from_world[:, :3, :3], cam_from_world[:, :3, 3], moved.points_xyz, frame_index,
        obs[:, 0].astype(np.int64), obs[:, 2:4], prior, std, loss_scale_px=loss_px)
    cam_from_world[:, :3, :3], cam_from_world[:, :3, 3] = R, t
    refined = Reconstruction(moved.intrinsics, moved.frames, invert_rigid(cam_from_world), moved.frame_error_px,
                             moved.frame_track_count, X, moved.points_rgb, moved.points_error_px, moved.observations,
                             moved.mode, dict(moved.quality), moved.moving_observations)
    span = float(np.ptp(times)) if len(times) > 1 else 0.0
    report = {"prior_std_m": round(jitter, 5), "pixel_noise_px": round(pixel_sigma, 3),
              "loss_scale_px": round(loss_px, 3), "prior_frames": int(np.isfinite(prior[:, 0]).sum()),
              "phone_fit_residual_m": round(residual, 4), "phone_fit_frames": used,
              "phone_drift_m": round(float(np.sqrt(np.mean(np.sum(drift**2, axis=1)))), 4),
              "phone_drift_span_s": round(span, 3), "phone_smoothing_half_s": PHONE_SMOOTH_HALF_S}
    refined.quality["phone_priors"] = report
    return refined, m, report
