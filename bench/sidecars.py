"""Phone-sidecar benchmark → bench/results/sidecars.md.

Simulated phone captures (tools/clipgen/sidecars.py: ARKit-like drift and jitter, a generic pose file that
starts 0.1 s late, IMU noise and bias, noisy 256×192 LiDAR depth with confidence) of generated clips that
have exact ground truth. Measured: time offsets recovered (rotation-speed correlation against our tracker),
up direction from IMU gravity (phone world and tracker world), metric scale from the phone poses against
the tracker, and occluders fused from depth (voxel IoU against the ground-truth object meshes, with the
phone's poses and with exact ones). Mesh occupancy is by ray parity (no rtree/embree needed).
Run: `python bench/sidecars.py [--clips orbit_320,walk_320,orbit_960d,demo_640d]` (clips must exist under bench/work/clips with depth).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for _p in (str(REPO), str(REPO / "tools")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from bench.clips import CLIPS_DIR, RECIPES, ensure_clip  # noqa: E402
from bench.gallery import CACHE as YCB_GALLERY, YCB, build_ycb_gallery  # noqa: E402
from core.depth_occluders import VOXEL_M  # noqa: E402  (the product's fusion voxel, used here too)

WORK = REPO / "bench" / "work" / "sidecars"
RESULTS = REPO / "bench" / "results"
#: Margin around the ground-truth object box used as the fusion crop (a detected object's box is about this loose).
CROP_MARGIN_M = 0.01

# ---------------------------------------------------------------------------------------- mesh occupancy


def _parity_along(vertices: np.ndarray, faces: np.ndarray, axis: int, grid: list[np.ndarray]) -> np.ndarray:
    """Inside-parity of every grid point for rays cast along `axis`."""
    a, b = [k for k in range(3) if k != axis]
    tri = vertices[faces]  # (F, 3, 3)
    shape = tuple(len(g) for g in grid)
    out = np.zeros(shape, bool)
    pa, pb = np.meshgrid(grid[a], grid[b], indexing="ij")
    pa, pb = pa.ravel(), pb.ravel()
    x0, y0, z0 = tri[:, 0, a], tri[:, 0, b], tri[:, 0, axis]
    x1, y1, z1 = tri[:, 1, a], tri[:, 1, b], tri[:, 1, axis]
    x2, y2, z2 = tri[:, 2, a], tri[:, 2, b], tri[:, 2, axis]
    det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
    ok = np.abs(det) > 1e-18
    x0, y0, z0, x1, y1, z1, x2, y2, z2, det = (v[ok] for v in (x0, y0, z0, x1, y1, z1, x2, y2, z2, det))
    lo_a, hi_a = np.minimum(np.minimum(x0, x1), x2), np.maximum(np.maximum(x0, x1), x2)
    lo_b, hi_b = np.minimum(np.minimum(y0, y1), y2), np.maximum(np.maximum(y0, y1), y2)
    line = grid[axis]
    for k in range(len(pa)):
        px, py = pa[k], pb[k]
        cand = np.flatnonzero((lo_a <= px) & (px <= hi_a) & (lo_b <= py) & (py <= hi_b))
        if not len(cand):
            continue
        l0 = ((y1[cand] - y2[cand]) * (px - x2[cand]) + (x2[cand] - x1[cand]) * (py - y2[cand])) / det[cand]
        l1 = ((y2[cand] - y0[cand]) * (px - x2[cand]) + (x0[cand] - x2[cand]) * (py - y2[cand])) / det[cand]
        l2 = 1.0 - l0 - l1
        hit = (l0 >= 0) & (l1 >= 0) & (l2 > 0)  # half-open so a shared edge counts once
        zs = np.sort(l0[hit] * z0[cand][hit] + l1[hit] * z1[cand][hit] + l2[hit] * z2[cand][hit])
        inside = (np.searchsorted(zs, line) % 2) == 1
        ia, ib = np.unravel_index(k, (len(grid[a]), len(grid[b])))
        index = [slice(None)] * 3
        index[a], index[b] = ia, ib
        out[tuple(index)] = inside
    return out


def occupancy(vertices, faces, lo, hi, pitch: float) -> np.ndarray:
    """(nx, ny, nz) bool grid of voxel centres lo + pitch·(i + ½) inside the mesh.

    Rays along x, y and z each give an inside parity; the majority decides, so scans with small holes
    (YCB) still voxelise sensibly."""
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    # an irrational nudge keeps rays off the vertices and edges of grid-aligned meshes (voxel-built ones)
    grid = [lo[k] + pitch * (np.arange(int(np.ceil((hi[k] - lo[k]) / pitch))) + 0.5 + 1e-3 * np.sqrt(2.0 + k))
            for k in range(3)]
    votes = sum(_parity_along(v, f, axis, grid).astype(np.int8) for axis in range(3))
    return votes >= 2


def voxel_iou(mesh_a, mesh_b, lo, hi, pitch: float) -> float:
    """Intersection over union of two meshes' (vertices, faces) voxelised over the box lo..hi."""
    a = occupancy(*mesh_a, lo, hi, pitch)
    b = occupancy(*mesh_b, lo, hi, pitch)
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


