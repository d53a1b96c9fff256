"""The batch pipeline's core half: footage → reconstruction → planes → fits, no Blender.

`run_core` computes everything that needs no bpy and returns a `CoreResult`; the add-on's
job layer then writes Blender data from it on the main thread. Cancelling raises
`core.errors.Cancelled` before anything is written.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from . import cache
from .blas import one_blas_thread
from .camera import Intrinsics
from .errors import FootageError, GalleryError
from .footage import MIN_TRACK_FRAMES, FootageInfo, open_footage
from .progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress, sub_progress
from .reconstruction import Reconstruction
from .report import STAGE_NAMES, StageStatus
from .densify import boxes_above_supports, dense_view_frames, densify_regions, with_dense_points
from .fitting import FitOptions, fit_gallery, scale_setting_fits, scene_scale_m_per_unit
from .fitting_cluster import cluster_boxes
from .gallery import Gallery
from .depth_views import DepthViews
from .depth_fusion import lazy_maps
from .depth_objects import boxes_mostly_inside, boxes_overlap, fusion_crops, object_boxes
from .depth_occluders import depth_cameras, fused_object_occluders
from .depth_planes import refit_supports
from .occluders import dilate, gallery_occluder, plane_occluder, under_outline, unknown_object_occluder
from .orient import ScaleHint, orient_scene, relabel_planes, transform_plane
from .focal_from_planes import square_room_focal
from .planes import detect_planes
from .sidecar_align import Alignment, align_to_frames, align_track, angular_speed_from_gyro
from .sidecar_use import metric_scale_from_phone, refine_with_phone_priors, scale_hint_centres, sidecar_gravity
from .sidecars import (DepthFrames, ImuLog, PhoneTrack, capture_folder_of, check_loader_options, load_capture,
                       load_sidecar)
from .tracking import TrackOptions, track



#: Scale sources the gallery is fitted at rather than refining them: the phone's poses are metric to a fraction
#: of a percent (its IMU measured them; the sidecar benchmark: 0.01–0.6 %), what a free-scale fit implies only to
#: a few (demo_640d's cracker box 1.7 %, orbit_960d's foam brick 6 %), and a look-alike of another size not at all.
MEASURED_SCALES = ("user_distance", "sidecar_poses")
#: One object alone rescaling the scene by more than this is flagged for the user to check.
LONE_RESCALE_WARNING = 1.5
#: How far off the oriented scene's metres may be (its scale from the default camera height assumes a phone held
#: 1.4 m up: 0.7–2.8 m covers table-top to overhead shots); a gallery fit implying more is a look-alike's.
SCENE_SCALE_SLACK = 2.0
#: Fewest points an unknown object's occluder is built from.
UNKNOWN_MIN_POINTS = 20


@dataclass
class ProcessOptions:
    frames: tuple[int, int] | None = None  # inclusive, 1-based; None = the whole clip
    focal_mm: float | None = None  # 35 mm-equivalent prior; None = phone default
    camera_height_m: float | None = None  # the user's camera height over the floor, in place of the 1.4 m default
    # a known distance (Set Scale): (point a, point b) in the tracker's frame and their distance in metres
    user_distance: tuple[np.ndarray, np.ndarray, float] | None = None
    gallery_dir: str | None = None
    dilation_mm: float = 0.0  # grow occluders at the silhouette (conservative occlusion)
    cache_dir: str | None = None  # reuse reconstructions keyed by footage and settings
    proxy_max_side: int = 960  # track on frames downscaled to this longer side
    sidecar: str | None = None  # a generic IMU or pose file (CSV/JSON) recorded with a plain video
    sidecar_options: dict = field(default_factory=dict)  # its loader's keywords: convention, time_unit, ...
    threads: int = 0  # OpenCV worker threads; 0 = every core
    preview: bool = False
    simulate: bool = False
    track_only: bool = False
    fit_seed: int = 0  # the gallery fit's RANSAC seed (the benchmark measures how much a result depends on it)


@dataclass
class CoreResult:
    footage: FootageInfo
    intrinsics: Intrinsics
    intrinsics_source: str
    frame_range: tuple[int, int]
    reconstruction: Reconstruction | None = None  # in the oriented world once orient has run
    tracked: Reconstruction | None = None  # the tracker's own frame: orientation always starts from it
    orientation: dict | None = None
    planes: list = field(default_factory=list)
    objects: list = field(default_factory=list)
    stages: dict[str, StageStatus] = field(default_factory=dict)
    world_from_recon: np.ndarray | None = None  # similarity from the tracker's frame to the oriented world
    gallery: Gallery | None = None
    occluders: list = field(default_factory=list)
    # the frames that saw each densified point (the last len(...) points of reconstruction), -1 pads
    dense_view_frames: np.ndarray | None = None
    phone_track: PhoneTrack | None = None  # from a capture folder or --sidecar
    imu: ImuLog | None = None
    depth: DepthFrames | None = None  # a LiDAR capture's depth maps
    alignment: Alignment | None = None  # how the sidecars' clock maps onto the video frames
    sidecar: dict | None = None  # report.json's sidecar section

    def planes_report(self) -> list[dict]:
        return [p.to_report() for p in self.planes]

    def objects_report(self) -> list[dict]:
        """report.json's objects: `world_from_object` maps the entry's source-mesh coordinates in metres."""
        out = []
        for obj in self.objects:
            d = obj.to_report()
            if obj.gallery_id is not None and self.gallery is not None:
                entry = self.gallery.get(obj.gallery_id)
                mesh_from_source_m = np.asarray(entry.mesh_from_source, dtype=np.float64) @ np.diag(
                    [1.0 / entry.metres_per_unit] * 3 + [1.0])
                d["world_from_object"] = (np.asarray(obj.world_from_object) @ mesh_from_source_m).tolist()
                d["name"] = entry.name
            out.append(d)
        return out


def parse_frame_range(text: str, frame_count: int | None = None) -> tuple[int, int]:
    """'A:B' (inclusive, 1-based; either side may be empty) → (A, B)."""
    start, sep, end = text.partition(":")
    if not sep:
        raise ValueError(f"frame range {text!r} must look like A:B, e.g. 1:120")
    try:
        a = int(start) if start.strip() else 1
        b = int(end) if end.strip() else (frame_count or 0)
    except ValueError:
        raise ValueError(f"frame range {text!r}: A and B must be whole numbers") from None
    if a < 1 or (b and b < a):
        raise ValueError(f"frame range {text!r}: need 1 <= A <= B")
    return a, b


def resolve_frame_range(info: FootageInfo, frames: tuple[int, int] | None) -> tuple[int, int]:
    if frames is None:
        return 1, info.frame_count
    a, b = frames
    if a > info.frame_count:
        raise FootageError(f"frame range {a}:{b or ''} starts past the footage's last frame ({info.frame_count})")
    b = b or info.frame_count
    if b > info.frame_count:
        raise FootageError(f"frame range {a}:{b} is past the footage's last frame ({info.frame_count})")
    if b - a + 1 < MIN_TRACK_FRAMES:
        raise FootageError(f"frame range {a}:{b} holds {b - a + 1} frame(s); at least {MIN_TRACK_FRAMES} are needed "
                           "to track")
    return a, b


def run_tracking(result: CoreResult, options: ProcessOptions, progress: ProgressFn = no_progress,
                 should_cancel: CancelFn = never_cancel) -> None:
    """Solve the camera (or reuse a cached solve); a TrackingError propagates, tripod mode is 'degraded'."""
    t0 = time.perf_counter()
    a, b = result.frame_range
    if options.threads:
        cv2.setNumThreads(options.threads)
    track_options = TrackOptions(frame_start=a, frame_end=b, focal_mm=options.focal_mm,
                                 intrinsics=result.intrinsics if result.intrinsics_source == "capture" else None,
                                 proxy_max_side=options.proxy_max_side)
    key = cache.tracking_key(result.footage, asdict(track_options)) if options.cache_dir else None
    rec = cache.load_reconstruction(options.cache_dir, key) if key else None
    if rec is None:
        rec = track(result.footage, track_options, progress, should_cancel)
        if key:
            cache.save_reconstruction(options.cache_dir, key, rec)
    else:
        progress(1.0, "Reused the cached camera solve")
    result.tracked = result.reconstruction = rec
    if rec.mode == "tripod":
        reason = rec.quality.get("mode_reason") or "too little parallax: solved as a tripod (rotation-only) shot"
        result.stages["tracking"] = StageStatus("degraded", reason, time.perf_counter() - t0)
    else:
        result.stages["tracking"] = StageStatus("done", seconds=time.perf_counter() - t0)


@one_blas_thread
def run_orient_and_fit(result: CoreResult, options: ProcessOptions, progress: ProgressFn = no_progress,
                       should_cancel: CancelFn = never_cancel) -> None:
    """Planes → Z-up metric world → gallery fits; a fitted known-size object sets the final scale.

    The first orientation uses the best scale known without the gallery (the user's distance, the phone's
    poses, else the camera height). With a measured scale (MEASURED_SCALES) the gallery is fitted at it; otherwise fits are
    made with unknown scale in that frame, and the scale they imply is then applied about the origin (which
    lies on the floor, so the floor stays at z = 0).
    """
    t0 = time.perf_counter()
    alignment = result.alignment = _sidecar_alignment(result, result.tracked)
    rec, phone_from_tracked = _refine_with_phone(result, result.tracked, alignment)
    check_cancel(should_cancel)
    progress(0.0, "Detecting planes")
    detection = detect_planes(rec.points_xyz, progress=sub_progress(progress, 0.0, 0.3), should_cancel=should_cancel,
                              view_dirs=rec.view_directions())
    if result.phone_track is None:  # a phone-refined track was adjusted with its pose priors: not re-adjusted here
        rec, squared = square_room_focal(rec, list(detection))
        if squared is not None:
            rec.quality["focal_from_planes"] = squared.to_report()
            if squared.applied:
                detection = detect_planes(rec.points_xyz, should_cancel=should_cancel, view_dirs=rec.view_directions())
    gravity, scale_hint = _sidecar_hints(result, rec, alignment)
    if options.camera_height_m:
        scale_hint = replace(scale_hint or ScaleHint(), camera_height_m=options.camera_height_m)
    if options.user_distance is not None:
        a, b = (phone_from_tracked[:3, :3] @ np.asarray(p, dtype=np.float64) + phone_from_tracked[:3, 3]
                for p in options.user_distance[:2])
        scale_hint = replace(scale_hint or ScaleHint(), point_a=a, point_b=b, distance_m=options.user_distance[2])
    orientation = orient_scene(rec.points_xyz, list(detection), rec.world_from_cv_cam, scale=scale_hint,
                               gravity=gravity)
    rec = rec.transformed(orientation.new_from_old)
    planes = relabel_planes([transform_plane(p, orientation.new_from_old) for p in detection])
    lift, planes, refits = _supports_from_depth(result, rec, planes)
    rec = rec.transformed(lift)
    world_from_recon = lift @ orientation.new_from_old @ phone_from_tracked
    # detection guesses up from the planes alone; orientation's own up (cameras, gravity) supersedes it
    warnings = [w for w in detection.warnings if not w.startswith("up guessed")] + list(orientation.warnings)
    report = orientation.to_report()
    if refits:
        result.sidecar = {**(result.sidecar or {}), "supports_from_depth": [r.to_report() for r in refits]}
    result.stages["orient"] = StageStatus("done" if planes else "degraded",
                                          "; ".join(warnings) if warnings else "", time.perf_counter() - t0)
    check_cancel(should_cancel)

    objects = []
    if options.gallery_dir:
        t1 = time.perf_counter()
        gallery = result.gallery = Gallery.open(options.gallery_dir)
        # sparse clouds are too thin on objects: triangulate many more points above the table tops
        dense = densify_regions(result.footage, rec, boxes_above_supports(planes),
                                progress=sub_progress(progress, 0.3, 0.35), should_cancel=should_cancel)
        rec = with_dense_points(rec, dense)
        # that pass spreads its budget over the whole table; a second one over each object cluster's box gives
        # the objects several times more points (for the fit, and for the occluders of unknown objects)
        fit_options = FitOptions(scale_range=(1.0 / SCENE_SCALE_SLACK, SCENE_SCALE_SLACK),  # the scene is in metres
                                 seed=options.fit_seed)
        boxes = cluster_boxes(rec.points_xyz, planes, np.array([0.0, 0.0, 1.0]), False, fit_options.min_cluster_points)
        objects_dense = densify_regions(result.footage, rec, boxes, progress=sub_progress(progress, 0.35, 0.4),
                                        should_cancel=should_cancel)
        objects_dense = [d.above(lo[2]) for d, (lo, _) in zip(objects_dense, boxes)]
        rec = with_dense_points(rec, objects_dense)
        result.dense_view_frames = dense_view_frames(dense + objects_dense)
        cameras = [None] * result.footage.frame_count
        for frame, pose in zip(rec.frames, rec.world_from_cv_cam):
            cameras[frame - 1] = (pose, rec.intrinsics)
        depth = _depth_cameras(result, rec, [])  # why depth is unusable, if it is, the occluder stage reports
        depth_views = None if depth is None else DepthViews.load(*lazy_maps(result.depth), result.depth.intrinsics,
                                                                 *depth)
        measured = orientation.scale_source in MEASURED_SCALES
        objects = fit_gallery(rec.points_xyz, planes, gallery, cameras, rec.observations, scale_known=measured,
                              options=fit_options, progress=sub_progress(progress, 0.4, 1.0),
                              should_cancel=should_cancel, moving_observations=rec.moving_observations,
                              depth_views=depth_views)
        factor = None if measured else scene_scale_m_per_unit(objects)
        note = f"; fitted at the {orientation.scale_source} scale" if measured else ""
        if factor:
            rescale = np.diag([factor, factor, factor, 1.0])
            rec = rec.transformed(rescale)
            planes = [transform_plane(p, rescale) for p in planes]
            for obj in objects:
                obj.world_from_object = rescale @ obj.world_from_object
                if obj.bbox_world is not None:
                    obj.bbox_world = (obj.bbox_world[0] * factor, obj.bbox_world[1] * factor)
            world_from_recon = rescale @ world_from_recon
            note += lone_rescale_note(objects, factor)
            # which fits set it, and what they replaced: one wrong fit sets a wrong scene scale, so a user can check
            report["scale"] = {"value": float(orientation.scale_m_per_unit * factor), "source": "gallery_object",
                               "objects": sorted({o.gallery_id for o in scale_setting_fits(objects)}),
                               "replaced": dict(report["scale"])}
        fitted = sum(o.gallery_id is not None for o in objects)
        result.stages["gallery_fit"] = StageStatus("done", f"{fitted} fitted, {len(objects) - fitted} unknown{note}",
                                                   time.perf_counter() - t1)
    else:
        result.stages["gallery_fit"] = StageStatus("skipped", "no gallery given (--gallery DIR)")
    result.reconstruction = rec
    result.planes = planes
    result.objects = objects
    result.orientation = report
    result.world_from_recon = world_from_recon
    progress(1.0, "Oriented")


def lone_rescale_note(objects: list, factor: float) -> str:
    """The gallery stage's warning when a single fit rescaled the scene a lot: a look-alike fitted at the wrong
    size does exactly that, and no other object in the scene confirms it."""
    setters = scale_setting_fits(objects)
    if len(setters) != 1 or abs(np.log(factor)) <= np.log(LONE_RESCALE_WARNING):
        return ""
    return (f"; one object alone ({setters[0].gallery_id}) rescaled the scene by {factor:.3g}×: check that fit, "
            "or set the scale from a known distance (Set Scale)")


def _sidecar_alignment(result: CoreResult, rec: Reconstruction):
    """How the phone's logs map onto the footage's frames (None without sidecars). Frame-based, so it holds
    for the track in any world, before and after the phone-prior refinement."""
    if result.phone_track is not None:
        return align_track(result.phone_track, result.footage.timestamps_s, rec=rec, imu=result.imu)
    if result.imu is not None:
        return align_to_frames(result.imu.timestamps_s, result.footage.timestamps_s, rec=rec,
                               sidecar_angular_speed=angular_speed_from_gyro(result.imu))
    return None


def _refine_with_phone(result: CoreResult, rec: Reconstruction, alignment) -> tuple[Reconstruction, np.ndarray]:
    """With phone poses: the track bundle-adjusted with them as priors, in the phone's metric world, and the
    similarity that took the tracker's world there (identity without phone poses, or for a tripod solve)."""
    if result.phone_track is None or rec.mode != "full":
        return rec, np.eye(4)
    refined, phone_from_tracked, report = refine_with_phone_priors(result.phone_track, rec, alignment)
    result.sidecar = {**(result.sidecar or {}), "phone_priors": report}
    return refined, phone_from_tracked


