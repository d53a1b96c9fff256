"""Reference camera trackers for the tracking benchmark: Blender's libmv (through bpy) and COLMAP (pycolmap).

Each system (the anchors, and ours: `core.tracking.track`) runs in its own subprocess
(`python bench/anchors.py --system ours|blender|colmap --video V --out R.npz`) so its wall time and peak
RSS are its own (os.wait4); the result comes back as a `core.reconstruction.Reconstruction`.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from core.camera import Intrinsics, opencv_from_blender_cam  # noqa: E402
from core.reconstruction import Reconstruction  # noqa: E402

SYSTEMS = ("ours", "blender", "colmap")
#: Exit code of a subprocess whose system cannot be imported.
NOT_AVAILABLE = 3


@dataclass
class SystemRun:
    """One system on one clip: its reconstruction (None if it failed), wall time and peak memory."""

    system: str
    reconstruction: Reconstruction | None
    wall_s: float
    peak_mb: float
    error: str | None = None


def run_system(system: str, video: Path, focal_guess_mm: float, tripod: bool = False,
               timeout_s: float = 3600.0) -> SystemRun:
    """Run one system in a subprocess; measure its wall time and peak RSS.

    `tripod` tells Blender to use its tripod solver, as a user would for a tripod shot; the other
    systems decide for themselves.
    """
    work = Path(tempfile.mkdtemp(prefix=f"anchor_{system}_"))
    out = work / "result.npz"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--system", system, "--video", str(video),
           "--focal-mm", str(focal_guess_mm), "--out", str(out)] + (["--tripod"] if tripod else [])
    t0 = time.perf_counter()
    with open(work / "log.txt", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        timed_out = threading.Event()

        def kill() -> None:
            timed_out.set()
            proc.kill()

        # a blocking wait: its return marks the end exactly (polling added up to the poll period to
        # every wall time), and wait4 hands back the child's peak RSS
        timer = threading.Timer(timeout_s, kill)
        timer.start()
        _, status, usage = os.wait4(proc.pid, 0)
        timer.cancel()
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    peak_mb = usage.ru_maxrss / 1024.0  # Linux reports KiB
    rec, error = None, None
    if proc.returncode == 0 and out.exists():
        rec = Reconstruction.load_npz(out)
    elif timed_out.is_set():
        error = f"timed out after {timeout_s:.0f} s"
    else:
        lines = (work / "log.txt").read_text(errors="replace").strip().splitlines() or ["no output"]
        error = ("not available: " if proc.returncode == NOT_AVAILABLE else "failed: ") + lines[-1]
    shutil.rmtree(work, ignore_errors=True)
    return SystemRun(system, rec, wall, peak_mb, error)


# --- Blender / libmv -------------------------------------------------------------------------------


def track_blender(video: Path, focal_guess_mm: float, tripod: bool = False, redetect_every: int = 8) -> Reconstruction:
    """Track and solve like a batch script would: detect, track forward, re-detect, clean, solve (+ focal)."""
    import bpy

    from core.footage import IMAGE_EXTENSIONS

    bpy.ops.wm.read_homefile(app_template="")
    if video.is_dir():  # an image folder: Blender loads the sequence from its first image
        video = min(p for p in video.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    clip = bpy.data.movieclips.load(str(video))
    width, height = clip.size
    frames = clip.frame_duration
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, frames
    window = bpy.context.window_manager.windows[0]
    area = window.screen.areas[0]
    area.type = "CLIP_EDITOR"
    space = area.spaces.active
    space.clip = clip
    region = next(r for r in area.regions if r.type == "WINDOW")
    tracking = clip.tracking
    settings = tracking.settings
    scale = max(width, height) / 960.0
    settings.default_pattern_size = max(11, int(round(21 * scale)) | 1)
    settings.default_search_size = max(41, int(round(81 * scale)) | 1)
    settings.default_motion_model = "Loc"
    settings.default_pattern_match = "KEYFRAME"
    settings.use_default_brute = True
    settings.default_correlation_min = 0.9
    settings.default_frames_limit = 25
    settings.default_margin = 10
    settings.use_keyframe_selection = True
    settings.use_tripod_solver = tripod
    cam = tracking.camera
    cam.sensor_width = 36.0
    cam.units = "MILLIMETERS"
    cam.focal_length = focal_guess_mm * (max(width, height) / width)  # Blender's sensor spans the width
    cam.k1 = cam.k2 = cam.k3 = 0.0
    tracks = tracking.objects[0].tracks
    with bpy.context.temp_override(window=window, area=area, region=region, space_data=space, edit_movieclip=clip):
        for start in range(1, frames, redetect_every):
            scene.frame_set(start)
            space.clip_user.frame_current = start  # no redraw in background: the editor's frame must be set too
            before = {t.name for t in tracks}
            bpy.ops.clip.detect_features(placement="FRAME", margin=int(16 * scale), threshold=0.02,
                                         min_distance=int(40 * scale))
            for t in tracks:
                t.select = t.name not in before
            bpy.ops.clip.track_markers(backwards=False, sequence=True)
        scene.frame_set(1)
        space.clip_user.frame_current = 1
        for t in tracks:
            t.select = True
        bpy.ops.clip.clean_tracks(frames=10, error=0.0, action="DELETE_TRACK")
        # First solve with the focal guess held, drop the worst tracks, then refine the focal length.
        settings.refine_intrinsics_focal_length = False
        bpy.ops.clip.solve_camera()
        recon = tracking.objects[0].reconstruction
        if recon.is_valid and recon.average_error > 0.5:
            bpy.ops.clip.clean_tracks(frames=10, error=max(1.0, 2.0 * recon.average_error), action="DELETE_TRACK")
        settings.refine_intrinsics_focal_length = True
        bpy.ops.clip.solve_camera()
    recon = tracking.objects[0].reconstruction
    if not recon.is_valid or len(recon.cameras) == 0:
        raise RuntimeError("Blender's solver found no valid reconstruction")
    focal_px = cam.focal_length / cam.sensor_width * width
    pp = cam.principal_point_pixels
    intr = Intrinsics(focal_px, focal_px, pp[0] - 0.5, height - pp[1] - 0.5, width, height)
    cams = sorted(recon.cameras, key=lambda c: c.frame)
    poses = np.array([opencv_from_blender_cam(np.array(c.matrix, dtype=np.float64)) for c in cams])
    for p in poses:  # the solver's rotations carry float32 round-off
        u, _, vt = np.linalg.svd(p[:3, :3])
        p[:3, :3] = u @ vt
    pts, obs = [], []
    for t in tracks:
        if not t.has_bundle:
            continue
        for m in t.markers:
            if not m.mute:
                obs.append([len(pts), m.frame, m.co[0] * width - 0.5, (1.0 - m.co[1]) * height - 0.5])
        pts.append(list(t.bundle))
    obs_arr = np.array(obs).reshape(-1, 4)
    frame_numbers = np.array([c.frame for c in cams])
    counts = np.array([(obs_arr[:, 1] == f).sum() for f in frame_numbers])
    return Reconstruction(intr, frame_numbers, poses, np.array([c.average_error for c in cams]), counts,
                          np.array(pts).reshape(-1, 3), np.full((len(pts), 3), 128, np.uint8),
                          np.full(len(pts), recon.average_error), obs_arr,
                          mode="tripod" if tripod else "full",
                          quality={"average_error_px": recon.average_error, "tracks": len(tracks)})


# --- COLMAP ------------------------------------------------------------------------------------------


def track_colmap(video: Path, focal_guess_mm: float, work: Path) -> Reconstruction:
    """SIFT features, sequential matching, incremental mapping; the largest model wins."""
    import cv2
    import pycolmap

    from core.footage import iter_frames, open_footage

    info = open_footage(video)
    images = work / "images"
    images.mkdir(parents=True, exist_ok=True)
    for number, img in iter_frames(info):
        cv2.imwrite(str(images / f"frame_{number:05d}.png"), img)
    guess = Intrinsics.phone_default(info.width, info.height, focal_guess_mm)
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    reader.camera_params = f"{guess.fx},{guess.cx + 0.5},{guess.cy + 0.5},0"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    extraction.use_gpu = False
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 10
    pairing.num_threads = 2
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = 2
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 2
    options.random_seed = 0
    models = pycolmap.incremental_mapping(db, images, work / "sparse", options=options)
    if not models:
        raise RuntimeError("COLMAP registered no model")
    model = max(models.values(), key=lambda m: m.num_reg_images())
    return _from_colmap(model, info.width, info.height)


def _from_colmap(model, width: int, height: int) -> Reconstruction:
    camera = next(iter(model.cameras.values()))
    params = np.asarray(camera.params)
    # SIMPLE_RADIAL: f, cx, cy, k1 with COLMAP's pixel centre at 0.5.
    intr = Intrinsics(params[0], params[0], params[1] - 0.5, params[2] - 0.5, width, height, "radial_k1", [params[3]])
    point_ids = sorted(model.points3D.keys())
    point_index = {pid: i for i, pid in enumerate(point_ids)}
    rows = []
    for image in sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.name):
        frame = int(Path(image.name).stem.split("_")[-1])
        cam_from_world = np.eye(4)
        cam_from_world[:3, :] = image.cam_from_world().matrix()
        errs, obs = [], []
        for p2d in image.points2D:
            if p2d.has_point3D():
                xy = np.asarray(p2d.xy) - 0.5
                obs.append([point_index[p2d.point3D_id], frame, xy[0], xy[1]])
                proj = image.project_point(model.points3D[p2d.point3D_id].xyz)
                if proj is not None:
                    errs.append(np.linalg.norm(np.asarray(proj) - np.asarray(p2d.xy)))
        rows.append((frame, np.linalg.inv(cam_from_world), float(np.mean(errs)) if errs else np.nan, obs))
    points = np.array([model.points3D[p].xyz for p in point_ids]).reshape(-1, 3)
    return Reconstruction(
        intr, [r[0] for r in rows], np.array([r[1] for r in rows]), [r[2] for r in rows],
        [len(r[3]) for r in rows], points,
        np.array([model.points3D[p].color for p in point_ids], np.uint8).reshape(-1, 3),
        np.array([model.points3D[p].error for p in point_ids]),
        np.array([o for r in rows for o in r[3]]).reshape(-1, 4), "full",
        {"models": 1, "registered": len(rows)})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Run one reference tracker on a clip (subprocess of run_system).")
    ap.add_argument("--system", choices=SYSTEMS, required=True)
    ap.add_argument("--video", type=Path, required=True)
    ap.add_argument("--focal-mm", type=float, default=26.0, help="initial 35 mm-equivalent focal length")
    ap.add_argument("--tripod", action="store_true", help="Blender: use the tripod solver")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    try:
        rec = _run(args)
    except Exception as exc:  # the last log line is the parent's one-line reason
        import traceback

        traceback.print_exc()
        print(f"{type(exc).__name__}: {exc}")
        return 1
    if rec is None:
        return NOT_AVAILABLE
    rec.save_npz(args.out)
    print(json.dumps({"frames": len(rec.frames), "focal_px": rec.intrinsics.fx}))
    return 0


def _run(args) -> Reconstruction | None:
    if args.system == "ours":
        try:
            from core.footage import open_footage
            from core.tracking import TrackOptions, track
        except Exception as exc:  # the tracker is optional for the benchmark
            print(f"core.tracking could not be imported: {exc}")
            return None
        return track(open_footage(args.video), TrackOptions(focal_mm=args.focal_mm))
    if args.system == "blender":
        return track_blender(args.video, args.focal_mm, args.tripod)
    with tempfile.TemporaryDirectory(prefix="colmap_") as work:
        return track_colmap(args.video, args.focal_mm, Path(work))


if __name__ == "__main__":
    sys.exit(main())