# ---------------------------------------------------------------------------------------- benchmark


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def _tracker(video: Path, intrinsics):
    """Our tracker's Reconstruction of the capture's video with its camera matrix held, as `process` tracks a
    capture (tracked afresh: it is the code under test), or None with the reason."""
    from core.footage import open_footage
    from core.tracking import TrackOptions, track

    try:
        return track(open_footage(video), TrackOptions(intrinsics=intrinsics)), None
    except Exception as exc:  # the benchmark reports any tracker failure instead of stopping
        return None, f"{type(exc).__name__}: {exc}"


def bench_clip(name: str, seed: int = 0) -> dict:
    from bench.metrics import align_poses, align_rotations, ate, umeyama as bench_umeyama
    from clipgen.sidecars import write_sidecars
    from core.camera import opencv_from_blender_cam
    from core.depth_fusion import depth_frame_poses, fuse_depth
    from core.sidecar_align import align_to_frames, align_track, angular_speed_from_gyro
    from core.sidecar_use import gravity_from_imu, metric_scale_from_phone, refine_with_phone_priors, sidecar_gravity
    from core.sidecars import load_capture, load_imu_csv, load_pose_file
    import trimesh

    clip = CLIPS_DIR / name
    out = WORK / name
    truth = write_sidecars(clip, out, seed)
    gt = json.loads((clip / "ground_truth.json").read_text())
    clip_cv = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))
    frame_times = np.arange(truth["frame_count"]) / truth["fps"]
    cap = load_capture(out / "stray")
    res: dict = {"clip": name, "frames": truth["frame_count"], "noise": truth["noise"]}

    al = align_track(cap.track, frame_times)
    res["stray_alignment"] = al.to_report()
    clip_from_phone_rigid = align_poses(cap.track.world_from_cam, clip_cv, with_scale=False)
    res["phone_ate_m"] = ate(cap.track.world_from_cam, clip_cv)["rmse_m"]
    res["down_phone_err_deg"] = _angle_deg(gravity_from_imu(cap.imu, al), truth["down_phone_world"])

    rec, failure = _tracker(out / "stray" / "rgb.mp4", cap.intrinsics)
    res["tracker"] = failure or f"{len(rec.frames)} frames, mode {rec.mode}"
    if rec is not None:
        clip_from_rec = bench_umeyama(rec.world_from_cv_cam[:, :3, 3], clip_cv[rec.frames - 1, :3, 3])
        true_scale = float(np.cbrt(np.linalg.det(clip_from_rec[:3, :3])))
        scale, residual = metric_scale_from_phone(cap.track, rec, al)
        res["scale_err_pct"] = 100.0 * abs(scale / true_scale - 1.0)
        res["scale_residual_m"] = residual
        refined, _, _ = refine_with_phone_priors(cap.track, rec, al)
        res["image_only_ate_m"] = ate(rec.world_from_cv_cam, clip_cv[rec.frames - 1])["rmse_m"]
        res["refined_ate_m"] = ate(refined.world_from_cv_cam, clip_cv[refined.frames - 1])["rmse_m"]
        true_c = clip_cv[refined.frames - 1, :3, 3]
        rigid = bench_umeyama(refined.world_from_cv_cam[:, :3, 3], true_c, with_scale=False)
        res["refined_metric_rmse_m"] = float(np.sqrt(np.mean(np.sum(
            (refined.world_from_cv_cam[:, :3, 3] @ rigid[:3, :3].T + rigid[:3, 3] - true_c) ** 2, axis=1))))
        rec_from_clip_rot = align_rotations(clip_cv[rec.frames - 1], rec.world_from_cv_cam)
        true_down_rec = rec_from_clip_rot @ np.array([0.0, 0.0, -1.0])
        res["down_tracker_err_deg"] = _angle_deg(gravity_from_imu(cap.imu, al, rec=rec), true_down_rec)
        down, res["gravity_source"] = sidecar_gravity(cap.track, cap.imu, al, refined)  # as process does
        true_down_refined = align_rotations(clip_cv[refined.frames - 1], refined.world_from_cv_cam) @ [0.0, 0.0, -1.0]
        res["down_product_err_deg"] = _angle_deg(down, true_down_refined)
        track = load_pose_file(out / "poses.csv", convention="arkit")
        naive = align_to_frames(track.timestamps_s, frame_times)
        found = align_track(track, frame_times, rec=rec)
        res["pose_offset_err_ms"] = {"start": 1e3 * abs(naive.offset_s - truth["pose_offset_s"]),
                                     "rotation_speed": 1e3 * abs(found.offset_s - truth["pose_offset_s"]),
                                     "correlation": found.correlation}
        imu = load_imu_csv(out / "imu.csv")
        al_imu = align_to_frames(imu.timestamps_s, frame_times, sidecar_angular_speed=angular_speed_from_gyro(imu),
                                 rec=rec)
        res["imu_offset_err_ms"] = 1e3 * abs(al_imu.offset_s - truth["imu_offset_s"])
        res["down_tracker_gravity_column_err_deg"] = _angle_deg(gravity_from_imu(imu, al_imu, rec=rec), true_down_rec)

    # occluders: phone poses mapped rigidly into the clip world (as orientation would), cropped per object
    phone_poses = [None if p is None else clip_from_phone_rigid @ p for p in depth_frame_poses(cap.track, cap.depth)]
    exact_poses = [clip_cv[int(f)] for f in cap.depth.frame_numbers]
    objects = []
    for obj in gt["objects"]:
        mesh = trimesh.load(clip / obj["mesh_world"], process=False)
        support_z = gt["table"]["top_z"] if obj["support"] == "table" else 0.0
        lo, hi = mesh.bounds[0] - CROP_MARGIN_M, mesh.bounds[1] + CROP_MARGIN_M  # the report's object box
        lo[2] = support_z - 0.02
        row = {"name": obj["name"], "support": obj["support"], "size_m": np.round(mesh.extents, 3).tolist()}
        visible = gt["passes"]["masks"] is not None
        if visible:
            from PIL import Image

            ident = gt["passes"]["mask_ids"][obj["name"]]
            row["visible_frames"] = int(sum((np.asarray(Image.open(clip / (gt["passes"]["masks"] % (i + 1)))) == ident).any()
                                            for i in range(truth["frame_count"])))
        if row.get("visible_frames") == 0:
            objects.append(row)
            continue
        for label, poses in (("phone", phone_poses), ("exact", exact_poses)):
            t0 = time.perf_counter()
            v, f = fuse_depth(cap.depth, poses, bounds=(lo, hi), voxel_m=VOXEL_M, trunc_m=3.0 * VOXEL_M,
                              support_plane=([0.0, 0.0, 1.0], -support_z))
            fused = trimesh.Trimesh(v, f, process=False)
            row[f"iou_{label}"] = voxel_iou((v, f), (mesh.vertices, mesh.faces), lo, hi, 0.004) if len(f) else 0.0
            row[f"watertight_{label}"] = bool(fused.is_watertight) if len(f) else False
            row[f"fuse_s_{label}"] = time.perf_counter() - t0
        objects.append(row)
    res["objects"] = objects
    res["product"] = {"sample": _product(out / "stray", gt, clip_cv, clip, REPO / "blend_assets" / "gallery")}
    if YCB.is_dir():
        res["product"]["ycb"] = _product(out / "stray", gt, clip_cv, clip, build_ycb_gallery(YCB_GALLERY).root)
    return res