def _sidecar_hints(result: CoreResult, rec: Reconstruction, alignment):
    """Gravity (tracker world, pointing down) and a metric-scale hint from the phone's own data."""
    if alignment is None:
        return None, None
    report: dict = dict(result.sidecar or {})
    report["alignment"] = alignment.to_report()
    scale_hint = None
    if result.phone_track is not None:
        scale_hint = ScaleHint(sidecar_cam_centres_m=scale_hint_centres(result.phone_track, rec, alignment))
    gravity, report["gravity_source"] = sidecar_gravity(result.phone_track, result.imu, alignment, rec)
    report["gravity_used"] = gravity is not None
    report["scale_used"] = scale_hint is not None
    result.sidecar = report
    return gravity, scale_hint


#: Support holdouts start this far below their shadow catcher, so the two surfaces never z-fight.
SUPPORT_HOLDOUT_GAP_M = 0.002
#: How deep a support's holdout slab reaches (a table top's thickness).
SUPPORT_HOLDOUT_DEPTH_M = 0.03
#: Points this close to a support's slab (its edge, its underside) belong to the slab, not to an object.
SUPPORT_EDGE_MARGIN_M = 0.015


def run_occluders(result: CoreResult, options: ProcessOptions) -> None:
    """Closed holdout meshes: fitted objects (their gallery occluder), walls and other non-support
    planes (slabs), and unknown objects (fused from the capture's depth maps where it has them, else a
    height field over their support plane, or a hull)."""
    t0 = time.perf_counter()
    dilation_m = options.dilation_mm / 1000.0
    occluders, reasons = [], []
    for i, plane in enumerate(result.planes):
        if plane.label not in ("floor", "table"):
            occluders.append(plane_occluder(plane.polygon, plane.normal, name=f"Plane {i} ({plane.label})"))
        else:  # the shadow catcher is a surface; a slab just below it hides what is under or behind it
            below = plane.polygon - SUPPORT_HOLDOUT_GAP_M * plane.normal
            occluders.append(plane_occluder(below, plane.normal, thickness_m=SUPPORT_HOLDOUT_DEPTH_M,
                                            name=f"Plane {i} ({plane.label}) holdout"))
    supports = {p.label: p for p in result.planes if p.label in ("floor", "table")}
    points = result.reconstruction.points_xyz
    sight_lines = _sight_lines(result.reconstruction, result.dense_view_frames)
    depth = _depth_cameras(result, result.reconstruction, reasons)
    found = _depth_objects(result, depth) if depth is not None else []  # (support label, lo, hi) per object
    fitted = {}
    for i, obj in enumerate(result.objects):
        if obj.gallery_id is not None:
            entry = result.gallery.get(obj.gallery_id)
            mesh = result.gallery.load_model(obj.gallery_id).occluder
            fitted[i] = gallery_occluder(mesh.vertices, mesh.faces, obj.world_from_object, dilation_m,
                                         name=entry.name, gallery_id=entry.id)
            fitted[i].source["object"] = i  # which fit it is: a writer can tie the holdout to that object
    # what the depth found where a fit stands is that object: a piece of its cluster left unknown must not
    # fuse it again as a second, looser occluder
    used = {k for occ in fitted.values() for k in boxes_mostly_inside(found, (occ.vertices.min(axis=0),
                                                                              occ.vertices.max(axis=0)))}
    for i, obj in enumerate(result.objects):
        if i in fitted:
            occluders.append(fitted[i])
        else:
            support = supports.get(obj.support_plane)
            fused = []
            if depth is not None and obj.bbox_world is not None:
                cameras, m_per_unit = depth
                crops = fusion_crops(obj.bbox_world, support, found, used, supports)
                if not crops:
                    continue  # what depth found inside it is a fit's, or was fused for an earlier cluster
                for j, (on, box) in enumerate(crops):
                    fused += fused_object_occluders(result.depth, cameras, box,
                                                    None if on is None else (on.normal, on.offset), m_per_unit,
                                                    f"Unknown {i}" + (f".{j}" if len(crops) > 1 else ""), reasons,
                                                    [(p.normal, p.offset) for p in result.planes])
            occluders += [dilate(occ, dilation_m) for occ in fused]
            if not fused:
                own = points[obj.point_indices]
                # a table's edge and underside, clustered as an object on the floor: its holdout slab hides them
                hidden_by = []
                for other in supports.values():
                    if other is not support:
                        under = under_outline(own, other.polygon, other.normal, SUPPORT_HOLDOUT_DEPTH_M,
                                              SUPPORT_EDGE_MARGIN_M)
                        if under.any():
                            hidden_by.append(other.label)
                        own = own[~under]
                if hidden_by and len(own) < UNKNOWN_MIN_POINTS:
                    reasons.append(f"Unknown {i}: {len(obj.point_indices) - len(own)} of its {len(obj.point_indices)} "
                                   f"points lie under the {' and '.join(hidden_by)} (an edge or underside, which "
                                   "that surface's holdout already hides): no occluder of its own")
                    continue
                occ = unknown_object_occluder(own, support, (0.0, 0.0, 1.0), dilation_m, name=f"Unknown {i}",
                                              min_points=UNKNOWN_MIN_POINTS, reasons=reasons, sight_lines=sight_lines)
                if occ is not None:
                    occluders.append(occ)
    if depth is not None:
        unused = {k: box for k, box in enumerate(found) if k not in used}
        occluders += _depth_found_occluders(result, depth, unused, occluders, dilation_m, reasons)
    result.occluders = occluders
    status = "done" if occluders else "degraded"
    reason = "; ".join(reasons) if reasons else ("" if occluders else "nothing to occlude: no walls or objects found")
    result.stages["occluders"] = StageStatus(status, reason, time.perf_counter() - t0)


