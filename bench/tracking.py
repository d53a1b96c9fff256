"""Camera-tracking benchmark → bench/results/tracking.md and tracking.json.

Clips are rendered by tools/gen_clip.py with exact ground truth (cached under bench/work/clips/, re-rendered
only when their recipe changes): orbit, walk, pan (tripod), pure rotation (tripod) and two fast shakes with motion
blur, at 960×540 plus one 1920×1080, with true focal lengths up to ±15 % off the 26 mm phone default that
every system is given as its initial guess. Systems: ours (`core.tracking.track`), Blender's libmv and COLMAP
(bench/anchors.py), each in its own subprocess so wall time and peak RSS are its own.
Metrics (bench/metrics.py): frames registered, ATE as % of path after Sim(3) alignment, mean reprojection
error (as each system reports it), focal error, AR sliding drift/jitter of virtual points pinned to the table
top where the solve reconstructs it, and for tripod clips the rotation error relative to the first frame.
Photo sets (every n-th frame of a clip as PNG images) check that large motion between images registers.
Run: `python bench/tracking.py [--quick | --photos] [--systems ours,blender,colmap] [--clips NAME,...]`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.clips import CLIPS_DIR, QUICK_CLIPS, TRACKING_CLIPS as FULL_CLIPS, ensure_clip  # noqa: E402
from bench.anchors import run_system  # noqa: E402
from bench.metrics import evaluate, track_reprojection_px  # noqa: E402
from core.atomic import write_json, write_text  # noqa: E402
from core.camera import PHONE_FOCAL_MM, Intrinsics, opencv_from_blender_cam  # noqa: E402

RESULTS = REPO / "bench" / "results"
SYSTEMS = ("ours", "blender", "colmap")
TRIPOD_MOTIONS = ("pan", "rotate")

#: Photo sets: every n-th frame of a rendered clip as a folder of PNG images (large motion between images).
PHOTO_SETS = {
    "photos_orbit_960": dict(parent="orbit_960", every=5),  # 12 photos, 4° apart
    "photos_orbit_960_wide": dict(parent="orbit_960", every=10),  # 6 photos, 8° apart
    "photos_walk_960": dict(parent="walk_960", every=6),  # 10 photos
}


def ensure_photo_set(name: str, parent: str, every: int) -> Path:
    """Every n-th frame of a rendered clip as a PNG folder with its ground truth renumbered 1, 2, ..."""
    out = CLIPS_DIR / name
    gt_path = out / "ground_truth.json"
    if gt_path.exists() and json.loads(gt_path.read_text()).get("photo_set") == {"parent": parent, "every": every}:
        return out
    import cv2

    from core.footage import iter_frames, open_footage

    source = ensure_clip(parent)
    gt = json.loads((source / "ground_truth.json").read_text())
    images = out / "images"
    images.mkdir(parents=True, exist_ok=True)
    kept = list(range(1, gt["frame_count"] + 1, every))
    photo_of = {frame: i + 1 for i, frame in enumerate(kept)}
    for number, img in iter_frames(open_footage(source / "clip.mp4"), iter(kept)):
        cv2.imwrite(str(images / f"photo_{photo_of[number]:04d}.png"), img)
    by_frame = {f["frame"]: f for f in gt["frames"]}
    gt["frames"] = [{**by_frame[f], "frame": i + 1} for i, f in enumerate(kept)]
    gt["frame_count"] = len(kept)
    gt["photo_set"] = {"parent": parent, "every": every}
    write_json(gt_path, gt)
    return out


def table_anchor_points(gt: dict) -> np.ndarray:
    """A 4×3 grid of virtual points pinned to the table top (inset 10 cm from its edges)."""
    sx, sy = np.array(gt["table"]["size_xy"]) / 2 - 0.1
    z = gt["table"]["top_z"]
    return np.array([[x, y, z] for x in np.linspace(-sx, sx, 4) for y in np.linspace(-sy, sy, 3)])


def score(run, gt: dict, tripod: bool) -> dict:
    row = {"system": run.system, "wall_s": round(run.wall_s, 1), "peak_mb": round(run.peak_mb),
           "fps": round(gt["frame_count"] / run.wall_s, 2) if run.wall_s > 0 else None, "error": run.error}
    rec = run.reconstruction
    if rec is None:
        return row
    true = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))
    true_frames = np.array([f["frame"] for f in gt["frames"]])
    metrics = evaluate(rec.frames, rec.world_from_cv_cam, rec.intrinsics, true_frames, true,
                       Intrinsics.from_dict(gt["intrinsics"]), table_anchor_points(gt), tripod)
    errs = rec.frame_error_px[np.isfinite(rec.frame_error_px)]
    row.update(metrics, reprojection_px=float(errs.mean()) if len(errs) else None, mode=rec.mode,
               focal_px=rec.intrinsics.fx, true_focal_px=gt["intrinsics"]["fx"])
    if rec.mode == "full" and len(rec.observations):  # a tripod solve's tracks have no depth to triangulate
        row["truth_reprojection_px"] = track_reprojection_px(rec, gt)[1]
    return row


def _fmt(v, digits=2):
    if v is None:
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def write_report(rows: list[dict]) -> None:
    lines = ["# Camera tracking benchmark", "",
             f"Generated by `bench/tracking.py` (last run {time.strftime('%Y-%m-%d %H:%M')}; rows of earlier runs "
             "are kept until re-run); 2 CPU cores shared with other jobs: ours and Blender run three times per clip, "
             "interleaved, and the fastest run's wall time counts (single runs of one clip varied by up to 30 % with "
             "the neighbours' load; the solves do not change), COLMAP runs once (minutes per clip), so its wall time "
             "is pessimistic. "
             "Peak MB is the largest over the runs. Every system starts from the 26 mm phone-default "
             "focal length. ATE: camera-centre RMSE after Sim(3) alignment, % of the true path length. Drift/jitter: "
             "pixel sliding of virtual points pinned to the table top where each solve reconstructs it (the points' "
             "true image tracks triangulated with the solve's own cameras, so no world alignment enters; RMS about the "
             "mean / frame to frame). "
             "Tripod clips report rotation error relative to frame 1 instead of ATE. Blender gets its tripod solver on "
             "tripod clips, as a user would pick it; ours and COLMAP decide alone. Reprojection error is as each "
             "system reports it; *true cams*: the mean reprojection error of the same system's tracks under the TRUE "
             "cameras, each track triangulated by them (`bench.metrics.track_reprojection_px`): where it is no lower "
             "than the solve's own, the tracks do not prefer the true poses to the solve, and errors against the truth "
             "(ATE, drift, jitter) are beyond what the footage measures (motion blur moves a feature to where it was "
             "over the exposure, not at the frame's instant).", ""]
    header = ("| system | registered % | ATE % path | reproj px | reproj px true cams | focal err % | wall s | fps "
              "| peak MB | drift px | jitter px | tripod rot med/max ° | note |")
    for clip in dict.fromkeys(r["clip"] for r in rows):
        rs = [r for r in rows if r["clip"] == clip]
        lines += [f"## {clip} — {rs[0]['description']}", "", header, "|" + "---|" * 13]
        for r in rs:
            rot = (f"{_fmt(r.get('rotation_median_deg'))} / {_fmt(r.get('rotation_max_deg'))}"
                   if r.get("rotation_median_deg") is not None else "–")
            note = (r.get("error") or "")[:120].replace("|", "/") or (f"mode {r['mode']}" if r.get("mode") else "")
            lines.append(f"| {r['system']} | {_fmt(r.get('frames_registered_pct'), 1)} | {_fmt(r.get('ate_pct'), 3)} | "
                         f"{_fmt(r.get('reprojection_px'))} | {_fmt(r.get('truth_reprojection_px'))} | "
                         f"{_fmt(r.get('focal_error_pct'), 1)} | "
                         f"{_fmt(r.get('wall_s'), 1)} | {_fmt(r.get('fps'))} | {_fmt(r.get('peak_mb'))} | "
                         f"{_fmt(r.get('drift_px'))} | {_fmt(r.get('jitter_px'))} | {rot} | {note} |")
        lines.append("")
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_text(RESULTS / "tracking.md", "\n".join(lines))
    write_json(RESULTS / "tracking.json", {"schema_version": 1, "rows": rows})


def _fastest(runs: list):
    """The run with the shortest wall time among those that solved (all runs of a system give the same solve:
    the repeats measure the machine), with the largest peak memory of them; the first run if none solved."""
    solved = [r for r in runs if r.reconstruction is not None] or runs[:1]
    best = min(solved, key=lambda r: r.wall_s)
    return dataclasses.replace(best, peak_mb=max(r.peak_mb for r in solved))


def _previous_rows() -> list[dict]:
    """Rows of earlier runs (any clip, any system), so clips and systems can be run one at a time."""
    path = RESULTS / "tracking.json"
    if not path.exists():
        return []
    known = {**FULL_CLIPS, **QUICK_CLIPS, **PHOTO_SETS}
    return [r for r in json.loads(path.read_text()).get("rows", []) if r["clip"] in known]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two small clips (smoke run)")
    ap.add_argument("--photos", action="store_true", help="only the photo sets")
    ap.add_argument("--systems", default=",".join(SYSTEMS))
    ap.add_argument("--clips", default="", help="comma-separated subset of clip names")
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs of ours and Blender per clip, interleaved; the fastest counts (COLMAP runs once)")
    args = ap.parse_args(argv)
    clips = QUICK_CLIPS if args.quick else PHOTO_SETS if args.photos else {**FULL_CLIPS, **PHOTO_SETS}
    if args.clips:
        wanted = args.clips.split(",")
        clips = {k: v for k, v in {**FULL_CLIPS, **QUICK_CLIPS, **PHOTO_SETS}.items() if k in wanted}
    systems = [s for s in args.systems.split(",") if s]
    rows = _previous_rows()
    order = list({**QUICK_CLIPS, **FULL_CLIPS, **PHOTO_SETS})
    for name, recipe in clips.items():
        if name in PHOTO_SETS:
            clip_dir = ensure_photo_set(name, **recipe)
            footage = clip_dir / "images"
            parent = FULL_CLIPS[recipe["parent"]]
            gt = json.loads((clip_dir / "ground_truth.json").read_text())
            desc = (f"photo set: every {recipe['every']}th frame of {recipe['parent']}, {gt['frame_count']} PNG images, "
                    f"true focal {parent['focal_mm']} mm")
            recipe = parent
        else:
            clip_dir = ensure_clip(name)
            footage = clip_dir / "clip.mp4"
            gt = json.loads((clip_dir / "ground_truth.json").read_text())
            desc = (f"{recipe['motion']}, {recipe['width']}×{recipe['height']}, {recipe['frames']} frames, "
                    f"true focal {recipe['focal_mm']} mm" + (", motion blur" if recipe.get("motion_blur") else "")
                    + (f", noise σ {recipe['noise']}" if recipe.get("noise") else ""))
        tripod = recipe["motion"] in TRIPOD_MOTIONS
        runs: dict[str, list] = {s: [] for s in systems}
        for repeat in range(args.repeats):  # interleaved, so a busy spell on the shared machine hits every system
            for system in systems:
                if repeat and system == "colmap":
                    continue  # minutes per clip: one run (its wall-time target is 10x, not 2x)
                print(f"[tracking] {name}: {system} (run {repeat + 1}) ...", flush=True)
                runs[system].append(run_system(system, footage, PHONE_FOCAL_MM, tripod=tripod))
        for system in systems:
            run = _fastest(runs[system])
            row = {"clip": name, "description": desc, **score(run, gt, tripod),
                   "wall_runs_s": [round(r.wall_s, 2) for r in runs[system]]}
            print(f"[tracking]   {json.dumps({k: row.get(k) for k in ('frames_registered_pct', 'ate_pct', 'rotation_median_deg', 'focal_error_pct', 'drift_px', 'wall_s', 'error')})}",
                  flush=True)
            rows = [r for r in rows if (r["clip"], r["system"]) != (name, system)] + [row]
            rows.sort(key=lambda r: (order.index(r["clip"]), SYSTEMS.index(r["system"])))
            write_report(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
