"""Benchmark of gallery fitting on simulated SfM-like scenes → bench/results/gallery.md.

Scenes: 3–6 YCB objects from a 10-entry gallery (all ten scans) plus procedural distractors that are not in the
gallery, resting on a floor plane in random stable poses and yaws. Each object contributes points on the part of
its surface the cameras of an orbit can see (ray-cast against its closed occluder), with Gaussian noise, plus
noise points scattered in its bounding box; the floor contributes plane points (its inliers).
Second table: the product end to end on the generated clips under bench/work/clips that hold YCB objects
(`tracked_clip`): the tracker's cloud, planes, orientation, densification and the fit, as `process --gallery`
runs them with the same ten-entry gallery, scored after a Sim(3) of the cameras onto the true ones.
Run: `python bench/gallery.py [--scenes N] [--quick] [--cases 0123] [--no-clips]` (the gallery is built once,
see CACHE).

YCB scans: Calli et al., "The YCB Object and Model Set", CC BY 4.0.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.clips import ensure_clip  # noqa: E402
from core.fitting import FitOptions, fit_gallery, scene_scale_m_per_unit  # noqa: E402
from core.gallery import Gallery  # noqa: E402
from core.gallery_mesh import SolidGrid, make_occluder  # noqa: E402
from core.gallery_symmetry import combine_symmetry, rotation_error_deg  # noqa: E402
from core.planes import Plane  # noqa: E402

YCB = Path(os.environ.get("AR_SHARED", REPO.parent / "shared")) / "data" / "ycb"
#: Symmetries a gallery author would declare for the ten scans (cans are turned shapes).
#: The benchmark gallery is built once, outside the checkout (AR_BENCH_CACHE overrides the folder).
CACHE = Path(os.environ.get("AR_BENCH_CACHE", tempfile.gettempdir())) / "ar-scene-bench-ycb-gallery"
YCB_SYMMETRY = {"YcbMasterChefCan": "rotational:Z", "YcbTomatoSoupCan": "rotational:Z"}


def build_ycb_gallery(folder: Path, names: list[str] | None = None) -> Gallery:
    """The YCB gallery in `folder`, built once (entries already present are kept)."""
    gallery = Gallery.open_or_create(folder)
    have = {e.id for e in gallery.entries}
    for obj in sorted(p.parent for p in YCB.glob("*/model.obj")):
        if names is not None and obj.name not in names:
            continue
        if obj.name.lower() not in have:
            gallery.add(obj / "model.obj", name=obj.name, symmetry=YCB_SYMMETRY.get(obj.name, "none"))
    return gallery


@dataclass
class TruthObject:
    gallery_id: str | None  # None for a distractor
    world_from_object: np.ndarray  # (with the scene scale)
    mesh_points: np.ndarray  # surface samples in the object frame (metres)
    center: np.ndarray
    symmetry: str  # declared ∪ detected: rotation error is measured up to it
    surface_points: int
    label: str = ""  # simulated points on its visible surface


@dataclass
class Scene:
    points: np.ndarray
    planes: list
    truth: list[TruthObject]
    units_per_m: float


def make_distractor(rng: np.random.Generator) -> trimesh.Trimesh:
    """A procedural shape of hand-held size that is not in the gallery."""
    kind = rng.choice(["box", "cylinder", "sphere", "capsule", "cone"])
    if kind == "box":
        mesh = trimesh.creation.box(rng.uniform(0.04, 0.2, 3))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(rng.uniform(0.02, 0.07), rng.uniform(0.04, 0.22), sections=48)
    elif kind == "sphere":
        mesh = trimesh.creation.icosphere(3, rng.uniform(0.03, 0.08))
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(rng.uniform(0.04, 0.15), rng.uniform(0.02, 0.05))
    else:
        mesh = trimesh.creation.cone(rng.uniform(0.03, 0.08), rng.uniform(0.05, 0.2), sections=48)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])
    mesh.metadata["distractor"] = f"{kind} {' × '.join(f'{e * 100:.1f}' for e in mesh.extents)} cm"
    return mesh


def _visible(solid: SolidGrid, pts_obj: np.ndarray, cams_obj: np.ndarray) -> np.ndarray:
    """Points some camera sees: no solid voxel between the camera and the point (mesh frame)."""
    seen = np.zeros(len(pts_obj), dtype=bool)
    for cam in cams_obj:
        d = pts_obj - cam
        length = np.linalg.norm(d, axis=1)
        d /= length[:, None]
        t_max = np.maximum(length - 1.5 * solid.pitch, 0.0)
        seen |= ~np.isfinite(solid.first_hit(np.repeat(cam[None], len(d), 0), d, np.zeros(len(d)), t_max))
    return seen


def simulate_scene(gallery: Gallery, rng: np.random.Generator, n_objects: int, n_distractors: int = 1,
                   points_per_object: tuple[int, int] = (150, 400), noise_sigma_m: float = 0.0025,
                   noise_fraction: tuple[float, float] = (0.3, 0.6), units_per_m: float = 1.0,
                   entry_ids: list[str] | None = None, plane_points: int = 1500) -> Scene:
    """A floor with objects in random stable poses; points in scene units (metres × units_per_m)."""
    ids = list(entry_ids or [e.id for e in gallery.entries])
    chosen = list(rng.choice(ids, size=min(n_objects, len(ids)), replace=False))
    items: list[tuple[str | None, SolidGrid, np.ndarray, np.ndarray, np.ndarray, str]] = []
    for entry_id in chosen:
        model = gallery.load_model(entry_id)
        k = rng.choice(len(model.stable_probs), p=model.stable_probs / model.stable_probs.sum())
        items.append((entry_id, model.solid, model.points, model.stable_transforms[k], model.center,
                      combine_symmetry(model.entry.symmetry, model.entry.detected_symmetry)))
    for _ in range(n_distractors):
        mesh = make_distractor(rng)
        pts, _ = trimesh.sample.sample_surface(mesh, 20000, seed=int(rng.integers(1 << 30)))
        items.append((None, make_occluder(mesh)[1], pts, np.eye(4), (mesh.bounds[0] + mesh.bounds[1]) / 2.0,
                      mesh.metadata["distractor"]))

    placed: list[tuple[np.ndarray, float]] = []
    truth, clouds = [], []
    cam_angles = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
    for entry_id, solid, mesh_pts, rest, center, symmetry_or_label in items:
        symmetry = symmetry_or_label if entry_id else "none"
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        rz = np.eye(4)
        rz[:3, :3] = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])[:3, :3]
        obj = rz @ rest
        radius = 0.5 * float(np.linalg.norm(np.ptp(trimesh.transform_points(mesh_pts, obj), axis=0)[:2]))
        for _ in range(500):
            xy = rng.uniform(-0.45, 0.45, 2)
            if all(np.linalg.norm(xy - c) > radius + r + 0.05 for c, r in placed):
                break
        placed.append((xy, radius))
        world_from_object = np.eye(4)
        world_from_object[:2, 3] = xy
        world_from_object = world_from_object @ obj
        cand = mesh_pts[rng.choice(len(mesh_pts), 2000, replace=False)]
        cand_world = trimesh.transform_points(cand, world_from_object)
        centre_w = trimesh.transform_points(center[None], world_from_object)[0]
        elev = rng.uniform(0.4, 0.9)
        cams = centre_w + 0.6 * np.stack([np.cos(cam_angles) * np.cos(elev), np.sin(cam_angles) * np.cos(elev),
                                          np.full(8, np.sin(elev))], axis=1)
        cams_obj = trimesh.transform_points(cams, np.linalg.inv(world_from_object))
        vis = cand_world[_visible(solid, cand, cams_obj) & (cand_world[:, 2] > 0.004)]
        n_surface = min(len(vis), int(rng.integers(*points_per_object)))
        surf = vis[rng.choice(len(vis), n_surface, replace=False)] + rng.normal(0.0, noise_sigma_m, (n_surface, 3))
        frac = rng.uniform(*noise_fraction)
        n_noise = int(round(n_surface * frac / (1.0 - frac)))
        lo, hi = cand_world.min(axis=0) - 0.01, cand_world.max(axis=0) + 0.01
        lo[2] = 0.0
        noise = rng.uniform(lo, hi, (n_noise, 3))
        clouds.append(np.concatenate([surf, noise]))
        truth.append(TruthObject(entry_id, world_from_object, mesh_pts, center, symmetry, n_surface,
                                 "" if entry_id else symmetry_or_label))
    floor = np.column_stack([rng.uniform(-0.7, 0.7, (plane_points, 2)), rng.normal(0.0, noise_sigma_m * 0.5, plane_points)])
    points = np.concatenate([floor] + clouds) * units_per_m
    scale = np.diag([units_per_m] * 3 + [1.0])
    for t in truth:
        t.world_from_object = scale @ t.world_from_object
    polygon = np.array([[-0.7, -0.7, 0], [0.7, -0.7, 0], [0.7, 0.7, 0], [-0.7, 0.7, 0]]) * units_per_m
    planes = [Plane(normal=np.array([0.0, 0.0, 1.0]), offset=0.0, inlier_indices=np.arange(plane_points),
                    polygon=polygon, area_m2=1.96, label="floor")]
    return Scene(points, planes, truth, units_per_m)


def pose_errors(truth: TruthObject, world_from_object: np.ndarray, units_per_m: float) -> dict:
    """Rotation error (deg, up to the declared symmetry), centre translation error and ADD-S (metres)."""
    s_true = np.cbrt(np.linalg.det(truth.world_from_object[:3, :3]))
    s_est = np.cbrt(np.linalg.det(world_from_object[:3, :3]))
    r_true = truth.world_from_object[:3, :3] / s_true
    r_est = world_from_object[:3, :3] / s_est
    c_true = trimesh.transform_points(truth.center[None], truth.world_from_object)[0]
    c_est = trimesh.transform_points(truth.center[None], world_from_object)[0]
    sub = truth.mesh_points[:: max(1, len(truth.mesh_points) // 2000)]
    a = trimesh.transform_points(sub, truth.world_from_object) / units_per_m
    b = trimesh.transform_points(sub, world_from_object) / units_per_m
    from scipy.spatial import cKDTree

    adds = float(np.mean(cKDTree(b).query(a)[0]))
    return {"rot_deg": rotation_error_deg(r_est, r_true, truth.symmetry),
            "trans_m": float(np.linalg.norm(c_true - c_est)) / units_per_m, "adds_m": adds,
            "scale_err": abs(s_est / s_true - 1.0)}


def evaluate(scene: Scene, fits: list) -> list[dict]:
    """Match each true object to the fit whose centre is nearest (within 5 cm) and measure it."""
    rows = []
    used = set()
    for t in scene.truth:
        c_true = trimesh.transform_points(t.center[None], t.world_from_object)[0] / scene.units_per_m
        best, best_d = None, 0.05
        for i, f in enumerate(fits):
            if i in used:
                continue
            if f.gallery_id is not None:
                c = trimesh.transform_points(t.center[None], f.world_from_object)[0] / scene.units_per_m
            else:
                c = (f.bbox_world[0] + f.bbox_world[1]) / 2.0 / scene.units_per_m
            d = float(np.linalg.norm((c - c_true)[:2]))
            if d < best_d:
                best, best_d = i, d
        row = {"truth": t.gallery_id or t.label, "points": t.surface_points, "fit": None, "errors": None,
               "distractor": t.gallery_id is None}
        if best is not None:
            used.add(best)
            f = fits[best]
            row["fit"] = f.gallery_id
            if f.gallery_id is not None and f.gallery_id == t.gallery_id:
                row["errors"] = pose_errors(t, f.world_from_object, scene.units_per_m)
        rows.append(row)
    return rows


def run(gallery: Gallery, n_scenes: int, scale_known: bool, points_per_object, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    rows, times, n_clusters, scale_errs = [], [], 0, []
    for _ in range(n_scenes):
        units = 1.0 if scale_known else float(rng.uniform(0.3, 5.0))
        scene = simulate_scene(gallery, rng, int(rng.integers(3, 7)), int(rng.integers(1, 3)),
                               points_per_object=points_per_object, units_per_m=units)
        t0 = time.perf_counter()
        fits = fit_gallery(scene.points, scene.planes, gallery, scale_known=scale_known, options=FitOptions())
        times.append(time.perf_counter() - t0)
        n_clusters += len(fits)
        if not scale_known:
            s = scene_scale_m_per_unit(fits)
            if s is not None:
                scale_errs.append(abs(s * units - 1.0))
        rows += evaluate(scene, fits)
    gal = [r for r in rows if not r["distractor"]]
    dis = [r for r in rows if r["distractor"]]
    correct = [r for r in gal if r["fit"] == r["truth"]]
    errs = [r["errors"] for r in correct]
    rot = np.array([e["rot_deg"] for e in errs]) if errs else np.array([np.nan])
    tr = np.array([e["trans_m"] for e in errs]) if errs else np.array([np.nan])
    adds = np.array([e["adds_m"] for e in errs]) if errs else np.array([np.nan])
    within = [e for e in errs if e["rot_deg"] <= 5 and e["trans_m"] <= 0.01 and e["adds_m"] <= 0.01]
    wrong = [r for r in gal if r["fit"] not in (None, r["truth"])]
    return {
        "objects": len(gal), "identified": len(correct), "wrong_entry": len(wrong),
        "missed": len(gal) - len(correct) - len(wrong), "within_all_targets": len(within),
        "rot_median": float(np.median(rot)), "rot_p95": float(np.percentile(rot, 95)),
        "trans_median_mm": 1000 * float(np.median(tr)), "trans_p95_mm": 1000 * float(np.percentile(tr, 95)),
        "adds_median_mm": 1000 * float(np.median(adds)), "adds_p95_mm": 1000 * float(np.percentile(adds, 95)),
        "distractors": len(dis), "false_fits": sum(r["fit"] is not None for r in dis),
        "sec_per_cluster": float(np.sum(times) / max(n_clusters, 1)),
        "scene_scale_err_median": float(np.median(scale_errs)) if scale_errs else None,
        "failures": [(r["truth"], r["fit"], r["points"]) for r in gal if r["fit"] != r["truth"]]
                    + [(r["truth"], r["fit"], r["points"]) for r in dis if r["fit"] is not None],
        "outliers": [(r["truth"], {k: round(v, 4) for k, v in r["errors"].items()}) for r in correct
                     if not (r["errors"]["rot_deg"] <= 5 and r["errors"]["trans_m"] <= 0.01 and r["errors"]["adds_m"] <= 0.01)],
    }


#: Clips whose objects the cameras circle (pans and rotations have no 3D; photo sets and ping-pong copies repeat).
TRACKED_CLIPS = ("demo_480", "orbit_320", "orbit_640d", "orbit_960", "orbit_960d", "orbit_1080", "quick_orbit_640",
                 "walk_320", "walk_960", "shake_960")
#: The tracked clips are fitted again with these RANSAC seeds: how far the table's counts move with the seed alone.
OTHER_SEEDS = (1, 2)
SOLVE_CACHE = REPO / "bench" / "work" / "gallery_solves"


def tracked_clip(gallery: Gallery, clip: Path, seed: int = 0, first_frame: int = 1) -> list[dict]:
    """Every true object of a generated clip against what `run_core` (tracking from `first_frame` on → planes →
    orientation → densification → gallery fit with RANSAC seed `seed`) made of it: the fit whose centre lies
    within 5 cm of it (horizontally), its pose errors in true metres, and how many cloud points lie within 1 cm
    of its true surface; then a row for each fit no true object matched (a phantom: a false fit). The camera
    solve is cached across seeds (it does not depend on them)."""
    import json

    from bench.metrics import align_poses
    from core.camera import opencv_from_blender_cam
    from core.pipeline import ProcessOptions, run_core
    from scipy.spatial import cKDTree

    gt = json.loads((clip / "ground_truth.json").read_text())
    t0 = time.perf_counter()
    frames = None if first_frame == 1 else (first_frame, len(gt["frames"]))
    result = run_core(clip / (gt.get("video") or "clip.mp4"),
                      ProcessOptions(frames=frames, gallery_dir=str(gallery.root), fit_seed=seed,
                                     cache_dir=str(SOLVE_CACHE)))
    seconds = time.perf_counter() - t0
    rec = result.reconstruction
    true_cv = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))
    true_from_scene = align_poses(rec.world_from_cv_cam, true_cv[rec.frames - 1])
    cloud = cKDTree(trimesh.transform_points(rec.points_xyz, true_from_scene))
    fits = [(f, true_from_scene @ f.world_from_object) for f in result.objects if f.gallery_id is not None]
    boxes = [trimesh.transform_points(np.array(f.bbox_world), true_from_scene) for f in result.objects
             if f.gallery_id is None and f.bbox_world is not None]
    rows, used, centres = [], set(), []
    for obj in gt["objects"]:
        mesh = trimesh.load(clip / obj["mesh_world"], process=False)
        samples = trimesh.sample.sample_surface(mesh, 20000, seed=0)[0]
        near = cloud.query_ball_point(samples[::10], 0.01)
        points = len(set(i for hits in near for i in hits))
        centre = (mesh.bounds[0] + mesh.bounds[1]) / 2.0
        centres.append((obj["name"], centre))
        entry = (obj.get("gallery_id") or "").lower() or None
        best, best_d = None, 0.05
        for k, (f, true_from_object) in enumerate(fits):
            if k in used:
                continue
            model = gallery.load_model(f.gallery_id)
            c = trimesh.transform_points(model.center[None], true_from_object)[0]
            d = float(np.linalg.norm((c - centre)[:2]))
            if d < best_d:
                best, best_d = k, d
        row = {"clip": clip.name, "truth": entry or obj["name"], "distractor": entry is None, "points": points,
               "fit": None, "errors": None, "unknown_box": any(np.all(b.min(0) < mesh.bounds[1]) and
                                                                 np.all(b.max(0) > mesh.bounds[0]) for b in boxes)}
        if best is not None:
            used.add(best)
            f, true_from_object = fits[best]
            row["fit"] = f.gallery_id
            if f.gallery_id == entry:
                model = gallery.load_model(entry)
                e = gallery.get(entry)
                world_from_mesh = np.asarray(obj["world_from_object"]) @ np.linalg.inv(np.asarray(e.mesh_from_source))
                truth = TruthObject(entry, world_from_mesh, model.points, model.center,
                                    combine_symmetry(e.symmetry, e.detected_symmetry), points)
                row["errors"] = pose_errors(truth, true_from_object, 1.0)
        rows.append(row)
    for k, (f, true_from_object) in enumerate(fits):
        if k in used:
            continue
        c = trimesh.transform_points(gallery.load_model(f.gallery_id).center[None], true_from_object)[0]
        name, d = min(((n, float(np.linalg.norm((c - t)[:2]))) for n, t in centres), key=lambda nd: nd[1])
        rows.append({"clip": clip.name, "truth": f"nothing ({100 * d:.0f} cm from {name})", "distractor": False,
                     "phantom": True, "points": len(f.point_indices), "fit": f.gallery_id, "errors": None,
                     "unknown_box": False})
    for r in rows:
        r["seconds"] = seconds
    return rows


def summarise_tracked(rows: list[dict]) -> dict:
    phantoms = [r for r in rows if r.get("phantom")]
    rows = [r for r in rows if not r.get("phantom")]
    gal = [r for r in rows if not r["distractor"]]
    correct = [r for r in gal if r["fit"] == r["truth"]]
    within = [r for r in correct if r["errors"]["rot_deg"] <= 5 and r["errors"]["trans_m"] <= 0.01
              and r["errors"]["adds_m"] <= 0.01]
    enough = [r for r in gal if r["points"] >= 30]  # the simulated thin case's floor
    return {"objects": len(gal), "identified": len(correct), "within": len(within), "enough": len(enough),
            "enough_identified": sum(r["fit"] == r["truth"] for r in enough),
            "wrong": sum(r["fit"] not in (None, r["truth"]) for r in gal),
            "distractors": sum(r["distractor"] for r in rows),
            "false_fits": sum(r["distractor"] and r["fit"] is not None for r in rows), "phantoms": len(phantoms)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--quick", action="store_true", help="3 scenes per case")
    ap.add_argument("--cases", default="0123", help="which cases to run (digits, see `cases` below)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "gallery.md"))
    ap.add_argument("--no-clips", action="store_true", help="skip the tracked clips (second table)")
    args = ap.parse_args()
    n = 3 if args.quick else args.scenes
    gallery = build_ycb_gallery(CACHE)
    cases = [("known scale", True, (150, 400)), ("unknown scale", False, (150, 400)),
             ("known scale, thin (30–90 pts)", True, (30, 90)), ("unknown scale, thin (30–90 pts)", False, (30, 90))]
    results = []
    for i, (name, known, ppo) in enumerate(cases):
        if str(i) not in args.cases:
            continue
        r = run(gallery, n, known, ppo, seed=100 + i)
        results.append((name, r))
        print(name, {k: v for k, v in r.items() if k not in ("failures", "outliers")}, flush=True)
        print("  failures:", r["failures"], "\n  outliers:", r["outliers"], flush=True)
    tracked, other_seeds = [], {**{seed: [] for seed in OTHER_SEEDS}, "trimmed": []}
    shutil.rmtree(SOLVE_CACHE, ignore_errors=True)  # solves are shared by this run's seeds only, never reused later
    for name in () if args.no_clips or args.quick else TRACKED_CLIPS:
        clip = ensure_clip(name)
        rows = tracked_clip(gallery, clip)
        tracked += rows
        print(name, [(r["truth"], r["fit"], r["points"]) for r in rows], flush=True)
        for seed in OTHER_SEEDS:
            other_seeds[seed] += tracked_clip(gallery, clip, seed)
        other_seeds["trimmed"] += tracked_clip(gallery, clip, first_frame=2)
    write_report(Path(args.out), results, n, tracked, other_seeds)


def write_report(path: Path, results: list, n_scenes: int, tracked: list[dict] = (),
                 other_seeds: dict | None = None) -> None:
    lines = [
        "# Gallery fitting benchmark", "",
        f"`python bench/gallery.py` — {n_scenes} simulated scenes per case, each with 3–6 of the ten YCB objects "
        "(gallery of all ten) and 1–2 procedural distractors (box, cylinder, sphere, capsule, cone; not in the "
        "gallery) resting on a floor in random stable poses. Points: the orbit-visible surface with σ = 2.5 mm noise, "
        "30–60 % noise points in each object's bounding box, 1500 floor points. Unknown scale: the scene is scaled by "
        "a random 0.3–5 units per metre. Machine: 2 cores (shared). YCB scans: Calli et al., CC BY 4.0.", "",
        "Errors are over correctly identified objects; rotation error is up to the declared symmetry (cans: "
        "rotational:Z) and the near-symmetries detected in each mesh; translation is of the bounding-box centre; "
        "ADD-S is the mean closest-point distance.", "",
        "| case | objects | identified | wrong entry | missed | within 5°/1 cm/1 cm | rot median / p95 (°) | "
        "trans median / p95 (mm) | ADD-S median / p95 (mm) | distractors → false fits | s / cluster | scene scale error |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results:
        sc = "—" if r["scene_scale_err_median"] is None else f"{100 * r['scene_scale_err_median']:.2f} %"
        lines.append(
            f"| {name} | {r['objects']} | {r['identified']} ({100 * r['identified'] / max(r['objects'], 1):.0f} %) | "
            f"{r['wrong_entry']} | {r['missed']} | {r['within_all_targets']} | {r['rot_median']:.1f} / {r['rot_p95']:.1f} | "
            f"{r['trans_median_mm']:.1f} / {r['trans_p95_mm']:.1f} | {r['adds_median_mm']:.1f} / {r['adds_p95_mm']:.1f} | "
            f"{r['distractors']} → {r['false_fits']} | {r['sec_per_cluster']:.2f} | {sc} |")
    lines += ["", "Targets: ≥ 95 % identified, rotation ≤ 5°, translation ≤ 1 cm, ADD-S ≤ 1 cm, no false fits on "
              "distractors, ≤ 2 s per cluster.", "",
              "Reading the table: 'identified' counts gallery objects fitted to the right entry; 'within' counts those "
              "also inside all three pose targets. Rotation error is measured up to the declared symmetry and the "
              "near-symmetries the gallery detects in each mesh (`detected_symmetry`: turns about the mesh's axes and "
              "about the axes of its minimum-volume box under which the surface moves less than the noise of a sparse "
              "cloud, e.g. the half turns of the gelatin box and foam brick). The objects over a target are listed "
              "below: on the thin clouds, flipped scissors (their blades' two sides) and a few poses 5–8° off. "
              "'missed' objects are kept as unknown objects "
              "with a bounding box. s / cluster is wall time over all clusters (including unknown ones) on the "
              f"2-core machine (1-minute load average {os.getloadavg()[0]:.1f} when this table was written; "
              "the benchmark itself keeps both cores busy at times).", ""]
    for name, r in results:
        if r["failures"] or r["outliers"]:
            lines.append(f"- {name}: misses/wrong (truth, fit, surface points): {r['failures']}; "
                         f"over a target: {r['outliers']}")
    if tracked:
        lines += render_tracked(list(tracked), other_seeds or {})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def render_tracked(rows: list[dict], other_seeds: dict) -> list[str]:
    t = summarise_tracked(rows)
    lines = ["", "## Tracked clips (the product end to end)", "",
             "`core.pipeline.run_core` on each generated clip with YCB objects, with the same ten-entry gallery: the "
             "tracker's sparse cloud, planes and orientation, points densified over the table tops, then the fit, as "
             "`process --gallery` runs them. Errors are in true metres after the Sim(3) that maps the solved cameras "
             "onto the true ones; a true object is matched to the fit whose centre lies within 5 cm of its own "
             "(horizontally). *Cloud points*: points of the final cloud within 1 cm of the object's true surface "
             "(what the fitter had); for a fit that no true object matches (object 'nothing'), the points it was "
             "fitted to. *Unknown box*: no fit, but an unknown object's box overlaps it (it still gets "
             "an occluder).", "",
             "| clip | object | cloud points | fit | rot (°) | trans (mm) | ADD-S (mm) | unknown box | clip s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = r["errors"]
        errs = (f"{e['rot_deg']:.1f} | {1000 * e['trans_m']:.1f} | {1000 * e['adds_m']:.1f}" if e else "– | – | –")
        fit = r["fit"] or "–"
        if r["distractor"]:
            fit += " (distractor: false fit)" if r["fit"] else " (distractor)"
        elif r.get("phantom"):
            fit += " (false fit)"
        lines.append(f"| {r['clip']} | {r['truth']} | {r['points']} | {fit} | {errs} | "
                     f"{'yes' if r['unknown_box'] else 'no'} | {r['seconds']:.1f} |")
    lines += ["", f"Identified {t['identified']} of {t['objects']} gallery objects ({t['within']} within 5° / 1 cm / "
              f"1 cm); of the {t['enough']} with at least 30 cloud points (the simulated thin case's floor), "
              f"{t['enough_identified']}. {t['wrong']} fitted to a wrong entry; {t['false_fits']} false fits on "
              f"{t['distractors']} distractors, and {t['phantoms']} fits where no object stands (rows 'nothing'). "
              "Targets as above (≥ 95 % identified of those with enough points, no false fits)."]

    def counts(s: dict) -> str:
        return (f"{s['enough_identified']} of {s['enough']} identified, {s['wrong']} wrong, "
                f"{s['false_fits'] + s['phantoms']} false")

    if other_seeds:
        seeds = {k: v for k, v in other_seeds.items() if k != "trimmed"}
        per_seed = [(0, t)] + [(seed, summarise_tracked(r)) for seed, r in sorted(seeds.items())]
        lines += ["", "The same clips fitted with other RANSAC seeds (same cameras and points): "
                  + "; ".join(f"seed {seed}: {counts(s)}" for seed, s in per_seed)
                  + ". A difference within that spread is the fit's randomness, not a change."]
        if other_seeds.get("trimmed"):
            lines += ["", "The same clips tracked from their second frame (one frame less: a perturbation of the "
                      f"camera solve and cloud at the noise level of a small code change), seed 0: "
                      f"{counts(summarise_tracked(other_seeds['trimmed']))}. Its difference from seed 0 above is "
                      "what a perturbation of the solve alone does to these decisions."]
    return lines


if __name__ == "__main__":
    main()