def _sight_lines(rec, dense_view_frames: np.ndarray | None = None,
                 max_lines: int = 80000) -> tuple[np.ndarray, np.ndarray]:
    """(camera centres, the points they saw) of up to max_lines lines of sight, evenly strided: the tracked
    points' observations, and the densified points (the last len(dense_view_frames) points) from each frame
    they were matched in. The dense lines are most of the evidence near objects: a sparse cloud has few points
    on the table around and behind an object, a dense one thousands."""
    point = rec.observations[:, 0].astype(np.int64)
    frame = rec.observations[:, 1].astype(np.int64)
    if dense_view_frames is not None and len(dense_view_frames):
        first = len(rec.points_xyz) - len(dense_view_frames)
        rows, cols = np.nonzero(dense_view_frames >= 0)
        point = np.concatenate([point, first + rows])
        frame = np.concatenate([frame, dense_view_frames[rows, cols]])
    pick = slice(None, None, max(1, int(np.ceil(len(point) / max_lines))))
    point, frame = point[pick], frame[pick]
    index, ok = rec.frame_index(frame)
    return rec.world_from_cv_cam[index[ok], :3, 3], rec.points_xyz[point[ok]]


def _depth_objects(result: CoreResult, depth) -> list:
    """(support label, lo, hi) of each object the depth maps show standing on a floor or table (core.depth_objects)."""
    cameras, m_per_unit = depth
    depths, confidences = lazy_maps(result.depth)
    return object_boxes(result.planes, depths, confidences, result.depth.intrinsics, cameras, m_per_unit)


