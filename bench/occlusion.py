"""Occlusion benchmark on generated clips → bench/results/occlusion.{md,json} and occlusion_side_by_side.png.

For each clip the product runs as an artist would (`jobs.compute` + `jobs.apply_to_scene`: camera, planes,
occluders as holdouts, passive proxies). Virtual probe spheres are placed behind, beside and in front of
each real object as seen from the clip's middle frame (ground-truth world), mapped into the estimated world
by the Sim(3) that aligns the estimated camera centres with the true ones (Umeyama), and rendered with
Cycles through the estimated camera: their alpha is what the product composites. The reference is the
same probe rendered through the TRUE camera with the TRUE meshes (objects, table, floor, walls) as
holdouts in a separate scene at the same resolution and samples. Probes are camera-only (no shadows or
bounces on the catchers), so the alpha is the probe's own visibility; probes whose silhouettes could
touch are rendered in different passes, so they never hide each other.

Physics: cubes dropped onto a free spot of the table and onto each object, each in its own simulation
(`rigid_bodies.simulate` with the product's passive proxies); rest height against the true table top,
penetration into the true meshes over every frame. Preview: `preview.render_preview` on the demo clip
upscaled to 960×540 and looped to 90 frames.

Run: `python bench/occlusion.py [--quick] [--clip DIR ...]` (clips from tools/gen_clip.py with meshes/).
"""
from __future__ import annotations

import argparse
import importlib
import json
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench.clips import ensure_clip  # noqa: E402
from bench.metrics import align_poses  # noqa: E402
from bench.occlusion_metric import Solid, alpha_mask, box_samples, dilate, pixel_rays, score_frames, sphere_mask  # noqa: E402
from core.camera import Intrinsics, invert_rigid, opencv_from_blender_cam  # noqa: E402

WORK = REPO / "bench" / "work" / "occlusion"
RESULTS = REPO / "bench" / "results"
GALLERY = REPO / "blend_assets" / "gallery"
PKG = "bl_ext.user_default.ar_scene_author"

PROBE_RADIUS_M = 0.04  # 8 cm spheres
PROBE_GAP_M = 0.02  # between a probe and the object's extent
CUBE_EDGE_M = 0.06
DROP_HEIGHT_M = 0.15
BATCH_MARGIN_PX = 3
TARGETS = {"fitted_min": 0.9, "fitted_mean": 0.95, "unknown_min": 0.8, "rest_mm": 5.0, "preview_s": 180.0}
PROBE_COLOURS = [(0.9, 0.2, 0.1), (0.1, 0.5, 0.95), (0.2, 0.85, 0.2), (0.95, 0.8, 0.1), (0.8, 0.2, 0.9),
                 (0.1, 0.9, 0.9)]


# ------------------------------------------------------------------ ground truth

@dataclass
class TruthObject:
    name: str
    gallery_id: str | None
    support: str
    vertices: np.ndarray  # world metres
    faces: np.ndarray


@dataclass
class Truth:
    folder: Path
    intrinsics: Intrinsics
    world_from_blender_cam: dict[int, np.ndarray]
    objects: list[TruthObject]
    table: TruthObject
    table_top_z: float
    planes: list[dict]
    frames_pattern: str


def load_truth(folder: Path) -> Truth:
    import trimesh

    gt = json.loads((folder / "ground_truth.json").read_text())
    intr = Intrinsics.from_dict(gt["intrinsics"])
    poses = {f["frame"]: np.array(f["world_from_cam"], float) for f in gt["frames"]}

    def mesh(name, path, gallery_id=None, support=""):
        m = trimesh.load(str(folder / path), force="mesh", process=False)
        return TruthObject(name, gallery_id, support, np.asarray(m.vertices, float), np.asarray(m.faces, int))

    objects = [mesh(o["name"], o["mesh_world"], o["gallery_id"], o["support"]) for o in gt["objects"]]
    return Truth(folder, intr, poses, objects, mesh("table", gt["table"]["mesh_world"]), float(gt["table"]["top_z"]),
                 gt["planes"], gt["frames_dir"])


def align_worlds(rec, frames: list[int], truth: Truth) -> np.ndarray:
    """Sim(3) `gt_from_est` of the frames' cameras (bench.metrics.align_poses: centres and where they look)."""
    est = {int(f): p for f, p in zip(rec.frames, rec.world_from_cv_cam)}
    gt_poses = np.array([opencv_from_blender_cam(truth.world_from_blender_cam[f]) for f in frames])
    return align_poses(np.array([est[f] for f in frames]), gt_poses)


# ------------------------------------------------------------------ probes

@dataclass
class Probe:
    name: str
    object_name: str
    placement: str  # behind | beside | in front
    centre_gt: np.ndarray
    kind: str = ""  # of the real object: fitted | unknown | missed
    centre_est: np.ndarray | None = None
    radius_est: float = 0.0
    scores: dict = field(default_factory=dict)


