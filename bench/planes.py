"""Benchmark of plane detection, up direction and metric scale → bench/results/planes.md.

Cases (ground-truth planes known exactly):
- synthetic rooms (floor, wall, table top, shelf; 3 mm noise, outliers, spheres as clutter) at SfM-like density
  (20,000 points) and depth-camera density (300,000 points, noise growing with range, `DEPTH_NOISE`), each
  moved into arbitrary reconstruction units by a random similarity, with a hand-held camera path;
- a mat 1 cm above the floor next to a shelf (near-parallel planes, 1 mm noise);
- every generated clip under bench/work/clips with a depth pass (tools/gen_clip.py --depth): depth maps of a
  few frames back-projected with the true cameras, range-dependent noise added (a depth camera's cloud).
- every generated clip under bench/work/clips, tracked by the project's camera tracker (`core.tracking.track`):
  the sparse cloud as it reaches the pipeline (`tracked_case`, second table). Each tracked point gets its true
  surface by triangulating its 2D track with the TRUE cameras; the detected planes are scored end to end after a
  Sim(3) alignment of the cameras (`bench.metrics.align_poses`: centres and a point 1.5 m ahead of each), and against planes fitted to the tracker's own points of each
  true surface (the detector's own error, apart from the tracker's distortion of the cloud).
For each case: planes found / missed / spurious (every true plane with >= 30 supporting points must be found),
normal and offset errors in metres, the up direction from `orient_scene` (planes + cameras), the scale error when a
user distance between two cloud points (about 2 m apart) sets it, and the detection time.
- COLMAP's sparse cloud on ANCHOR_CLIPS, scored the same way (third table): the anchor on the same footage.
Run: `python bench/planes.py [--quick] [--no-anchor]` (--quick: no clips; --no-anchor: no COLMAP).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.anchors import run_system  # noqa: E402
from bench.clips import RECIPES, ensure_clip  # noqa: E402
from bench.metrics import align_poses, rotation_angle_deg, track_reprojection_px, true_track_points  # noqa: E402
from core.camera import PHONE_FOCAL_MM, blender_from_opencv_cam  # noqa: E402
from core.footage import open_footage  # noqa: E402
from core.focal_from_planes import square_room_focal  # noqa: E402
from core.orient import ScaleHint, orient_scene  # noqa: E402
from core.planes import detect_planes, fit_plane, label_planes  # noqa: E402
from core.tracking import TrackOptions, track  # noqa: E402

RESULTS = REPO / "bench" / "results" / "planes.md"
MIN_SUPPORT = 30
#: Clips whose cloud COLMAP (the tracking anchor) also makes, scored by the same detector and metrics: the
#: two clips it registers fully in bench/results/tracking.md (it takes 1-2 min per clip).
ANCHOR_CLIPS = ("orbit_960", "walk_960")
TARGETS = {"normal_deg": 1.0, "offset_m": 0.01, "up_deg": 0.5, "scale": 0.02, "t20k_s": 1.0, "t300k_s": 3.0}


@dataclass
class TruePlane:
    label: str
    normal: np.ndarray
    offset: float
    polygon: np.ndarray  # (P, 3) metres

    @property
    def centre(self) -> np.ndarray:
        return self.polygon.mean(axis=0)


@dataclass
class Case:
    name: str
    points_m: np.ndarray  # metric, Z up (ground truth frame)
    truth: list[TruePlane]
    world_from_cv_cam: np.ndarray  # metric poses
    noise: str
    rows: dict = field(default_factory=dict)
    # real flat faces the ground truth does not list as planes (table legs, the table top's edges): a plane
    # found on one is not required, nor spurious
    unlisted: list[TruePlane] = field(default_factory=list)


# --- synthetic scenes -----------------------------------------------------------------------------

def _rect(rng, n, origin, u, v):
    origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
    ab = rng.random((n, 2))
    pts = origin + ab[:, :1] * u + ab[:, 1:] * v
    normal = np.cross(u, v) / np.linalg.norm(np.cross(u, v))
    poly = np.array([origin, origin + u, origin + u + v, origin + v])
    return pts, normal, float(-normal @ origin), poly


def _look_at(eye, target):
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = eye
    return pose


def _handheld_path(rng, frames=30):
    """Orbit-like arc at 1.2-1.6 m around the table, looking at it."""
    angles = np.linspace(-0.9, 0.6, frames)
    eyes = np.stack([2.1 + 2.2 * np.cos(angles), 1.9 + 2.2 * np.sin(angles), 1.4 + 0.2 * np.sin(3 * angles)], 1)
    return np.array([_look_at(e + rng.normal(0, 0.02, 3), [2.1, 1.9, 0.6]) for e in eyes])


#: Depth noise along the viewing ray, sigma(range): a phone LiDAR / time-of-flight camera, and the much
#: noisier structured light of a Kinect v1 (Khoshelham & Elberink 2012: ~1.5 mm at 1 m, ~4 cm at 5 m).
DEPTH_NOISE = {
    "tof": (lambda r: 0.002 + 0.002 * r, "ToF-like 2 mm + 2 mm/m of range"),
    "kinect1": (lambda r: 0.0015 * r**2, "Kinect-v1-like 1.5 mm x range^2"),
}


def _range_noise(rng, rays, model: str) -> np.ndarray:
    """Offsets along each viewing ray with the model's range-dependent sigma."""
    r = np.linalg.norm(rays, axis=1, keepdims=True)
    return rays / r * rng.normal(0, 1, (len(rays), 1)) * DEPTH_NOISE[model][0](r)