def _product(capture: Path, gt: dict, clip_cv: np.ndarray, clip: Path, gallery_dir: Path) -> dict:
    """`process CAPTURE --gallery DIR` end to end (the sample gallery, where most objects stay unknown, or the
    ten YCB scans): the final scene's metric scale error (the Sim(3) of its cameras onto the truth) and its source, and for each
    true object the union of the object occluders the product built (after a Sim(3) of the cameras onto
    the truth, `bench.metrics.align_poses`) against the true mesh, by voxel IoU within the object's box grown by 2 cm — one cluster
    may hold two objects standing close, so occluders are not matched one to one."""
    import trimesh

    from bench.metrics import align_poses
    from core.pipeline import ProcessOptions, run_core

    result = run_core(capture, ProcessOptions(gallery_dir=str(gallery_dir)))
    rec = result.reconstruction
    gt_from_est = align_poses(rec.world_from_cv_cam, clip_cv[rec.frames - 1])
    built = [(occ, occ.vertices @ gt_from_est[:3, :3].T + gt_from_est[:3, 3]) for occ in result.occluders
             if occ.kind != "plane"]
    rows = []
    for obj in gt["objects"]:
        mesh = trimesh.load(clip / obj["mesh_world"], process=False)
        lo, hi = mesh.bounds[0] - 0.02, mesh.bounds[1] + 0.02
        pitch = 0.004
        covering = [(occ, v) for occ, v in built if np.all(v.min(axis=0) < hi) and np.all(v.max(axis=0) > lo)]
        truth = occupancy(mesh.vertices, mesh.faces, lo, hi, pitch)
        ours = np.zeros_like(truth)
        for occ, v in covering:
            ours |= occupancy(v, occ.faces, lo, hi, pitch)
        union = (ours | truth).sum()
        rows.append({"name": obj["name"],
                     "kind": ", ".join(sorted({o.kind if o.kind != "unknown" else o.source.get("method", "unknown")
                                               for o, _ in covering})) or "none",
                     "iou": float((ours & truth).sum() / union) if union else None})
    scale = float(np.cbrt(np.linalg.det(gt_from_est[:3, :3])))
    return {"occluders": rows, "scale_err_pct": 100.0 * abs(scale - 1.0),
            "scale_source": result.orientation["scale"]["source"]}