def place_probes(truth: Truth, mid_frame: int, solids: list[Solid]) -> tuple[list[Probe], list[str]]:
    """Spheres resting just above each object's support, behind / beside / in front of it as seen
    from `mid_frame`; a probe that would touch a real mesh is pushed out, then skipped."""
    cam_centre = truth.world_from_blender_cam[mid_frame][:3, 3]
    grid = box_samples(PROBE_RADIUS_M + 0.003, 9)
    ball = grid[np.linalg.norm(grid, axis=1) <= PROBE_RADIUS_M + 0.003]  # the probe grown by 3 mm
    probes, skipped = [], []
    for obj in truth.objects:
        centre = 0.5 * (obj.vertices.min(axis=0) + obj.vertices.max(axis=0))
        view = centre - cam_centre
        view[2] = 0.0
        view /= np.linalg.norm(view)
        side = np.cross([0.0, 0.0, 1.0], view)
        base_z = (truth.table_top_z if obj.support == "table" else 0.0) + PROBE_RADIUS_M + 0.005
        rel = obj.vertices[:, :2] - centre[:2]
        for placement, axis in (("behind", view), ("beside", side), ("in front", -view)):
            reach = float((rel @ axis[:2]).max())
            for extra in (0.0, 0.03, 0.06):
                c = centre + axis * (reach + PROBE_GAP_M + PROBE_RADIUS_M + extra)
                c[2] = base_z
                if all(s.penetration_m(c + ball) == 0.0 for s in solids):
                    probes.append(Probe(f"Probe {obj.name} {placement}", obj.name, placement, c))
                    break
            else:
                skipped.append(f"{obj.name} {placement}")
    return probes, skipped


def map_probes(probes: list[Probe], kinds: dict[str, str], est_from_gt: np.ndarray, scale: float) -> None:
    """Each probe's object kind, and its centre and radius in the estimated world (`scale`: true metres per
    estimated unit)."""
    for p in probes:
        p.kind = kinds[p.object_name]
        p.centre_est = est_from_gt[:3, :3] @ p.centre_gt + est_from_gt[:3, 3]
        p.radius_est = PROBE_RADIUS_M / scale


def box_cover(vertices: np.ndarray, other: np.ndarray) -> float:
    """Fraction of the bounding box of `vertices` inside the bounding box of `other` (both world points)."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    olo, ohi = other.min(axis=0), other.max(axis=0)
    return float(np.prod(np.clip(np.minimum(hi, ohi) - np.maximum(lo, olo), 0, None)) / np.prod(hi - lo))


def classify_objects(truth: Truth, result, gt_from_est: np.ndarray) -> dict[str, str]:
    """What the product made of each true object, by the estimated occluder whose bounding box covers
    most of the object's: 'fitted' (a gallery occluder), 'unknown' (a point-cluster occluder) or
    'missed' (no object occluder covers a quarter of it)."""
    kinds = {}
    boxes = []
    for occ in result.occluders:
        if occ.kind in ("gallery", "unknown"):
            v = occ.vertices @ gt_from_est[:3, :3].T + gt_from_est[:3, 3]
            boxes.append((occ.kind, v.min(axis=0), v.max(axis=0)))
    for obj in truth.objects:
        best, kind = 0.25, "missed"
        for occ_kind, olo, ohi in boxes:
            cover = box_cover(obj.vertices, np.array([olo, ohi]))
            if cover > best:
                best, kind = cover, "fitted" if occ_kind == "gallery" else "unknown"
        kinds[obj.name] = kind
    return kinds


# ------------------------------------------------------------------ Blender scenes

def modules():
    names = ("jobs", "scene_writer", "compositing", "virtual", "rigid_bodies", "preview")
    return {n: importlib.import_module(f"{PKG}.addon.{n}") for n in names}


def emission_material(bpy, name: str, rgb) -> object:
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    nodes.clear()
    emit = nodes.new("ShaderNodeEmission")
    emit.inputs["Color"].default_value = (*rgb, 1.0)
    out = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def add_sphere(bpy, name: str, centre, radius: float, collection, material) -> object:
    import bmesh

    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=48, v_segments=24, radius=radius)
    bm.to_mesh(mesh)
    bm.free()
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = tuple(map(float, centre))
    camera_only(obj)
    collection.objects.link(obj)
    return obj


def camera_only(obj) -> None:
    """Seen by the camera only: no shadow or bounce light on the shadow catchers, so alpha is the probe's."""
    obj.visible_shadow = obj.visible_diffuse = obj.visible_glossy = False
    obj.visible_transmission = obj.visible_volume_scatter = False


def add_holdout(bpy, mods, name: str, vertices, faces, collection) -> object:
    obj = bpy.data.objects.new(name, mods["scene_writer"].mesh_from_arrays(name, vertices, faces))
    obj.is_holdout = True
    collection.objects.link(obj)
    return obj