def synthetic_room(rng, n_points: int, range_noise: str | None, outlier_frac=0.04, clutter_frac=0.1):
    """Floor 4.5 x 4 m, wall, table top at 0.72 m, shelf at 0.40 m, spheres on floor and table, outliers."""
    specs = [("floor", [0, 0, 0], [4.5, 0, 0], [0, 4, 0], 0.50),
             ("wall", [0, 0, 0], [0, 4, 0], [0, 0, 2.5], 0.28),
             ("table", [1.5, 1.5, 0.72], [1.2, 0, 0], [0, 0.8, 0], 0.14),
             ("table", [3.3, 3.0, 0.40], [0.6, 0, 0], [0, 0.5, 0], 0.08)]
    n_planes = int(n_points * (1 - outlier_frac - clutter_frac))
    parts, truth = [], []
    for label, o, u, v, share in specs:
        pts, normal, offset, poly = _rect(rng, int(n_planes * share), o, u, v)
        parts.append(pts)
        truth.append(TruePlane(label, normal, offset, poly))
    centres = np.array([[1.0, 3.0, 0.12], [3.8, 1.0, 0.15], [0.8, 0.8, 0.1], [2.1, 1.9, 0.80]])
    radii = np.array([0.12, 0.15, 0.1, 0.08])
    m = int(n_points * clutter_frac)
    which = rng.integers(0, len(centres), m)
    d = rng.normal(size=(m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    parts.append(centres[which] + d * radii[which, None])
    parts.append(rng.random((n_points - sum(len(p) for p in parts), 3)) * [4.5, 4, 2.5])
    points = np.concatenate(parts)
    cams = _handheld_path(rng)
    if range_noise:
        points = points + _range_noise(rng, points - cams[0, :3, 3], range_noise)
        noise = DEPTH_NOISE[range_noise][1]
    else:
        points = points + rng.normal(0, 0.003, points.shape)
        noise = "3 mm isotropic"
    return points, truth, cams, noise


def near_parallel(rng):
    floor, nf, of, pf = _rect(rng, 9000, [0, 0, 0], [3, 0, 0], [0, 3, 0])
    under = (floor[:, 0] > 1) & (floor[:, 0] < 1.6) & (floor[:, 1] > 1) & (floor[:, 1] < 1.6)
    mat, nm, om, pm = _rect(rng, 600, [1, 1, 0.01], [0.6, 0, 0], [0, 0.6, 0])
    shelf, ns, os_, ps = _rect(rng, 600, [2, 2, 0.3], [0.6, 0, 0], [0, 0.6, 0])
    table, nt, ot, pt = _rect(rng, 1200, [0.2, 2.0, 0.7], [1.0, 0, 0], [0, 0.8, 0])
    pts = np.concatenate([floor[~under], mat, shelf, table])
    pts = pts + rng.normal(0, 0.001, pts.shape)
    truth = [TruePlane("floor", nf, of, pf), TruePlane("table", nm, om, pm),
             TruePlane("table", ns, os_, ps), TruePlane("table", nt, ot, pt)]
    cams = np.array([_look_at(np.array([1.5 + 0.1 * i, -1.0, 1.4]), [1.5, 1.5, 0.0]) for i in range(10)])
    return pts, truth, cams, "1 mm isotropic"


# --- generated clips --------------------------------------------------------------------------------

def clip_case(clip: Path, rng, model="tof", frames_used=8, max_points=300_000) -> Case | None:
    gt = json.loads((clip / "ground_truth.json").read_text())
    if not (gt.get("passes") or {}).get("depth"):
        return None
    k = gt["intrinsics"]
    blender_poses = np.array([f["world_from_cam"] for f in gt["frames"]])
    chosen = np.linspace(0, len(blender_poses) - 1, frames_used).round().astype(int)
    clouds = []
    for i in chosen:
        depth = np.load(clip / (gt["passes"]["depth"] % (i + 1))).astype(np.float64)
        v, u = np.nonzero(np.isfinite(depth) & (depth < 100.0))
        z = depth[v, u]
        cam = np.stack([(u - k["cx"]) / k["fx"] * z, -(v - k["cy"]) / k["fy"] * z, -z], axis=1)
        cam += _range_noise(rng, cam, model)
        pose = blender_poses[i]
        clouds.append(cam @ pose[:3, :3].T + pose[:3, 3])
    points = np.concatenate(clouds)
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    truth = [TruePlane(p["label"], np.array(p["normal"], float), float(p["offset"]), np.array(p["polygon"], float))
             for p in gt["planes"]]
    return Case(f"clip {clip.name} (depth, {frames_used} frames)", points, truth,
                blender_from_opencv_cam(blender_poses), DEPTH_NOISE[model][1], unlisted=table_faces(clip, gt, truth))


def table_faces(clip: Path, gt: dict, listed: list[TruePlane]) -> list[TruePlane]:
    """The flat faces of the generated table (legs, the top's edges) that no listed plane already covers."""
    mesh = trimesh.load(clip / gt["table"]["mesh_world"])
    faces = []
    for facet, normal in zip(mesh.facets, mesh.facets_normal):
        polygon = mesh.vertices[np.unique(mesh.faces[facet])]
        offset = -float(normal @ polygon.mean(axis=0))
        if not any(abs(normal @ tp.normal) > 0.99 and abs(offset - np.sign(normal @ tp.normal) * tp.offset) < 0.01
                   for tp in listed):
            faces.append(TruePlane("table part", normal, offset, polygon))
    return faces


# --- tracked clips: the camera tracker's sparse cloud -----------------------------------------------

def surface_labels(points_m: np.ndarray, truth: list[TruePlane], tol=0.05) -> np.ndarray:
    """Index of the true plane each point lies on (within `tol` and inside its outline), -1 for none."""
    labels = np.full(len(points_m), -1)
    best = np.full(len(points_m), np.inf)
    for i, tp in enumerate(truth):
        dist = np.abs(points_m @ tp.normal + tp.offset)
        basis = np.linalg.svd(tp.polygon - tp.centre)[2][:2]
        uv = (points_m - tp.centre) @ basis.T
        poly = (tp.polygon - tp.centre) @ basis.T
        inside = np.all((uv >= poly.min(axis=0) - tol) & (uv <= poly.max(axis=0) + tol), axis=1)
        take = np.isfinite(dist) & inside & (dist < tol) & (dist < best)
        labels[take], best[take] = i, dist[take]
    return labels


def _robust_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    normal, offset = fit_plane(points)
    for _ in range(5):
        resid = np.abs(points @ normal + offset)
        normal, offset = fit_plane(points[resid <= 3.0 * 1.4826 * np.median(resid)])
    return normal, offset


def true_planes(gt: dict) -> list[TruePlane]:
    return [TruePlane(p["label"], np.array(p["normal"], float), float(p["offset"]), np.array(p["polygon"], float))
            for p in gt["planes"]]


def track_clip(clip: Path, system: str = "ours"):
    """(reconstruction, ground truth, tracking seconds) for a generated clip, or None without a video (or
    when the anchor fails). An anchor gets the phone-default focal guess our tracker starts from."""
    gt = json.loads((clip / "ground_truth.json").read_text())
    video = clip / (gt.get("video") or "clip.mp4")
    if not video.is_file():
        return None
    if system != "ours":
        run = run_system(system, video, PHONE_FOCAL_MM)
        if run.reconstruction is None:
            print(f"{system} on {clip.name}: {run.error}", flush=True)
            return None
        return run.reconstruction, gt, run.wall_s
    t0 = time.perf_counter()
    rec = track(open_footage(video), TrackOptions())
    rec, squared = square_room_focal(rec, list(detect_planes(rec.points_xyz, view_dirs=rec.view_directions())))
    # ^ as `process` does
    if squared is not None:
        print(f"{clip.name}: focal from planes: {squared.reason}", flush=True)
    return rec, gt, time.perf_counter() - t0


def save_fixture(clip: Path) -> None:
    """Track `clip` and save what tests/core/test_planes_tracked.py needs next to its ground truth:
    tracked_points.ply (the cloud) and tracked_points.npz (frames, world_from_cv_cam, and each point's
    true surface: index into ground_truth.json's planes, -1 for none)."""
    from core.pointio import write_ply

    rec, gt, _ = track_clip(clip)
    labels = surface_labels(true_track_points(rec, gt), true_planes(gt))
    write_ply(clip / "tracked_points.ply", rec.points_xyz, rec.points_rgb)
    np.savez_compressed(clip / "tracked_points.npz", frames=rec.frames, world_from_cv_cam=rec.world_from_cv_cam,
                        true_surface=labels.astype(np.int8))
    print(f"wrote {clip / 'tracked_points.ply'} ({len(rec.points_xyz)} points) and tracked_points.npz")


def tracked_case(clip: Path, system: str = "ours") -> dict | None:
    """Track a clip (with our tracker or an anchor), detect planes in its cloud and score them (see the module
    docstring)."""
    tracked = track_clip(clip, system)
    if tracked is None:
        return None
    rec, gt, track_s = tracked
    truth = true_planes(gt)
    true_cv = blender_from_opencv_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))[rec.frames - 1]
    metric_from_rec = align_poses(rec.world_from_cv_cam, true_cv)
    s = float(np.cbrt(np.linalg.det(metric_from_rec[:3, :3])))
    rot, shift = metric_from_rec[:3, :3] / s, metric_from_rec[:3, 3]
    true_points = true_track_points(rec, gt)
    labels = surface_labels(true_points, truth)
    reproj_ours_px, reproj_truth_px = track_reprojection_px(rec, gt, true_points)
    aligned = rec.points_xyz @ metric_from_rec[:3, :3].T + shift
    normals_l = np.array([truth[i].normal for i in labels[labels >= 0]]).reshape(-1, 3)
    offsets_l = np.array([truth[i].offset for i in labels[labels >= 0]])
    wanted = [i for i in range(len(truth)) if np.sum(labels == i) >= MIN_SUPPORT]

    t0, c0 = time.perf_counter(), time.process_time()
    planes = detect_planes(rec.points_xyz, view_dirs=rec.view_directions())  # as `process` does
    time_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    # a detected plane is the true surface most of its inliers with a known surface lie on
    owner = {}
    for j, p in enumerate(planes):
        votes = np.bincount(labels[p.inlier_indices] + 1, minlength=len(truth) + 1)[1:]
        i = int(np.argmax(votes))
        if (votes[i] >= max(0.6 * votes.sum(), 10) and i in wanted
                and votes[i] > owner.get(i, (None, 0))[1]):
            owner[i] = (j, votes[i])
    matched = {j for j, _ in owner.values()}
    e2e_n, e2e_d, det_n, det_d, ref_n, ref_d, per_plane, offsets_mm = [], [], [], [], [], [], [], []
    for i, (j, _) in owner.items():
        tp, p = truth[i], planes[j]
        seen = rec.points_xyz[labels == i]
        ref_normal, ref_offset = _robust_plane(seen)
        centre = seen.mean(axis=0)
        centre_m = centre @ metric_from_rec[:3, :3].T + shift
        centre_m -= (tp.normal @ centre_m + tp.offset) * tp.normal  # the seen part's centre, on the true surface
        for normal, offset, n_err, d_err in ((p.normal, p.offset, e2e_n, e2e_d),
                                             (ref_normal, ref_offset, ref_n, ref_d)):
            n_m = rot @ normal
            d_m = s * offset - n_m @ shift
            n_err.append(np.degrees(np.arccos(min(1.0, abs(n_m @ tp.normal)))))
            d_err.append(abs(n_m @ centre_m + d_m))
        ref_centre = centre - (ref_normal @ centre + ref_offset) * ref_normal
        det_n.append(np.degrees(np.arccos(min(1.0, abs(p.normal @ ref_normal)))))
        det_d.append(s * abs(p.normal @ ref_centre + p.offset))
        offsets_mm.append((tp.label, e2e_d[-1] * 1000))
        per_plane.append(f"{tp.label} {len(p.inlier_indices)}/{len(seen)} pts: e2e {e2e_n[-1]:.2f} deg "
                         f"{e2e_d[-1] * 1000:.0f} mm, limit {ref_n[-1]:.2f} deg {ref_d[-1] * 1000:.0f} mm, "
                         f"detector {det_n[-1]:.2f} deg {det_d[-1] * 1000:.1f} mm")
    o = orient_scene(rec.points_xyz, planes, rec.world_from_cv_cam)
    up_err = float(np.degrees(np.arccos(min(1.0, (rot @ o.up)[2]))))
    oriented = label_planes(planes, o.up, planes.distance_threshold)  # the labels the pipeline reports
    floor = [i for i in owner if truth[i].label == "floor"]
    up_det = float("nan")
    if floor:
        ref_floor = _robust_plane(rec.points_xyz[labels == floor[0]])[0]
        up_det = float(np.degrees(np.arccos(min(1.0, abs(o.up @ ref_floor)))))
    return {
        "name": f"{'tracked' if system == 'ours' else system} {clip.name} ({gt['width']}x{gt['height']}, "
                f"{len(rec.frames)} frames, {gt['generator']['motion']})",
        "points": len(rec.points_xyz), "labelled": int(np.sum(labels >= 0)), "units": s,
        "true": len(wanted), "found": len(owner),
        "missed": [f"{truth[i].label}" for i in wanted if i not in owner],
        "spurious": [(oriented[j].label, len(planes[j].inlier_indices)) for j in range(len(planes)) if j not in matched],
        "e2e_normal_deg": max(e2e_n, default=float("nan")), "e2e_offset_m": max(e2e_d, default=float("nan")),
        "ref_normal_deg": max(ref_n, default=float("nan")), "ref_offset_m": max(ref_d, default=float("nan")),
        "det_normal_deg": max(det_n, default=float("nan")), "det_offset_m": max(det_d, default=float("nan")),
        "up_deg": up_err, "up_det_deg": up_det, "band_m": planes.distance_threshold * s,
        "time_s": time_s, "cpu_s": cpu_s, "track_s": track_s,
        "reproj_ours_px": reproj_ours_px, "reproj_truth_px": reproj_truth_px,
        "per_plane": per_plane, "offsets_mm": sorted(offsets_mm),
        "wrong_labels": [oriented[j].label for i, (j, _) in owner.items() if oriented[j].label != truth[i].label],
        "cloud_err_m": float(np.median(np.abs(np.sum(aligned[labels >= 0] * normals_l, axis=1) + offsets_l))),
        "cam_rot_deg": float(np.median(rotation_angle_deg(
            np.einsum("ij,njk,nlk->nil", rot, rec.world_from_cv_cam[:, :3, :3], true_cv[:, :3, :3])))),
    }


