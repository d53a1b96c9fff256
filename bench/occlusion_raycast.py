"""Occlusion probes by ray casting instead of Cycles → bench/results/occlusion_raycast.md (a development loop).

The same probes as bench/occlusion.py (8 cm spheres behind, beside and in front of each real object as seen
from the middle frame, mapped into the estimated world by the Sim(3) of the camera centres), but each probe
pixel is visible when the ray from the camera through it meets no holdout before the sphere: Blender's BVH
(mathutils) over the estimated occluders along the estimated camera, over the true meshes along the true one.
No render, so it runs on seven generated clips in two minutes, where the Cycles benchmark takes 11 minutes
for three. It measures the occluder geometry and the cameras, not the render path (holdout
shading, film alpha, compositing), which only the Cycles benchmark does; on the 28 probes both score, the
per-probe mean IoUs agree within 0.025 (median 0.005).

Run: `python bench/occlusion_raycast.py [--clip NAME ...]` (clips from bench/clips.py, rendered on demand).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench.clips import ensure_clip  # noqa: E402
from bench.occlusion import (GALLERY, PROBE_RADIUS_M, RESULTS, TARGETS, WORK, align_worlds,  # noqa: E402
                             classify_objects, fmt, load_truth, map_probes, place_probes, probe_row, probe_scores,
                             probe_silhouettes, truth_holdouts)
from bench.occlusion_metric import Solid, pixel_rays  # noqa: E402
from core.camera import invert_rigid, opencv_from_blender_cam  # noqa: E402

CLIPS = ["demo_480", "orbit_320", "orbit_960d", "orbit_960", "walk_960", "orbit_640d", "orbit_1080"]


def bvh(meshes):
    """One mathutils BVH over several (vertices, faces) meshes."""
    from mathutils.bvhtree import BVHTree

    vertices, faces, offset = [], [], 0
    for v, f in meshes:
        vertices.append(np.asarray(v, float))
        faces.append(np.asarray(f, int) + offset)
        offset += len(v)
    return BVHTree.FromPolygons([tuple(p) for p in np.concatenate(vertices)],
                                [tuple(t) for t in np.concatenate(faces)])


def visible_mask(tree, cam_from_world: np.ndarray, centre, radius: float, rays: np.ndarray,
                 silhouette: np.ndarray) -> np.ndarray:
    """The pixels of the sphere's `silhouette` whose ray reaches the sphere before any surface of `tree`."""
    from mathutils import Vector

    out = np.zeros_like(silhouette)
    world_from_cam = invert_rigid(cam_from_world)
    origin = Vector(world_from_cam[:3, 3])
    c = cam_from_world[:3, :3] @ np.asarray(centre, float) + cam_from_world[:3, 3]
    for y, x in zip(*np.nonzero(silhouette)):
        d = rays[y, x]
        b = d @ c
        entry = b - np.sqrt(max(b * b - (c @ c - radius * radius), 0.0))
        out[y, x] = tree.ray_cast(origin, Vector(world_from_cam[:3, :3] @ d), entry)[0] is None
    return out