def truth_holdouts(truth: Truth) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, vertices, faces) of everything real that hides a probe: the objects, the table, and the floor and
    walls as 5 cm slabs."""
    from core.occluders import plane_occluder

    out = [(f"Truth {obj.name}", obj.vertices, obj.faces) for obj in truth.objects + [truth.table]]
    for i, plane in enumerate(truth.planes):
        if plane["label"] in ("floor", "wall"):
            slab = plane_occluder(np.array(plane["polygon"]), np.array(plane["normal"]), thickness_m=0.05,
                                  name=f"truth {i}")
            out.append((f"Truth plane {i} ({plane['label']})", slab.vertices, slab.faces))
    return out


def truth_scene(bpy, mods, truth: Truth, samples: int):
    """A clean scene of the true camera and the true meshes as holdouts (floor and walls as thin slabs)."""
    scene = bpy.data.scenes.new("AR Bench Truth")
    coll = bpy.data.collections.new("Truth Holdouts")
    scene.collection.children.link(coll)
    for name, vertices, faces in truth_holdouts(truth):
        add_holdout(bpy, mods, name, vertices, faces, coll)
    cam = bpy.data.objects.new("Truth Camera", bpy.data.cameras.new("Truth Camera"))
    scene.collection.objects.link(cam)
    mods["scene_writer"].apply_intrinsics(cam, None, truth.intrinsics)
    cam["bench_poses"] = True  # posed per frame by render_frames: frame_set does not animate a non-active scene
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = truth.intrinsics.width, truth.intrinsics.height
    scene.render.resolution_percentage = 100
    scene.frame_start, scene.frame_end = 1, max(truth.world_from_blender_cam)
    mods["compositing"].setup_render(scene, samples)
    return scene, cam


def set_png_output(scene) -> None:
    scene.render.use_compositing = False
    scene.render.use_sequencer = False
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = "IMAGE"
    settings.file_format = "PNG"
    settings.color_mode = "RGBA"
    settings.color_depth = "8"


def render_frames(bpy, scene, frames: list[int], folder: Path,
                  camera_poses: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
    """RGBA (BGRA order, uint8) of each frame rendered by `scene`'s camera; `camera_poses` (Blender
    `world_from_cam` per frame) poses the camera explicitly, for a scene that is not the active one."""
    from mathutils import Matrix

    folder.mkdir(parents=True, exist_ok=True)
    set_png_output(scene)
    out = {}
    for frame in frames:
        scene.frame_set(frame)
        if camera_poses is not None:
            scene.camera.matrix_world = Matrix([list(map(float, r)) for r in camera_poses[frame]])
        path = folder / f"{frame:04d}.png"
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True, scene=scene.name)
        out[frame] = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return out


# ------------------------------------------------------------------ occlusion

def plan_batches(probes: list[Probe], regions: dict[str, dict[int, np.ndarray]]) -> list[list[int]]:
    """Greedy colouring: probes share a render pass only if their (dilated) silhouettes never overlap,
    in the estimated or the true camera, on any frame."""
    batches: list[list[int]] = []
    for i, p in enumerate(probes):
        for batch in batches:
            if not any(np.any(regions[p.name][f] & regions[probes[j].name][f])
                       for j in batch for f in regions[p.name]):
                batch.append(i)
                break
        else:
            batches.append([i])
    return batches


def probe_silhouettes(probes, frames, est_cams, gt_cams, est_intr, gt_intr) -> dict:
    """name → ('est' | 'gt') → frame → exact unoccluded silhouette (analytic sphere)."""
    rays_est, rays_gt = pixel_rays(est_intr), pixel_rays(gt_intr)
    return {p.name: {"est": {f: sphere_mask(est_intr, est_cams[f], p.centre_est, p.radius_est, rays_est) for f in frames},
                     "gt": {f: sphere_mask(gt_intr, gt_cams[f], p.centre_gt, PROBE_RADIUS_M, rays_gt) for f in frames}}
            for p in probes}


def render_probe_masks(bpy, scene, objs: dict, probes: list[Probe], batches: list[list[int]], frames: list[int],
                       silhouettes: dict, side: str, folder: Path, camera: str | None = None,
                       poses: dict | None = None) -> dict:
    """name → frame → visible mask: each pass shows only its probes, each probe owns its dilated silhouette
    (`camera`: 'est' or 'gt', which silhouettes; default `side`)."""
    camera = camera or side
    masks = {p.name: {} for p in probes}
    for b, batch in enumerate(batches):
        names = {probes[i].name for i in batch}
        for name, obj in objs.items():
            obj.hide_render = name not in names
        t0 = time.perf_counter()
        rgba = render_frames(bpy, scene, frames, folder / f"{side}_{b}", poses)
        print(f"  {side} pass {b + 1}/{len(batches)}: {time.perf_counter() - t0:.1f} s", flush=True)
        for i in batch:
            p = probes[i]
            for f in frames:
                masks[p.name][f] = alpha_mask(rgba[f]) & dilate(silhouettes[p.name][camera][f], BATCH_MARGIN_PX)
    for obj in objs.values():
        obj.hide_render = False
    return masks


def probe_scores(p: Probe, est: dict, gt: dict, silhouettes: dict) -> dict:
    scores = score_frames(est, gt)
    free = silhouettes[p.name]
    scores["unoccluded_mean_iou"] = score_frames(free["est"], free["gt"])["mean_iou"]  # camera + alignment alone
    scores["visible_frames"] = len(scores["iou"])
    in_view = [f for f in gt if free["gt"][f].any()]  # of the frames where the probe is in the picture
    scores["visible_fraction_gt"] = float(np.mean([gt[f].sum() / free["gt"][f].sum() for f in in_view])) if in_view else 0.0
    return scores


def probe_row(p: Probe, kind: str, scores: dict) -> dict:
    """A probe's scores as the results JSON holds them."""
    return {"name": p.name, "object": p.object_name, "placement": p.placement, "kind": kind,
            **{k: v for k, v in scores.items() if k != "iou"}, "iou": {str(f): v for f, v in scores["iou"].items()}}