def _depth_found_occluders(result: CoreResult, depth, found: dict, built: list, dilation_m: float,
                           reasons: list[str]) -> list:
    """Occluders fused for the objects the depth maps show (`found`: index → box, see _depth_objects) that no
    cluster or fit covers: the sparse cloud can miss an object the LiDAR measured in every frame."""
    cameras, m_per_unit = depth
    # what an occluder already covers (a fit's, a cluster's) is that object's
    taken = [(o.vertices.min(axis=0), o.vertices.max(axis=0)) for o in built if o.kind != "plane" and len(o.vertices)]
    supports = {p.label: p for p in result.planes if p.label in ("floor", "table")}
    planes = [(p.normal, p.offset) for p in result.planes]
    out = []
    for k, (label, lo, hi) in found.items():
        if any(boxes_overlap((lo, hi), t) for t in taken):
            continue
        support = supports[label]
        for occ in fused_object_occluders(result.depth, cameras, (lo, hi), (support.normal, support.offset),
                                          m_per_unit, f"Depth object {k}", reasons, planes):
            occ.source["found_by"] = "depth"
            out.append(dilate(occ, dilation_m))
            taken.append((occ.vertices.min(axis=0), occ.vertices.max(axis=0)))  # parts of one object fuse once
    return out


def _depth_cameras(result: CoreResult, rec: Reconstruction, reasons: list[str]):
    """(camera per depth frame, phone metres per world unit) when the capture's depth can be used with rec, else None."""
    if result.depth is None or result.alignment is None or result.phone_track is None:
        return None
    if rec.mode != "full":
        reasons.append("depth maps not used: the track has no metric translation (tripod or static camera)")
        return None
    m_per_unit, _ = metric_scale_from_phone(result.phone_track, rec, result.alignment)
    cameras = depth_cameras(result.depth, result.alignment, rec)
    if not any(c is not None for c in cameras):
        reasons.append("depth maps not used: none of them falls on a registered video frame")
        return None
    return cameras, m_per_unit