def evaluate_clip(folder: Path, frame_step: int) -> dict:
    from core.pipeline import ProcessOptions, run_core

    truth = load_truth(folder)
    t0 = time.perf_counter()
    result = run_core(folder / "clip.mp4", ProcessOptions(gallery_dir=str(GALLERY), cache_dir=str(WORK / "cache")))
    process_s = time.perf_counter() - t0
    rec = result.reconstruction
    frames_all = [int(f) for f in rec.frames if int(f) in truth.world_from_blender_cam]
    gt_from_est = align_worlds(rec, frames_all, truth)
    kinds = classify_objects(truth, result, gt_from_est)
    solids = [Solid(o.vertices, o.faces) for o in truth.objects + [truth.table]]
    probes, skipped = place_probes(truth, frames_all[len(frames_all) // 2], solids)
    map_probes(probes, kinds, invert_rigid(gt_from_est), float(np.cbrt(np.linalg.det(gt_from_est[:3, :3]))))
    est_tree = bvh([(o.vertices, o.faces) for o in result.occluders if len(o.faces)])
    gt_tree = bvh([(v, f) for _, v, f in truth_holdouts(truth)])
    frames = frames_all[::frame_step]
    rays_est, rays_gt = pixel_rays(rec.intrinsics), pixel_rays(truth.intrinsics)
    est_cams = {int(f): invert_rigid(p) for f, p in zip(rec.frames, rec.world_from_cv_cam)}
    gt_cams = {f: invert_rigid(opencv_from_blender_cam(truth.world_from_blender_cam[f])) for f in frames}
    silhouettes = probe_silhouettes(probes, frames, est_cams, gt_cams, rec.intrinsics, truth.intrinsics)
    rows = []
    for p in probes:
        sil = silhouettes[p.name]
        est = {f: visible_mask(est_tree, est_cams[f], p.centre_est, p.radius_est, rays_est, sil["est"][f])
               for f in frames}
        gt = {f: visible_mask(gt_tree, gt_cams[f], p.centre_gt, PROBE_RADIUS_M, rays_gt, sil["gt"][f])
              for f in frames}
        rows.append(probe_row(p, p.kind, probe_scores(p, est, gt, silhouettes)))
    return {"clip": folder.name, "resolution": [truth.intrinsics.width, truth.intrinsics.height],
            "frames_scored": len(frames), "process_s": process_s, "objects": kinds, "skipped_probes": skipped,
            "probes": rows}


def summarise(clips: list[dict]) -> dict:
    by_kind: dict[str, list[float]] = {}
    leaks: dict[str, int] = {}
    for clip in clips:
        for p in clip["probes"]:
            by_kind.setdefault(p["kind"], []).extend(p["iou"].values())
            leaks[p["kind"]] = leaks.get(p["kind"], 0) + len(p["leak_frames"])
    return {k: {"frames": len(v), "min_iou": min(v), "mean_iou": float(np.mean(v)), "leak_frames": leaks[k]}
            for k, v in by_kind.items() if v}


def write_markdown(clips: list[dict], summary: dict, path: Path, frame_step: int) -> None:
    lines = ["# Occlusion probes by ray casting (development benchmark)", "",
             "`python bench/occlusion_raycast.py` — the probes of bench/occlusion.py (8 cm spheres behind, beside and in "
             "front of each real object as seen from the middle frame) on seven generated clips with meshes, the "
             "product's scene from `run_core` with the sample gallery; a probe pixel is visible when its ray meets no "
             "holdout before the sphere (estimated occluders along the estimated camera, true meshes along the true "
             "one). It measures occluder geometry and cameras, not the render path, which only the Cycles benchmark "
             "(bench/results/occlusion.md, the one the issue's numbers come from) does; on the 28 probes both score, "
             f"mean IoUs agree within 0.025 (median 0.005). Frames scored: every {frame_step}. 'leaks': frames where the truth "
             "hides the probe but the composite would show ≥ 20 px of it.", "",
             "| object kind | scored frames | min IoU | mean IoU | leak frames | target |", "|---|---|---|---|---|---|"]
    target = {"fitted": f"min ≥ {TARGETS['fitted_min']}, mean ≥ {TARGETS['fitted_mean']}",
              "unknown": f"min ≥ {TARGETS['unknown_min']}", "missed": "— (no occluder: the object was not detected)"}
    for kind in target:
        s = summary.get(kind)
        lines.append(f"| {kind} | {s['frames'] if s else 0} | {fmt(s and s['min_iou'])} | {fmt(s and s['mean_iou'])} "
                     f"| {s['leak_frames'] if s else 0} | {target[kind]} |")
    lines += ["", "| clip | probe | kind | visible fraction (truth) | min IoU | mean IoU | leaks |",
              "|---|---|---|---|---|---|---|"]
    for clip in clips:
        for p in clip["probes"]:
            lines.append(f"| {clip['clip']} | {p['object']} {p['placement']} | {p['kind']} | "
                         f"{p['visible_fraction_gt']:.2f} | {fmt(p['min_iou'])} | {fmt(p['mean_iou'])} | "
                         f"{len(p['leak_frames'])} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", action="append", help="a generated clip name (repeatable); default: all with meshes")
    parser.add_argument("--frame-step", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    import bpy  # noqa: F401  (mathutils comes with it)

    clips = [evaluate_clip(ensure_clip(name), args.frame_step) for name in (args.clip or CLIPS)]
    summary = summarise(clips)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "occlusion_raycast.json").write_text(json.dumps({"summary": summary, "clips": clips}, indent=1))
    write_markdown(clips, summary, args.out / "occlusion_raycast.md", args.frame_step)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