def add_oracle_occluders(bpy, mods, scene, result, truth: Truth, est_from_gt: np.ndarray,
                         gt_from_est: np.ndarray) -> tuple[list[str], list]:
    """The gallery's own occluders at the TRUE poses of the true objects that are in the gallery (mapped into
    the estimated world), replacing the estimated object occluders that cover them: fitted-object occlusion
    as if the fit were exact. Returns the objects covered and the Blender objects to remove afterwards."""
    from core.occluders import gallery_occluder

    gallery = result.gallery
    ids = {e.id for e in gallery.entries} if gallery is not None else set()
    covered, added = [], []
    coll = bpy.data.collections.new("Bench Oracle Occluders")
    scene.collection.children.link(coll)
    for obj in truth.objects:
        if not obj.gallery_id or obj.gallery_id.lower() not in ids:
            continue
        entry = gallery.get(obj.gallery_id.lower())
        model = gallery.load_model(entry.id).occluder
        mesh_from_source_m = np.asarray(entry.mesh_from_source, float) @ np.diag([1.0 / entry.metres_per_unit] * 3 + [1])
        world_from_source = next(np.array(o["world_from_object"], float) for o in
                                 json.loads((truth.folder / "ground_truth.json").read_text())["objects"]
                                 if o["name"] == obj.name)
        pose = est_from_gt @ world_from_source @ np.linalg.inv(mesh_from_source_m)
        occ = gallery_occluder(np.asarray(model.vertices), np.asarray(model.faces), pose, name=entry.name)
        added.append(add_holdout(bpy, mods, f"Oracle {entry.name}", occ.vertices, occ.faces, coll))
        covered.append(obj.name)
    hidden = []
    for occ_obj in bpy.data.objects:
        if occ_obj.get("ar_kind") in ("gallery", "unknown") and not occ_obj.hide_render:
            v = np.array([gt_from_est[:3, :3] @ np.array(c) + gt_from_est[:3, 3]
                          for c in (occ_obj.matrix_world @ vert.co for vert in occ_obj.data.vertices)])
            if any(box_cover(o.vertices, v) > 0.25 for o in truth.objects if o.name in covered):
                occ_obj.hide_render = True
                hidden.append(occ_obj)
    return covered, added + [("unhide", o) for o in hidden] + [("collection", coll)]


def remove_oracle(bpy, items) -> None:
    for item in items:
        if isinstance(item, tuple):
            kind, obj = item
            if kind == "unhide":
                obj.hide_render = False
            else:
                bpy.data.collections.remove(obj)
        else:
            bpy.data.objects.remove(item, do_unlink=True)


def side_by_side(bpy, truth: Truth, scene_est, scene_gt, frame: int, folder: Path, out: Path) -> None:
    footage = cv2.imread(str(truth.folder / (truth.frames_pattern % frame)), cv2.IMREAD_COLOR)
    est = render_frames(bpy, scene_est, [frame], folder / "sbs_est")[frame]
    gt = render_frames(bpy, scene_gt, [frame], folder / "sbs_gt", truth.world_from_blender_cam)[frame]

    def over(rgba):
        a = rgba[..., 3:4].astype(np.float32) / 255.0
        return (rgba[..., :3].astype(np.float32) * a + footage.astype(np.float32) * (1 - a)).astype(np.uint8)

    panels = [footage.copy(), over(est), over(gt)]
    for img, label in zip(panels, ("footage", "composite (estimated scene)", "ground truth")):
        cv2.putText(img, f"{label}, frame {frame}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
    cv2.imwrite(str(out), np.hstack(panels))


# ------------------------------------------------------------------ physics

def add_cube(bpy, name: str, centre, edge: float, collection) -> object:
    import bmesh

    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=edge)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    obj.location = tuple(map(float, centre))
    collection.objects.link(obj)
    return obj


