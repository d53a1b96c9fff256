"""Bundle adjustment through pycolmap's Ceres bundle adjuster (robust loss, sparse Schur solver).

The map lives in numpy arrays (cam_from_world rotations/translations, points, observations);
each call builds a throw-away `pycolmap.Reconstruction`, which keeps the tracker's own state
simple while the heavy lifting runs in C++. pycolmap is imported by the first adjustment, not with the tracker:
a tripod solve needs none, and the import is 70 ms of the second a short clip takes to track.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CameraModel:
    """One shared camera for the whole clip: SIMPLE_RADIAL (f, cx, cy, k1) in tracking pixels."""

    f: float
    cx: float
    cy: float
    k1: float = 0.0
    width: int = 0
    height: int = 0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])

    def project(self, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Pixels of world points X (N, 3) in per-point cameras R (N, 3, 3), t (N, 3); NaN behind."""
        cam = np.einsum("nij,nj->ni", R, X) + t
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = cam[:, :2] / z[:, None]
        radial = 1.0 + self.k1 * (xn**2).sum(axis=1)
        uv = xn * radial[:, None] * self.f + np.array([self.cx, self.cy])
        uv[~(z > 1e-9)] = np.nan
        return uv

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Pixels with the radial term removed (pinhole pixels of the same camera)."""
        if self.k1 == 0.0:
            return np.asarray(uv, dtype=np.float64)
        xd = (np.asarray(uv, dtype=np.float64) - [self.cx, self.cy]) / self.f
        xn = xd.copy()
        for _ in range(8):  # fixed-point inversion of x_d = x_n (1 + k1 |x_n|^2)
            xn = xd / (1.0 + self.k1 * (xn**2).sum(axis=1))[:, None]
        return xn * self.f + [self.cx, self.cy]


def reprojection_errors(cam: CameraModel, R, t, X, obs_cam, obs_pt, obs_xy, chunk: int = 65536) -> np.ndarray:
    """Per-observation reprojection error in pixels (inf behind the camera).

    Worked in chunks of rows: a per-row rotation is 72 bytes, which over a whole clip's observations
    (10^5-10^6) would make the peak memory grow with the clip's length.
    """
    err = np.empty(len(obs_cam))
    for lo in range(0, len(obs_cam), chunk):
        c, p = obs_cam[lo:lo + chunk], obs_pt[lo:lo + chunk]
        err[lo:lo + chunk] = np.linalg.norm(cam.project(R[c], t[c], X[p]) - obs_xy[lo:lo + chunk], axis=1)
    return np.where(np.isfinite(err), err, np.inf)


def bundle_adjust(cam: CameraModel, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                  obs_cam: np.ndarray, obs_pt: np.ndarray, obs_xy: np.ndarray, *,
                  constant_cams: np.ndarray | None = None, constant_points: np.ndarray | None = None,
                  refine_focal: bool = False, refine_k1: bool = False, loss_scale_px: float = 1.0,
                  max_iterations: int = 50, fix_gauge: bool = True):
    """Refine poses, points and optionally f/k1 with a Cauchy loss; returns (cam, R, t, X) copies.

    constant_cams / constant_points are boolean masks; with no constant camera the gauge is fixed
    by COLMAP's two-camera rule. Cameras without observations and points seen once keep their values.
    """
    import pycolmap

    problem = _Problem(cam, R, t, X, obs_cam, obs_pt, obs_xy, constant_cams, constant_points)
    if fix_gauge and not problem.constant_cams[np.unique(problem.obs_cam)].any():
        problem.config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    options = _options(refine_focal, refine_k1, loss_scale_px, max_iterations, problem)
    pycolmap.create_default_bundle_adjuster(options, problem.config, problem.rec).solve()
    return problem.read_back(cam, R, t, X)


def bundle_adjust_with_position_priors(cam: CameraModel, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                                       obs_cam: np.ndarray, obs_pt: np.ndarray, obs_xy: np.ndarray,
                                       prior_centres: np.ndarray, prior_std_m: float, *,
                                       refine_focal: bool = False, refine_k1: bool = False,
                                       loss_scale_px: float = 1.0, max_iterations: int = 50):
    """Bundle adjustment with a prior on each camera centre (e.g. the phone's own tracking, in metres).

    COLMAP's pose-prior adjuster first moves the reconstruction onto the priors by a robust similarity,
    then minimises reprojection error plus the priors' Mahalanobis distances (σ = prior_std_m), so the
    result lives in the priors' frame and scale while the images fix what the priors get wrong (drift,
    jitter) as far as their weight allows. prior_centres: (n_cams, 3), NaN rows for cameras without one.
    Returns (cam, R, t, X) in the priors' frame.
    """
    import pycolmap

    problem = _Problem(cam, R, t, X, obs_cam, obs_pt, obs_xy)
    priors = []
    cov = np.eye(3) * float(prior_std_m) ** 2
    for c in range(len(R)):
        if problem.counts[c] and np.all(np.isfinite(prior_centres[c])):
            image = problem.rec.image(c + 1)
            priors.append(pycolmap.PosePrior(corr_data_id=image.data_id, position=np.asarray(prior_centres[c], float),
                                             position_covariance=cov,
                                             coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    if len(priors) < 3:
        raise ValueError(f"only {len(priors)} cameras have a position prior (at least 3 are needed)")
    options = _options(refine_focal, refine_k1, loss_scale_px, max_iterations, problem)
    prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
    prior_options.alignment_ransac.max_error = 3.0 * float(prior_std_m)
    pycolmap.create_pose_prior_bundle_adjuster(options, prior_options, problem.config, priors, problem.rec).solve()
    return problem.read_back(cam, R, t, X)


class _Problem:
    """A throw-away pycolmap.Reconstruction and BundleAdjustmentConfig for one adjustment."""

    def __init__(self, cam, R, t, X, obs_cam, obs_pt, obs_xy, constant_cams=None, constant_points=None):
        import pycolmap

        n_cams, n_pts = len(R), len(X)
        self.constant_cams = np.zeros(n_cams, bool) if constant_cams is None else np.asarray(constant_cams, bool)
        constant_points = np.zeros(n_pts, bool) if constant_points is None else np.asarray(constant_points, bool)
        self.obs_cam = obs_cam = np.asarray(obs_cam, np.int64)
        obs_pt = np.asarray(obs_pt, np.int64)
        obs_xy = np.asarray(obs_xy, np.float64)
        self.rec = rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="SIMPLE_RADIAL", width=max(cam.width, 1), height=max(cam.height, 1),
            params=[cam.f, cam.cx, cam.cy, cam.k1], camera_id=1))
        order = np.argsort(obs_cam, kind="stable")
        self.counts = counts = np.bincount(obs_cam, minlength=n_cams)
        starts = np.concatenate([[0], np.cumsum(counts)])
        point2d_idx = np.empty(len(obs_cam), np.int64)  # index of each observation inside its image
        self.config = config = pycolmap.BundleAdjustmentConfig()
        for c in range(n_cams):
            rows = order[starts[c]:starts[c + 1]]
            if not len(rows):
                continue
            point2d_idx[rows] = np.arange(len(rows))
            image = pycolmap.Image(name=str(c), keypoints=obs_xy[rows], camera_id=1, image_id=c + 1)
            rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.hstack([R[c], t[c][:, None]])))
            config.add_image(c + 1)
            if self.constant_cams[c]:
                config.set_constant_rig_from_world_pose(c + 1)
        pt_order = np.argsort(obs_pt, kind="stable")
        pt_counts = np.bincount(obs_pt, minlength=n_pts)
        pt_starts = np.concatenate([[0], np.cumsum(pt_counts)]).tolist()
        image_of = (obs_cam[pt_order] + 1).tolist()  # plain ints: numpy scalars are slow to pass one by one
        index_of = point2d_idx[pt_order].tolist()
        self.point_ids = np.full(n_pts, -1, np.int64)
        for p in np.flatnonzero(pt_counts >= 2).tolist():  # Ceres needs two views to constrain a point
            track = pycolmap.Track()
            for r in range(pt_starts[p], pt_starts[p + 1]):
                track.add_element(image_of[r], index_of[r])
            self.point_ids[p] = rec.add_point3D(X[p], track)
            if constant_points[p]:
                config.add_constant_point(int(self.point_ids[p]))

    def read_back(self, cam, R, t, X):
        R_out, t_out, X_out = R.copy(), t.copy(), X.copy()
        for c in np.flatnonzero(self.counts).tolist():
            m = self.rec.image(c + 1).cam_from_world().matrix()
            R_out[c], t_out[c] = m[:, :3], m[:, 3]
        solved = np.flatnonzero(self.point_ids >= 0)
        points = self.rec.points3D
        X_out[solved] = [points[i].xyz for i in self.point_ids[solved].tolist()]
        f, cx, cy, k1 = self.rec.camera(1).params
        return CameraModel(float(f), cam.cx, cam.cy, float(k1), cam.width, cam.height), R_out, t_out, X_out


def _options(refine_focal, refine_k1, loss_scale_px, max_iterations, problem: _Problem):
    import pycolmap

    if not (refine_focal or refine_k1):
        problem.config.set_constant_cam_intrinsics(1)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_principal_point = False
    options.refine_extra_params = refine_k1
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = float(loss_scale_px)
    options.ceres.solver_options.max_num_iterations = int(max_iterations)
    # one thread: on these problem sizes (up to ~10^5 residuals) Ceres' second thread costs more in
    # overhead than it gains (orbit_960: 1.19 s of adjustment with two, 0.97 s with one)
    options.ceres.solver_options.num_threads = 1
    options.ceres.solver_options.function_tolerance = 1e-6
    options.ceres.max_num_images_direct_dense_cpu_solver = 120  # dense Schur beats sparse up to ~120 views
    return options