TRACKED_HEADER = (
    "| case | points (on a true plane) | true planes | found | spurious | normal err e2e / tracker limit / "
    "detector (deg) | offset err e2e / tracker limit / detector (mm) | up err e2e / detector (deg) | band (mm) "
    "| labels | cloud off its surfaces (mm) | camera rotation err (deg) | reproj px ours / true cameras "
    "| detect time (s) | track time (s) |")


def render_tracked(rows: list[dict]) -> list[str]:
    t = TARGETS
    lines = [
        "", "## Tracked clips (the camera tracker's sparse cloud)", "",
        "`core.tracking.track` on each generated clip, then, as the pipeline does, the focal that squares the room "
        "where the planes of a self-calibrated solve come out off square (`core.focal_from_planes`, part of the "
        "track time), `detect_planes` on `rec.points_xyz` with the points' directions of sight "
        "(`Reconstruction.view_directions`, as `process` gives them) and `orient_scene` "
        "for up. True surface of a tracked point: its 2D track "
        "triangulated with the true cameras, within 5 cm of a true plane (points off every true plane: objects, "
        "table legs, and tracks too noisy to place). A detected plane is the true surface that >= 60 % (and >= 10) "
        "of its inliers with a known surface lie on; spurious = matches none or a duplicate. Errors are the worst over the true planes "
        f"with >= {MIN_SUPPORT} tracked points. *End to end*: after the Sim(3) that best maps the tracked cameras "
        "onto the true ones (their centres and a point 1.5 m ahead of each: centres alone leave a short orbit's "
        "rotation about its chord loose, which put orbit_960d's table top 5 mm high); offset = distance of the centre of the seen part of the true surface "
        "from the plane. *Tracker limit*: the same errors for a plane fitted (robust least squares) to the tracker's "
        "own points of that surface, i.e. what a perfect detector would get. *Detector*: detected plane vs that "
        "fitted plane (metres via that Sim(3)'s scale). Up (detector): angle between the up found and the fitted "
        "floor plane's normal. *Cloud off its surfaces*: median distance of the tracked points (after the "
        "alignment) from the true plane they were seen on; *camera rotation err*: median angle between the "
        "aligned and true camera orientations (both are tracker errors, not detector errors). *Reproj px ours / true "
        "cameras*: the mean reprojection error of the tracks under our solve, and under the true cameras with each "
        "track triangulated by them (`bench.metrics.track_reprojection_px`): where the truth's is no lower, the "
        "tracks do not prefer the true scene to the solve, and the tracker-limit error is the footage's.", "",
        f"Targets (end to end): normal <= {t['normal_deg']} deg, offset <= {t['offset_m'] * 100:.0f} cm, no spurious "
        f"plane, up <= {t['up_deg']} deg.", "",
        TRACKED_HEADER, "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [_tracked_row(r) for r in rows]
    ok = [r for r in rows if r["found"] == r["true"] and not r["spurious"] and r["e2e_normal_deg"] <= t["normal_deg"]
          and r["e2e_offset_m"] <= t["offset_m"] and r["up_deg"] <= t["up_deg"]]
    found_all = [r for r in rows if r["found"] == r["true"] and not r["spurious"]]
    full = [r for r in rows if r["true"]]  # tripod solves place no planes (and their tracks triangulate to nothing)
    unpreferred = [r for r in full if r["reproj_truth_px"] >= r["reproj_ours_px"]]
    lines += ["", f"End-to-end targets met: {len(ok)}/{len(rows)} clips; all true planes found with no spurious "
              f"plane: {len(found_all)}/{len(rows)}. The end-to-end errors are bounded below by the tracker limit "
              "column: the tracked cloud is not a similarity of the true scene. On "
              f"{len(unpreferred)}/{len(full)} clips with planes the true cameras explain the tracks no better than "
              "our solve does (reproj column), so there the tracker-limit error is what these tracks determine, "
              "not a fault of the solve: only more accurate or longer tracks would shrink it."]
    return lines


def _tracked_row(r: dict) -> str:
    missed = f" (missed: {', '.join(r['missed'])})" if r["missed"] else ""
    spur = f"{len(r['spurious'])}" + (f" {r['spurious']}" if r["spurious"] else "")
    return (f"| {r['name']} | {r['points']:,} ({r['labelled']:,}) | {r['true']} | {r['found']}{missed} | {spur} "
            f"| {r['e2e_normal_deg']:.2f} / {r['ref_normal_deg']:.2f} / {r['det_normal_deg']:.2f} "
            f"| {r['e2e_offset_m'] * 1000:.0f} / {r['ref_offset_m'] * 1000:.0f} / {r['det_offset_m'] * 1000:.1f} "
            f"| {r['up_deg']:.2f} / {r['up_det_deg']:.2f} | {r['band_m'] * 1000:.0f} "
            f"| {'ok' if not r['wrong_labels'] else 'wrong: ' + ', '.join(r['wrong_labels'])} "
            f"| {r['cloud_err_m'] * 1000:.0f} | {r['cam_rot_deg']:.2f} "
            f"| {r['reproj_ours_px']:.3f} / {r['reproj_truth_px']:.3f} | {r['time_s']:.2f} | {r['track_s']:.1f} |")


def render_anchor(ours: list[dict], anchor: list[dict]) -> list[str]:
    """COLMAP's cloud next to ours on the same clips: what the footage allows a mature SfM, per plane."""
    by_name = {r["name"].split(" ", 2)[1]: r for r in ours}
    lines = ["", "## The same clips through COLMAP (anchor)", "",
             "COLMAP (`bench/anchors.py`: SIFT, sequential matching, incremental mapping, from the same 26 mm focal "
             "guess) on the clips it registers fully, its sparse cloud scored exactly as ours above: what the "
             "footage allows a mature SfM. The end-to-end offset of each plane (mm) is listed under the table, "
             "COLMAP's beside ours.", "",
             TRACKED_HEADER, "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += [_tracked_row(r) for r in anchor]
    lines.append("")
    for r in anchor:
        clip = r["name"].split(" ", 2)[1]
        mine = by_name.get(clip)
        def offsets(row):
            return ", ".join(f"{label} {mm:.0f}" for label, mm in row["offsets_mm"])
        lines.append(f"- {clip}: COLMAP {offsets(r)}" + (f"; ours {offsets(mine)}" if mine else ""))
    return lines


# --- evaluation --------------------------------------------------------------------------------------

def support(points_m, plane: TruePlane, tol=0.01) -> int:
    """Points within `tol` of a true plane and inside its outline (its supporting points)."""
    near = np.abs(points_m @ plane.normal + plane.offset) < tol
    basis = np.linalg.svd(plane.polygon - plane.centre)[2][:2]
    uv = (points_m[near] - plane.centre) @ basis.T
    poly = (plane.polygon - plane.centre) @ basis.T
    lo, hi = poly.min(axis=0) - tol, poly.max(axis=0) + tol  # the outlines are rectangles
    return int(np.all((uv >= lo) & (uv <= hi), axis=1).sum())


def evaluate(case: Case, rng, repeats: int) -> dict:
    # Move the metric scene into arbitrary units: x_old = s R x + t (what an SfM solve hands over).
    s = float(np.exp(rng.uniform(np.log(0.2), np.log(5.0))))
    rot = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    shift = rng.normal(0, 3, 3)
    old_from_metric = np.eye(4)
    old_from_metric[:3, :3], old_from_metric[:3, 3] = s * rot, shift
    pts_old = case.points_m @ (s * rot).T + shift
    poses_old = old_from_metric @ case.world_from_cv_cam
    poses_old[:, :3, :3] /= s

    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        planes = detect_planes(pts_old)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    detected = []
    for p in planes:  # back to metric for the errors: n_m = R^T n, offset_m = (d + n.t) / s
        n_m = rot.T @ p.normal
        detected.append((n_m, (p.offset + p.normal @ shift) / s, p))

    wanted = [tp for tp in case.truth if support(case.points_m, tp) >= MIN_SUPPORT]
    used, normal_err, offset_err, missed = set(), [], [], []
    for tp in wanted:
        best = None
        for j, (n_m, d_m, _) in enumerate(detected):
            if j in used:
                continue
            angle = np.degrees(np.arccos(min(1.0, abs(n_m @ tp.normal))))
            dist = abs(n_m @ tp.centre + d_m)
            if angle < 5.0 and dist < 0.05 and (best is None or dist < best[2]):
                best = (j, angle, dist)
        if best is None:
            missed.append(tp.label)
            continue
        used.add(best[0])
        normal_err.append(best[1])
        offset_err.append(best[2])
    unlisted = [j for j, (n_m, d_m, _) in enumerate(detected) if j not in used and any(
        abs(n_m @ tp.normal) > np.cos(np.radians(5.0)) and abs(n_m @ tp.centre + d_m) < 0.05 for tp in case.unlisted)]
    spurious = [detected[j][2] for j in range(len(detected)) if j not in used and j not in unlisted]

    o = orient_scene(pts_old, planes, poses_old, None)
    up_true = rot @ [0.0, 0.0, 1.0]
    up_err = float(np.degrees(np.arccos(min(1.0, o.up @ up_true))))
    # user distance: two cloud points on the floor about 2 m apart (their noise included)
    floor_idx = np.flatnonzero(np.abs(case.points_m[:, 2]) < 0.02)
    a = floor_idx[np.argmin(np.linalg.norm(case.points_m[floor_idx, :2] - [1.0, 0.8], axis=1))]
    b = floor_idx[np.argmin(np.linalg.norm(case.points_m[floor_idx, :2] - [1.0, 2.8], axis=1))]
    true_d = float(np.linalg.norm(case.points_m[a] - case.points_m[b]))
    hint = ScaleHint(point_a=pts_old[a], point_b=pts_old[b], distance_m=round(true_d, 2))  # typed to 1 cm
    o_user = orient_scene(pts_old, planes, poses_old, hint)
    scale_err = abs(o_user.scale_m_per_unit * s - 1.0)
    floor_z = None
    fi = o.floor_plane
    if fi is not None:
        m = o_user.new_from_old
        z = (pts_old[planes[fi].inlier_indices] @ m[:3, :3].T + m[:3, 3])[:, 2]
        floor_z = float(np.median(z))
    default_err = abs(o.scale_m_per_unit * s - 1.0)
    return {
        "points": len(pts_old), "units": s, "noise": case.noise,
        "true": len(wanted), "found": len(normal_err), "missed": missed, "spurious": len(spurious),
        "spurious_detail": [(p.label, len(p.inlier_indices)) for p in spurious],
        "unlisted": [(detected[j][2].label, len(detected[j][2].inlier_indices)) for j in unlisted],
        "normal_deg": max(normal_err, default=float("nan")),
        "offset_m": max(offset_err, default=float("nan")),
        "up_deg": up_err, "up_source": o.up_source,
        "scale_err": scale_err, "default_scale_err": default_err, "floor_z_m": floor_z,
        "time_s": float(np.min(times)), "cpu_s": float(np.min(cpu)), "threshold_m": planes.distance_threshold / s,
    }


def render(rows: list[tuple[str, dict]], quick: bool, tracked: list[dict] = (), anchor: list[dict] = ()) -> str:
    t = TARGETS
    lines = [
        "# Planes benchmark", "",
        f"`python bench/planes.py{' --quick' if quick else ''}` on this machine (2 cores). Each cloud is moved into "
        "arbitrary units by a random similarity before detection (the units column is that scale); errors are "
        "converted back to metres with the true scale. Normal/offset errors are the worst over the true planes with "
        f">= {MIN_SUPPORT} supporting points; offset error = distance of the true surface's centre from the "
        "detected plane. Up: `orient_scene` from planes + camera path (no gravity). Scale: a user distance between "
        "two cloud points ~2 m apart, typed to the centimetre; default: the 1.4 m camera-height fallback.", "",
        f"Targets: normal <= {t['normal_deg']} deg, offset <= {t['offset_m'] * 100:.0f} cm, no spurious plane, up "
        f"<= {t['up_deg']} deg, scale <= {t['scale'] * 100:.0f} %, <= {t['t20k_s']} s for 20k points, "
        f"<= {t['t300k_s']} s for 300k. A plane found on a real flat face the clip's ground truth does not list "
        "(a table leg, the table top's edge) is neither required nor spurious; the spurious column names it.", "",
        "| case | points | noise | units | true planes | found | spurious | normal err (deg) | offset err (mm) "
        "| up err (deg) | scale err (user dist) | scale err (1.4 m default) | floor z (mm) | band (mm) | time (s) "
        "| CPU (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows:
        floor_z = "—" if r["floor_z_m"] is None else f"{r['floor_z_m'] * 1000:.2f}"
        missed = f" (missed: {', '.join(r['missed'])})" if r["missed"] else ""
        spur = f"{r['spurious']}" + (f" {r['spurious_detail']}" if r["spurious"] else "")
        if r.get("unlisted"):
            spur += f" (+ {len(r['unlisted'])} on a table leg or edge: {r['unlisted']})"
        lines.append(
            f"| {name} | {r['points']:,} | {r['noise']} | {r['units']:.3g} | {r['true']} | {r['found']}{missed} "
            f"| {spur} | {r['normal_deg']:.3f} | {r['offset_m'] * 1000:.2f} | {r['up_deg']:.3f} "
            f"| {r['scale_err'] * 100:.2f} % | {r['default_scale_err'] * 100:.1f} % | {floor_z} "
            f"| {r['threshold_m'] * 1000:.1f} | {r['time_s']:.2f} | {r['cpu_s']:.2f} |")
    ok = all(r["found"] == r["true"] and r["spurious"] == 0 and r["normal_deg"] <= t["normal_deg"]
             and r["offset_m"] <= t["offset_m"] and r["up_deg"] <= t["up_deg"] and r["scale_err"] <= t["scale"]
             for _, r in rows)
    t20 = [r["time_s"] for _, r in rows if r["points"] <= 25_000]
    t300 = [r["time_s"] for _, r in rows if r["points"] > 100_000]
    ok_rows = [name for name, r in rows if r["found"] == r["true"] and r["spurious"] == 0
               and r["normal_deg"] <= t["normal_deg"] and r["offset_m"] <= t["offset_m"]
               and r["up_deg"] <= t["up_deg"] and r["scale_err"] <= t["scale"]]
    lines += ["", f"All accuracy targets met: **{'yes' if ok else 'no'}** ({len(ok_rows)}/{len(rows)} cases). "
              "Time: wall clock (best of 3 for 20k points, one run for 300k) on a machine shared with other jobs; "
              f"CPU is this process's CPU time (the k-NN queries use both cores); 1-minute load average at the end: "
              f"{os.getloadavg()[0]:.1f} on 2 cores. Slowest 20k-point case: "
              f"{max(t20, default=float('nan')):.2f} s; slowest 300k-point case: {max(t300, default=float('nan')):.2f} s.",
              "", "The 1.4 m default scale is a fallback (its error is how far the true camera height is from 1.4 m);"
              " the report names its source so a user knows to give a distance."]
    if tracked:
        lines += render_tracked(list(tracked))
    if anchor:
        lines += render_anchor(list(tracked), list(anchor))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one synthetic room of each density, no clips")
    ap.add_argument("--no-anchor", action="store_true", help="skip COLMAP on ANCHOR_CLIPS (1-2 min per clip)")
    ap.add_argument("--save-fixture", metavar="CLIP_DIR", type=Path,
                    help="only track CLIP_DIR/clip.mp4 and save its cloud for the tests (see save_fixture)")
    args = ap.parse_args(argv)
    if args.save_fixture:
        save_fixture(args.save_fixture)
        return 0
    rng = np.random.default_rng(0)
    cases = []
    for seed in range(1 if args.quick else 3):
        pts, truth, cams, noise = synthetic_room(np.random.default_rng(seed), 20_000, range_noise=None)
        cases.append(Case(f"room SfM-like #{seed}", pts, truth, cams, noise))
    for seed in range(1 if args.quick else 2):
        pts, truth, cams, noise = synthetic_room(np.random.default_rng(100 + seed), 300_000, range_noise="tof")
        cases.append(Case(f"room depth-camera #{seed}", pts, truth, cams, noise))
    if not args.quick:  # the known limit: 2-4 cm noise on far walls
        pts, truth, cams, noise = synthetic_room(np.random.default_rng(200), 300_000, range_noise="kinect1")
        cases.append(Case("room Kinect-v1-like (limit)", pts, truth, cams, noise))
    pts, truth, cams, noise = near_parallel(np.random.default_rng(7))
    cases.append(Case("mat 1 cm over floor, shelf 30 cm, table 70 cm", pts, truth, cams, noise))
    clips = [] if args.quick else sorted(ensure_clip(name) for name in RECIPES)
    for clip in clips:
        case = clip_case(clip, np.random.default_rng(1))
        if case is not None:
            cases.append(case)
    rows = []
    for case in cases:
        r = evaluate(case, rng, repeats=3 if len(case.points_m) <= 25_000 else 1)
        rows.append((case.name, r))
        print(f"{case.name}: found {r['found']}/{r['true']} spurious {r['spurious']} normal {r['normal_deg']:.3f} deg "
              f"offset {r['offset_m'] * 1000:.2f} mm up {r['up_deg']:.3f} deg scale {r['scale_err'] * 100:.2f} % "
              f"time {r['time_s']:.2f} s", flush=True)
    tracked = []
    for clip in clips:
        r = tracked_case(clip)
        if r is not None:
            tracked.append(r)
            print(f"{r['name']}: found {r['found']}/{r['true']} spurious {len(r['spurious'])} normal e2e "
                  f"{r['e2e_normal_deg']:.2f} (tracker limit {r['ref_normal_deg']:.2f}, detector "
                  f"{r['det_normal_deg']:.2f}) deg offset e2e {r['e2e_offset_m'] * 1000:.0f} (limit "
                  f"{r['ref_offset_m'] * 1000:.0f}, detector {r['det_offset_m'] * 1000:.1f}) mm up "
                  f"{r['up_deg']:.2f} (detector {r['up_det_deg']:.2f}) deg", flush=True)
            for line in r["per_plane"]:
                print("   ", line)
    anchor = []
    if not args.quick and not args.no_anchor:
        for name in ANCHOR_CLIPS:
            print(f"COLMAP on {name} ...", flush=True)
            r = tracked_case(ensure_clip(name), "colmap")
            if r is not None:
                anchor.append(r)
                for line in r["per_plane"]:
                    print("   ", line)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(render(rows, args.quick, tracked, anchor))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