def free_table_spot(truth: Truth) -> np.ndarray:
    """The point of the table top (10 cm in from its edges) farthest from every object on it."""
    lo, hi = truth.table.vertices.min(axis=0)[:2] + 0.1, truth.table.vertices.max(axis=0)[:2] - 0.1
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 25), np.linspace(lo[1], hi[1], 25))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    on_table = [o.vertices[:, :2] for o in truth.objects if o.support == "table"]
    if not on_table:
        xy = grid[len(grid) // 2]
    else:
        pts = np.vstack(on_table)
        d = np.min(np.linalg.norm(grid[:, None, :] - pts[None, ::7, :], axis=2), axis=1)
        xy = grid[np.argmax(d)]
    return np.array([xy[0], xy[1], truth.table_top_z])


def evaluate_physics(bpy, mods, scene, applied, truth: Truth, kinds: dict, solids: dict[str, Solid],
                     est_from_gt: np.ndarray, scale_gt_per_est: float) -> list[dict]:
    virtual = mods["virtual"].virtual_collection(scene)
    edge_est = CUBE_EDGE_M / scale_gt_per_est
    drops = [("table (free spot)", None, free_table_spot(truth) + [0, 0, DROP_HEIGHT_M])]
    for obj in truth.objects:
        top = obj.vertices[np.argmax(obj.vertices[:, 2])]
        centre = 0.5 * (obj.vertices.min(axis=0) + obj.vertices.max(axis=0))
        drops.append((f"onto {obj.name} ({kinds[obj.name]})", obj.name,
                      np.array([centre[0], centre[1], top[2] + DROP_HEIGHT_M])))
    gt_from_est = invert_rigid(est_from_gt)
    local = box_samples(edge_est / 2, 5)
    corners = box_samples(edge_est / 2, 2)
    # One drop per simulation: cubes dropped onto neighbouring objects must not knock each other off. The
    # dropped ones wait outside the Virtual collection (kept, with their keys, for the preview).
    waiting = bpy.data.collections.new("Dropped cubes")
    scene.collection.children.link(waiting)
    cubes, paths = [], {}
    for i, (label, _, start_gt) in enumerate(drops):
        start_est = est_from_gt[:3, :3] @ start_gt + est_from_gt[:3, 3]
        cube = add_cube(bpy, f"Drop {i}", start_est, edge_est, virtual)
        engine = mods["rigid_bodies"].simulate(scene, applied.passive_bodies)
        paths[cube.name] = []
        for frame in range(scene.frame_start, scene.frame_end + 1):
            scene.frame_set(frame)
            paths[cube.name].append(gt_from_est @ np.array(cube.matrix_world))
        virtual.objects.unlink(cube)
        waiting.objects.link(cube)
        cubes.append(cube)
    for cube in cubes:
        waiting.objects.unlink(cube)
        virtual.objects.link(cube)
    bpy.data.collections.remove(waiting)
    out = []
    for (label, obj_name, start_gt), cube in zip(drops, cubes):
        poses = paths[cube.name]
        final = poses[-1]
        final_corners = corners @ final[:3, :3].T + final[:3, 3]
        bottom_z = float(final_corners[:, 2].min())
        on_table = bool(np.all(np.abs(final[:2, 3]) < np.abs(truth.table.vertices[:, :2]).max(axis=0)))
        worst, worst_obj = 0.0, None
        seen = set()
        for pose in poses:
            key = tuple(np.round(pose[:3].ravel(), 5))
            if key in seen:
                continue
            seen.add(key)
            pts = local @ pose[:3, :3].T + pose[:3, 3]
            for name, solid in solids.items():
                depth = solid.penetration_m(pts)
                if depth > worst:
                    worst, worst_obj = depth, name
        out.append({"drop": label, "object": obj_name, "kind": kinds.get(obj_name, "table"), "engine": engine,
                    "rest_bottom_z_m": bottom_z, "rest_gap_to_table_mm": 1000.0 * (bottom_z - truth.table_top_z),
                    "rest_on_table_xy": on_table, "max_penetration_mm": 1000.0 * worst,
                    "deepest_into": worst_obj})
    return out


# ------------------------------------------------------------------ preview timing

def cpu_seconds() -> float:
    """CPU time of this process and its threads (Cycles renders in-process): on a shared machine the
    wall time says more about the neighbours than about the render."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def time_preview(bpy, mods, scene, truth: Truth, frames: int, folder: Path) -> dict:
    """render_preview at 960×540 on the clip's frames upscaled (and looped back and forth) to `frames`."""
    from core.footage import open_footage

    seq = folder / "preview_960"
    seq.mkdir(parents=True, exist_ok=True)
    count = len(truth.world_from_blender_cam)
    order = list(range(1, count + 1)) + list(range(count - 1, 1, -1))
    for k in range(90):
        img = cv2.imread(str(truth.folder / (truth.frames_pattern % order[k % len(order)])), cv2.IMREAD_COLOR)
        cv2.imwrite(str(seq / f"frame_{k + 1:04d}.png"), cv2.resize(img, (960, 540), interpolation=cv2.INTER_LINEAR),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
    info = open_footage(seq)
    sw = mods["scene_writer"]
    clip = sw.load_footage(scene, info)
    sw.ensure_camera(scene, clip)
    scene.render.use_compositing = True
    scene.frame_end = frames
    cpu0 = cpu_seconds()
    seconds = mods["preview"].render_preview(scene, clip, folder / "preview_960.mp4", distorted=False)
    cpu_s = cpu_seconds() - cpu0
    return {"frames_rendered": frames, "seconds": seconds, "seconds_per_frame": seconds / frames,
            "extrapolated_90_s": seconds / frames * 90, "cpu_s": cpu_s,
            "idle_2_core_90_s": cpu_s / frames * 90 / 2, "resolution": [960, 540],
            "samples": scene.cycles.samples, "virtual_objects": len(mods["virtual"].virtual_objects(scene))}


# ------------------------------------------------------------------ one clip

def evaluate_clip(bpy, mods, folder: Path, args, side_by_side_path: Path | None, preview_frames: int) -> dict:
    from core.pipeline import ProcessOptions

    truth = load_truth(folder)
    name = folder.name
    work = WORK / name
    print(f"{name}: processing", flush=True)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    t0 = time.perf_counter()
    result = mods["jobs"].compute(str(folder / "clip.mp4"), ProcessOptions(gallery_dir=str(GALLERY),
                                                                            cache_dir=str(WORK / "cache")))
    applied = mods["jobs"].apply_to_scene(scene, result)
    process_s = time.perf_counter() - t0
    rec = result.reconstruction
    frames_all = [int(f) for f in rec.frames if int(f) in truth.world_from_blender_cam]
    est_c = np.array([p[:3, 3] for f, p in zip(rec.frames, rec.world_from_cv_cam) if int(f) in frames_all])
    gt_c = np.array([truth.world_from_blender_cam[f][:3, 3] for f in frames_all])
    gt_from_est = align_worlds(rec, frames_all, truth)
    scale = float(np.cbrt(np.linalg.det(gt_from_est[:3, :3])))
    aligned = est_c @ gt_from_est[:3, :3].T + gt_from_est[:3, 3]
    ate_mm = 1000.0 * float(np.sqrt(((aligned - gt_c) ** 2).sum(axis=1).mean()))
    est_from_gt = invert_rigid(gt_from_est)
    kinds = classify_objects(truth, result, gt_from_est)
    solids = {o.name: Solid(o.vertices, o.faces) for o in truth.objects}
    mid = frames_all[len(frames_all) // 2]
    probes, skipped = place_probes(truth, mid, list(solids.values()) + [Solid(truth.table.vertices, truth.table.faces)])
    map_probes(probes, kinds, est_from_gt, scale)

    scene_gt, _ = truth_scene(bpy, mods, truth, args.samples)
    mods["compositing"].setup_render(scene, args.samples)
    virtual = mods["virtual"].virtual_collection(scene)
    probe_coll_gt = bpy.data.collections.new("Truth Probes")
    scene_gt.collection.children.link(probe_coll_gt)
    objs_est, objs_gt = {}, {}
    for i, p in enumerate(probes):
        mat = emission_material(bpy, f"Probe {i}", PROBE_COLOURS[i % len(PROBE_COLOURS)])
        objs_est[p.name] = add_sphere(bpy, p.name, p.centre_est, p.radius_est, virtual, mat)
        objs_gt[p.name] = add_sphere(bpy, f"Truth {p.name}", p.centre_gt, PROBE_RADIUS_M, probe_coll_gt, mat)
    frames = frames_all[::args.frame_step]
    est_cams = {int(f): invert_rigid(p) for f, p in zip(rec.frames, rec.world_from_cv_cam)}
    gt_cams = {f: invert_rigid(opencv_from_blender_cam(truth.world_from_blender_cam[f])) for f in frames}
    t1 = time.perf_counter()
    silhouettes = probe_silhouettes(probes, frames, est_cams, gt_cams, rec.intrinsics, truth.intrinsics)
    regions = {n: {f: dilate(v["est"][f], BATCH_MARGIN_PX) | dilate(v["gt"][f], BATCH_MARGIN_PX) for f in frames}
               for n, v in silhouettes.items()}
    batches = plan_batches(probes, regions)
    print(f"  {len(probes)} probes in {len(batches)} render passes × {len(frames)} frames", flush=True)
    gt_masks = render_probe_masks(bpy, scene_gt, objs_gt, probes, batches, frames, silhouettes, "gt", work,
                                  poses=truth.world_from_blender_cam)
    est_masks = render_probe_masks(bpy, scene, objs_est, probes, batches, frames, silhouettes, "est", work)
    for p in probes:
        p.scores = probe_scores(p, est_masks[p.name], gt_masks[p.name], silhouettes)
    oracle = {}
    covered, oracle_items = add_oracle_occluders(bpy, mods, scene, result, truth, est_from_gt, gt_from_est)
    oracle_probes = [p for p in probes if p.object_name in covered]
    if oracle_probes:
        print(f"  oracle-pose gallery occluders for {', '.join(covered)}", flush=True)
        sub = {p.name: objs_est[p.name] for p in oracle_probes}
        for probe_name, obj in objs_est.items():
            obj.hide_render = probe_name not in sub
        oracle_batches = plan_batches(oracle_probes, regions)
        masks = render_probe_masks(bpy, scene, sub, oracle_probes, oracle_batches, frames, silhouettes, "oracle", work,
                                   camera="est")
        for p in oracle_probes:
            oracle[p.name] = probe_scores(p, masks[p.name], gt_masks[p.name], silhouettes)
        for obj in objs_est.values():
            obj.hide_render = False
    remove_oracle(bpy, oracle_items)
    render_s = time.perf_counter() - t1
    if side_by_side_path is not None:
        side_by_side(bpy, truth, scene, scene_gt, mid, work, side_by_side_path)
    for obj in objs_est.values():
        bpy.data.objects.remove(obj, do_unlink=True)
    print(f"{name}: physics", flush=True)
    physics = evaluate_physics(bpy, mods, scene, applied, truth, kinds, solids, est_from_gt, scale)
    preview = None
    if preview_frames:
        print(f"{name}: preview timing ({preview_frames} frames at 960×540)", flush=True)
        mods["virtual"].add_demo_samples(scene, *mods["jobs"].demo_sample_points(result))
        preview = time_preview(bpy, mods, scene, truth, preview_frames, work)
    bpy.data.scenes.remove(scene_gt)
    return {
        "clip": name, "frames": len(frames_all), "frames_scored": len(frames), "resolution": [truth.intrinsics.width,
                                                                                              truth.intrinsics.height],
        "process_s": process_s, "render_s": render_s, "ate_mm": ate_mm, "scale_gt_per_est": scale,
        "scale_source": (result.orientation or {}).get("scale", {}).get("source"),
        "stages": {k: {"status": v.status, "reason": v.reason} for k, v in result.stages.items()},
        "objects": kinds, "occluders": [{"name": o.name, "kind": o.kind} for o in result.occluders],
        "planes": [p.label for p in result.planes], "skipped_probes": skipped,
        "probes": [probe_row(p, p.kind, p.scores) for p in probes],
        "oracle_probes": [probe_row(p, "fitted (oracle pose)", oracle[p.name]) for p in probes if p.name in oracle],
        "physics": physics, "preview": preview,
    }


# ------------------------------------------------------------------ report

def summarise(clips: list[dict]) -> dict:
    by_kind: dict[str, list[float]] = {}
    for clip in clips:
        for p in clip["probes"] + clip["oracle_probes"]:
            by_kind.setdefault(p["kind"], []).extend(p["iou"].values())
    return {k: {"frames": len(v), "min_iou": min(v), "mean_iou": float(np.mean(v))} for k, v in by_kind.items() if v}


def fmt(v, digits=3):
    return "—" if v is None else f"{v:.{digits}f}"


def write_markdown(clips: list[dict], summary: dict, path: Path, args) -> None:
    lines = ["# Occlusion benchmark", "",
             f"`python bench/occlusion.py{' --quick' if args.quick else ''}` — the product's scene "
             "(`jobs.compute` + `jobs.apply_to_scene`, sample gallery) on generated clips; 8 cm probe spheres behind, "
             "beside and in front of each real object (as seen from the middle frame), rendered with Cycles "
             f"({args.samples} samples, transparent film, alpha ≥ 0.5) through the estimated camera with the estimated "
             "occluders as holdouts, against the same probes rendered through the true camera with the true meshes as "
             "holdouts. Estimated and true worlds are aligned by Sim(3) on camera centres. IoU is per frame, over frames "
             "where the probe is visible in the truth; 'leaks' are frames where the truth hides the probe but the "
             "composite shows ≥ 20 px of it. 'unoccluded' is the IoU of the probe silhouettes alone (camera and "
             "alignment error, no occluders). 'fitted (oracle pose)': the same probes re-rendered with the gallery's "
             "occluders placed at the objects' TRUE poses (mapped into the estimated world) in place of the estimated "
             "occluders covering them — fitted-object occlusion with the fit bypassed, measuring camera, occluder "
             "mesh and render path. Machine: 2 shared cores.", "",
             "## Summary vs targets", "",
             "| object kind | scored frames | min IoU | mean IoU | target |", "|---|---|---|---|---|"]
    target = {"fitted": "min ≥ 0.90, mean ≥ 0.95", "fitted (oracle pose)": "min ≥ 0.90, mean ≥ 0.95 (fit bypassed)",
              "unknown": "min ≥ 0.80", "missed": "— (no occluder: the object was not detected)"}
    for kind in target:
        s = summary.get(kind)
        lines.append(f"| {kind} | {s['frames'] if s else 0} | {fmt(s and s['min_iou'])} | "
                     f"{fmt(s and s['mean_iou'])} | {target[kind]} |")
    lines += ["", "## Per clip", ""]
    for clip in clips:
        fit = clip["stages"].get("gallery_fit", {})
        lines += [f"### {clip['clip']} ({clip['resolution'][0]}×{clip['resolution'][1]}, {clip['frames']} frames, "
                  f"{clip['frames_scored']} scored)", "",
                  f"Camera ATE after Sim(3) {clip['ate_mm']:.1f} mm; metric scale from {clip['scale_source']}: a "
                  f"scene metre is {clip['scale_gt_per_est']:.3f} true metres (the Sim(3)'s scale); "
                  f"gallery fit: {fit.get('reason', '')}; planes: "
                  f"{', '.join(clip['planes'])}; occluders: {', '.join(o['name'] for o in clip['occluders'])}; "
                  f"objects: {', '.join(f'{k} → {v}' for k, v in clip['objects'].items())}. "
                  f"Process {clip['process_s']:.0f} s, metric renders {clip['render_s']:.0f} s."
                  + (f" Skipped probes (would touch a real mesh): {', '.join(clip['skipped_probes'])}."
                     if clip["skipped_probes"] else ""), "",
                  "| probe | kind | visible frames | visible fraction in view (truth) | min IoU | mean IoU | unoccluded IoU | leaks |",
                  "|---|---|---|---|---|---|---|---|"]
        for p in clip["probes"] + clip["oracle_probes"]:
            lines.append(f"| {p['object']} {p['placement']} | {p['kind']} | {p['visible_frames']} | "
                         f"{p['visible_fraction_gt']:.2f} | {fmt(p['min_iou'])} | {fmt(p['mean_iou'])} | "
                         f"{fmt(p['unoccluded_mean_iou'])} | {len(p['leak_frames'])} |")
        lines += ["", "| dropped cube (6 cm) | engine | gap to true table top (mm) | on table | max penetration (mm) | into |",
                  "|---|---|---|---|---|---|"]
        for d in clip["physics"]:
            lines.append(f"| {d['drop']} | {d['engine']} | {d['rest_gap_to_table_mm']:+.1f} | "
                         f"{'yes' if d['rest_on_table_xy'] else 'no'} | {d['max_penetration_mm']:.1f} | "
                         f"{d['deepest_into'] or '—'} |")
        if clip["preview"]:
            pv = clip["preview"]
            lines += ["", f"Preview: `render_preview` at 960×540, {pv['samples']} samples, {pv['virtual_objects']} "
                      f"virtual objects: {pv['frames_rendered']} frames in {pv['seconds']:.1f} s "
                      f"({pv['seconds_per_frame']:.2f} s/frame wall) → {pv['extrapolated_90_s']:.0f} s for 90 frames"
                      f"{' (extrapolated)' if pv['frames_rendered'] < 90 else ''} on the shared machine; "
                      f"{pv['cpu_s'] / pv['frames_rendered']:.2f} CPU s/frame → {pv['idle_2_core_90_s']:.0f} s for 90 "
                      "frames on 2 idle cores (CPU time / 2, a lower bound). Target ≤ 180 s."]
        lines.append("")
    lines += ["![footage, composite, ground truth](occlusion_side_by_side.png)", ""]
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", action="append", type=Path, help="a generated clip folder (repeatable)")
    parser.add_argument("--quick", action="store_true", help="one small clip, every 4th frame, 10 preview frames")
    parser.add_argument("--frame-step", type=int, default=None)
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--preview-frames", type=int, default=None)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    clips = args.clip or [ensure_clip(n) for n in (["orbit_320"] if args.quick else ["demo_480", "orbit_320", "orbit_960d"])]
    args.frame_step = args.frame_step or (4 if args.quick else 2)
    preview_frames = args.preview_frames if args.preview_frames is not None else (10 if args.quick else 90)
    for c in clips:
        if not (c / "ground_truth.json").exists() or not (c / "meshes").is_dir():
            parser.error(f"{c}: not a generated clip with meshes (make one with tools/gen_clip.py --masks)")
    import blender_env

    bpy = blender_env.start(WORK / "blender_user")
    mods = modules()
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for k, folder in enumerate(clips):
        results.append(evaluate_clip(bpy, mods, folder, args,
                                     args.out / "occlusion_side_by_side.png" if k == 0 else None,
                                     preview_frames if k == 0 else 0))
    summary = summarise(results)
    (args.out / "occlusion.json").write_text(json.dumps({"summary": summary, "targets": TARGETS, "clips": results},
                                                        indent=1))
    write_markdown(results, summary, args.out / "occlusion.md", args)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