def _supports_from_depth(result: CoreResult, rec: Reconstruction, planes: list):
    """Floor and table re-fitted to the capture's depth maps (core.depth_planes), then the scene moved along z
    so the floor stays at z = 0: (new_from_old translation, planes, refits). Why depth is unusable, if it is,
    the occluder stage reports."""
    depth = _depth_cameras(result, rec, [])
    if depth is None:
        return np.eye(4), planes, []
    cameras, m_per_unit = depth
    depths, confidences = lazy_maps(result.depth)
    planes, refits = refit_supports(planes, depths, confidences, result.depth.intrinsics, cameras, m_per_unit)
    lift = np.eye(4)
    floor = next((p for p in planes if p.label == "floor"), None)
    if floor is not None and abs(floor.normal[2]) > 0.9:
        lift[2, 3] = floor.offset / floor.normal[2]  # the floor's height at the origin, removed
        planes = [transform_plane(p, lift) for p in planes]
    return lift, planes, refits


def apply_similarity(result: CoreResult, new_from_old: np.ndarray) -> None:
    """Move the oriented scene by a similarity (the UI's set floor / set scale): reconstruction,
    planes, objects and occluders together, so they stay consistent."""
    m = np.asarray(new_from_old, dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    result.reconstruction = result.reconstruction.transformed(m)
    result.planes = [transform_plane(p, m) for p in result.planes]
    result.planes = relabel_planes(result.planes)
    for obj in result.objects:
        obj.world_from_object = m @ obj.world_from_object
        if obj.bbox_world is not None:
            corners = np.array(obj.bbox_world) @ m[:3, :3].T + m[:3, 3]
            obj.bbox_world = (corners.min(axis=0), corners.max(axis=0))
    for occ in result.occluders:
        occ.vertices = occ.vertices @ m[:3, :3].T + m[:3, 3]
    if result.world_from_recon is not None:
        result.world_from_recon = m @ result.world_from_recon
    if result.orientation and result.orientation.get("scale"):
        result.orientation["scale"] = {"value": result.orientation["scale"]["value"] * scale,
                                       "source": result.orientation["scale"]["source"]}


def prepare(footage_path: str | Path, options: ProcessOptions) -> CoreResult:
    """Probe the footage (a phone capture folder's video and sidecars too) and start a result
    with the prior intrinsics (the footage stage)."""
    t0 = time.perf_counter()
    folder = capture_folder_of(footage_path)  # a capture's folder, or its rgb.mp4 as Import Footage takes it
    sidecar = options.sidecar and str(capture_folder_of(options.sidecar) or options.sidecar)
    if folder is not None and sidecar and Path(sidecar).resolve() == folder.resolve():
        check_loader_options(sidecar, "capture", options.sidecar_options)
        sidecar = None  # the footage's own capture, used whole (depth, calibration) as the footage's
    capture = load_capture(folder) if folder else None
    info = open_footage(capture.footage_path if capture else footage_path)
    frame_range = resolve_frame_range(info, options.frames)
    intrinsics = Intrinsics.phone_default(info.width, info.height, options.focal_mm)
    source = "user_focal_mm" if options.focal_mm else "phone_default"
    if capture is not None and not options.focal_mm:  # the phone's calibration, unless the user overrides it
        intrinsics, source = capture.intrinsics, "capture"
    result = CoreResult(info, intrinsics, source, frame_range)
    if capture is not None:
        result.phone_track, result.imu, result.depth = capture.track, capture.imu, capture.depth
        result.sidecar = {"source": f"capture folder {capture.folder}", "warnings": list(capture.warnings)}
    if sidecar:
        loaded = load_sidecar(sidecar, **options.sidecar_options)
        if isinstance(loaded, PhoneTrack):
            result.phone_track = loaded
        elif isinstance(loaded, ImuLog):
            result.imu = loaded
        else:
            result.phone_track, result.imu = loaded.track, loaded.imu
        kind = "poses" if isinstance(loaded, PhoneTrack) else "IMU" if isinstance(loaded, ImuLog) else "poses and IMU"
        source = f"sidecar {sidecar}"
        if result.sidecar:  # a capture folder's: the report keeps it, and says which of its logs the file replaces
            source = f"{result.sidecar['source']}; {source} (replaces its {kind})"
        result.sidecar = {**(result.sidecar or {}), "source": source}
    result.stages["footage"] = StageStatus("done", seconds=time.perf_counter() - t0)
    return result


def check_gallery(options: ProcessOptions) -> None:
    """Refuse a missing, empty or entry-less gallery before the minutes of tracking, not after them."""
    if options.gallery_dir and not Gallery.open(options.gallery_dir).entries:
        raise GalleryError(f"gallery {options.gallery_dir} has no entries to fit")


def run_core(footage_path: str | Path, options: ProcessOptions | None = None,
             progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> CoreResult:
    """Every core stage in order: footage, tracking, orient + gallery fit, occluders."""
    options = options or ProcessOptions()
    progress(0.0, "Reading footage")
    result = prepare(footage_path, options)
    if not options.track_only:
        check_gallery(options)
    check_cancel(should_cancel)
    run_tracking(result, options, sub_progress(progress, 0.02, 0.7), should_cancel)
    if options.track_only:
        for name in STAGE_NAMES[2:]:
            result.stages[name] = StageStatus("skipped", "track only")
    else:
        check_cancel(should_cancel)
        run_orient_and_fit(result, options, sub_progress(progress, 0.7, 0.95), should_cancel)
        check_cancel(should_cancel)
        run_occluders(result, options)
    progress(1.0, "Done")
    return result