def write_markdown(results: list[dict], path: Path) -> None:
    lines = ["# Phone sidecars: alignment, gravity, scale, depth-fused occluders", "",
             "Generated by `python bench/sidecars.py`. Simulated phone: " + ", ".join(
                 f"{k} {v}" for k, v in results[0]["noise"].items()) + ".", "",
             "Targets: up within 0.3 deg (IMU gravity), metric scale within 1 % (phone poses vs our tracker), "
             "occluder voxel IoU >= 0.85 (4 mm voxels) against the ground-truth meshes, refined-track ATE <= 1/3 of "
             "the raw phone poses' ATE and <= the image-only track's. Our tracker holds the capture's camera matrix, as "
             "`process` does (the simulated capture's camera_matrix.csv is the true one; a phone's factory calibration "
             "is good to a fraction of a percent). ATE: camera-centre RMSE after a Sim(3) "
             "alignment to the truth (shape). Refined: our track bundle-adjusted with the phone's centres as "
             "priors (`core.sidecar_use.refine_with_phone_priors`, as `process` does with a capture); its metric "
             "RMSE is after a rigid alignment only, so it also measures the scale it took from the phone. Up: the "
             "product takes it from the capture's ARKit world (+Y against gravity, as the app's VIO estimates it; "
             "the simulated phone's world is exactly gravity-aligned, so that column measures the mapping into "
             "the tracker's world through drifting, jittered phone rotations); the accelerometer columns are "
             "what a capture without a gravity-aligned world would get, and the generic IMU's gravity column.", "",
             "| clip | tracker | Stray offset (frame numbers) | pose-file offset err ms (start / rot. speed, r) | "
             "IMU offset err ms | up err deg, product (source) | up err deg accelerometer, phone world | "
             "up err deg accelerometer, tracker world | up err deg (gravity column) | "
             "scale err % | scale residual m | raw phone ATE mm | image-only ATE mm | refined ATE mm (÷ phone) | "
             "refined metric RMSE mm |", "|" + "---|" * 15]
    for r in results:
        po = r.get("pose_offset_err_ms")
        lines.append("| " + " | ".join([
            r["clip"], r["tracker"], f"{r['stray_alignment']['offset_s']:.4f} s, max residual "
            f"{r['stray_alignment']['max_residual_ms']:.3f} ms",
            f"{po['start']:.1f} / {po['rotation_speed']:.1f} (r {po['correlation']:.2f})" if po else "-",
            f"{r['imu_offset_err_ms']:.2f}" if "imu_offset_err_ms" in r else "-",
            f"{r['down_product_err_deg']:.3f} ({r['gravity_source']})" if "down_product_err_deg" in r else "-",
            f"{r['down_phone_err_deg']:.3f}",
            f"{r['down_tracker_err_deg']:.3f}" if "down_tracker_err_deg" in r else "-",
            f"{r['down_tracker_gravity_column_err_deg']:.3f}" if "down_tracker_gravity_column_err_deg" in r else "-",
            f"{r['scale_err_pct']:.3f}" if "scale_err_pct" in r else "-",
            f"{r['scale_residual_m']:.4f}" if "scale_residual_m" in r else "-",
            f"{1000 * r['phone_ate_m']:.2f}",
            f"{1000 * r['image_only_ate_m']:.2f}" if "image_only_ate_m" in r else "-",
            f"{1000 * r['refined_ate_m']:.2f} ({r['refined_ate_m'] / r['phone_ate_m']:.2f})" if "refined_ate_m" in r else "-",
            f"{1000 * r['refined_metric_rmse_m']:.2f}" if "refined_metric_rmse_m" in r else "-"]) + " |")
    lines += ["", "## The product: `process CAPTURE --gallery DIR`", "",
              "With the sample gallery (`blend_assets/gallery`: mustard bottle, cracker box, soup can; most objects "
              "stay unknown) and with the ten YCB scans. Each true object's occluder as `process` builds it from "
              "the capture (unknown objects fused from the depth maps with the refined cameras; gallery fits; the "
              "height field where depth gives no closed surface), after a Sim(3) of the cameras onto the truth "
              "(their centres and a point 1.5 m ahead of each); voxel IoU (4 mm) of all object occluders against "
              "the true mesh inside the object's box + 2 cm. 'none': no occluder reaches the object's box (no "
              "cluster was found there). Scale error: of the final scene's metres (the Sim(3)'s scale), and where "
              "the scale came from.", "",
              "| clip | gallery | scale err % (source) |", "|---|---|---|"]
    for r in results:
        for gallery, p in r["product"].items():
            lines.append(f"| {r['clip']} | {gallery} | {p['scale_err_pct']:.2f} ({p['scale_source']}) |")
    galleries = sorted({g for r in results for g in r["product"]}, key=["sample", "ycb"].index)
    lines += ["", "| clip | object | " + " | ".join(f"occluder ({g}) | IoU ({g})" for g in galleries) + " |",
              "|---|---|" + "---|---|" * len(galleries)]
    for r in results:
        for k, o in enumerate(r["product"]["sample"]["occluders"]):
            cells = []
            for g in galleries:
                row = r["product"][g]["occluders"][k] if g in r["product"] else None
                cells += ["-", "-"] if row is None else [
                    row["kind"], "-" if row["iou"] is None else format(row["iou"], ".3f")]
            lines.append(f"| {r['clip']} | {o['name']} | " + " | ".join(cells) + " |")
    lines += ["", f"## Occluders fused from LiDAR depth (the product's {VOXEL_M * 1000:.0f} mm voxels, "
              f"{3 * VOXEL_M * 100:.1f} cm truncation, crop = object box + 1 cm, closed on the support plane)", "",
              "| clip | object | support | size m | frames visible | IoU phone poses | IoU exact poses | "
              "watertight | fuse s |", "|" + "---|" * 9]
    for r in results:
        for o in r["objects"]:
            if "iou_phone" not in o:
                lines.append(f"| {r['clip']} | {o['name']} | {o['support']} | {o['size_m']} | 0 | not in view | - | - | - |")
                continue
            lines.append(f"| {r['clip']} | {o['name']} | {o['support']} | {o['size_m']} | "
                         f"{o.get('visible_frames', '-')} | {o['iou_phone']:.3f} | {o['iou_exact']:.3f} | "
                         f"{o['watertight_phone'] and o['watertight_exact']} | {o['fuse_s_phone']:.2f} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default="orbit_320,walk_320,orbit_960d,demo_640d")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    results = []
    for name in args.clips.split(","):
        if name in RECIPES:
            ensure_clip(name)
        if not (CLIPS_DIR / name / "depth").is_dir():
            print(f"skip {name}: no clip with depth under {CLIPS_DIR}")
            continue
        t0 = time.perf_counter()
        results.append(bench_clip(name, args.seed))
        print(f"{name}: {time.perf_counter() - t0:.1f} s", flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (WORK / "results.json").write_text(json.dumps(results, indent=1, default=float))
    write_markdown(results, RESULTS / "sidecars.md")
    print((RESULTS / "sidecars.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
