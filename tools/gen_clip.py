"""Render a handheld phone-like clip of a textured room with a table and YCB scans, with exact ground truth.

Usage: .venv/bin/python tools/gen_clip.py --out DIR [--width 320 --height 180] [--frames 30] [--motion orbit]
See tools/clipgen/README.md for every option and the ground_truth.json schema.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
for p in (str(REPO), str(TOOLS)):
    if p not in sys.path:
        sys.path.insert(0, p)

from core.atomic import write_json  # noqa: E402
from core.camera import Intrinsics  # noqa: E402
from clipgen import layout, motion  # noqa: E402

SCHEMA_VERSION = 1
#: Depth of rays that hit nothing (Cycles writes 1e10); stored as +inf.
NO_HIT_DEPTH = 1e9


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--focal-mm", type=float, default=26.0,
                    help="35 mm-equivalent focal length (36 mm sensor across the longer side)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--motion", choices=motion.MOTIONS, default="orbit")
    ap.add_argument("--motion-blur", action="store_true")
    ap.add_argument("--noise", type=float, default=0.0, help="gaussian sensor noise sigma, as a fraction of 255")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--fixed-noise", action="store_true",
                    help="the same render-noise pattern on every frame (Cycles' seed not animated); the default "
                         "draws new noise per frame, as a camera sensor does: a pattern fixed to the screen drags "
                         "every tracker's features towards standing still")
    ap.add_argument("--objects", default="3", help="comma-separated YCB names, or a count to pick at random")
    ap.add_argument("--distractors", type=int, default=1)
    ap.add_argument("--ycb-dir", type=Path, default=REPO.parent / "shared" / "data" / "ycb")
    ap.add_argument("--depth", action="store_true", help="write per-frame metric depth (depth/%%04d.npy)")
    ap.add_argument("--masks", action="store_true", help="write per-frame object-index masks (masks/%%04d.png)")
    ap.add_argument("--frames-only", action="store_true", help="keep the PNG frames, skip the MP4")
    args = ap.parse_args(argv)
    if args.frames < 2 or args.width < 16 or args.height < 16:
        ap.error("need at least 2 frames and 16×16 pixels")
    return args


def choose_objects(args, rng: np.random.Generator) -> list[str]:
    available = sorted(p.name for p in args.ycb_dir.iterdir() if (p / "model.obj").is_file())
    if args.objects.strip().isdigit():
        count = int(args.objects)
        if count > len(available):
            raise SystemExit(f"--objects {count}: only {len(available)} scans in {args.ycb_dir}")
        return [str(n) for n in rng.choice(available, size=count, replace=False)]
    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    missing = [n for n in names if n not in available]
    if missing:
        raise SystemExit(f"--objects: no scan for {', '.join(missing)} in {args.ycb_dir}")
    return names


def scene_items(args, rng: np.random.Generator) -> list[tuple]:
    """(name, gallery_id, source path, mesh, support) for every scan and distractor; about a third on the floor."""
    names = choose_objects(args, rng)
    floor_count = int(round(len(names) / 3))
    items = []
    for i, name in enumerate(names):
        src = args.ycb_dir / name / "model.obj"
        support = "floor" if i >= len(names) - floor_count else "table"
        items.append((name, name, str(src.resolve()), layout.load_scan(src), support))
    for i in range(args.distractors):
        kind = layout.DISTRACTOR_KINDS[(i + int(rng.integers(len(layout.DISTRACTOR_KINDS)))) % len(layout.DISTRACTOR_KINDS)]
        items.append((f"distractor_{i}_{kind}", None, None, layout.distractor_mesh(kind, rng),
                      "table" if i % 2 == 0 else "floor"))
    return items


def convert_passes(pass_dir: Path, out: Path, frames: int, depth: bool, masks: bool) -> None:
    from clipgen.blender_scene import read_exr

    if depth:
        (out / "depth").mkdir(exist_ok=True)
    if masks:
        (out / "masks").mkdir(exist_ok=True)
    for f in range(1, frames + 1):
        if depth:
            d = read_exr(str(pass_dir / f"depth_{f:04d}.exr"))
            d[d > NO_HIT_DEPTH] = np.inf
            np.save(out / "depth" / f"{f:04d}.npy", d.astype(np.float32))
        if masks:
            idx = np.rint(read_exr(str(pass_dir / f"index_{f:04d}.exr")))
            Image.fromarray(np.clip(idx, 0, 255).astype(np.uint8)).save(out / "masks" / f"{f:04d}.png")


def add_sensor_noise(frames_dir: Path, sigma: float, rng: np.random.Generator) -> None:
    for path in sorted(frames_dir.glob("frame_*.png")):
        img = np.asarray(Image.open(path), dtype=np.float64)
        img += rng.normal(0.0, sigma * 255.0, img.shape)
        Image.fromarray(np.clip(np.rint(img), 0, 255).astype(np.uint8)).save(path)


def generate(args) -> dict:
    import bpy
    from clipgen import blender_scene as bs
    from clipgen.materials import textured_material

    t0 = time.perf_counter()
    seeds = np.random.SeedSequence(args.seed).spawn(5)
    rng_layout, rng_mat, rng_motion, rng_noise, rng_obj_mat = (np.random.default_rng(s) for s in seeds)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("frames", "depth", "masks", "meshes"):
        shutil.rmtree(out / sub, ignore_errors=True)
    (out / "clip.mp4").unlink(missing_ok=True)
    frames_dir, mesh_dir = out / "frames", out / "meshes"
    frames_dir.mkdir()
    mesh_dir.mkdir()

    placed = layout.place_objects(scene_items(args, rng_layout), rng_layout)
    mask_ids = {p.name: i for i, p in enumerate(placed, start=1)}
    mask_ids["table"] = len(placed) + 1
    target = np.array([0.0, 0.0, layout.TABLE_TOP_Z_M + 0.05])
    poses = motion.camera_path(args.motion, args.frames, args.fps, rng_motion, target)

    bs.reset()
    bs.build_room(rng_mat, mask_ids["table"])
    for p in placed:
        mat = textured_material(f"mat_{p.name}", rng_obj_mat, "object", scale=3.0)
        bs.add_mesh(p.name, p.mesh, p.world_from_object, mat, smooth=True, pass_index=mask_ids[p.name])
    bs.add_camera(args.width, args.height, args.focal_mm, poses)
    bs.configure_render(args.width, args.height, args.frames, args.fps, args.samples, args.motion_blur, args.seed,
                       animated_noise=not args.fixed_noise)
    pass_dir = Path(tempfile.mkdtemp(prefix="clip_passes_"))
    bs.add_pass_outputs(pass_dir, args.depth, args.masks)
    t_setup = time.perf_counter()
    bs.render_frames(frames_dir)
    t_render = time.perf_counter()
    world_from_cam = bs.camera_matrices()
    convert_passes(pass_dir, out, args.frames, args.depth, args.masks)
    shutil.rmtree(pass_dir, ignore_errors=True)
    if args.noise > 0:
        add_sensor_noise(frames_dir, args.noise, rng_noise)
    if not args.frames_only:
        bs.encode_video(frames_dir, out / "clip.mp4", args.width, args.height, args.fps)
    t_encode = time.perf_counter()

    objects = []
    for p in placed:
        mesh_rel = f"meshes/{p.name}.ply"
        p.mesh_world().export(out / mesh_rel)
        source = p.source_mesh
        if source is None:  # distractors: keep their generated source-frame mesh too
            source = str((mesh_dir / f"{p.name}_source.ply").resolve())
            p.mesh.export(source)
        objects.append({"name": p.name, "gallery_id": p.gallery_id, "source_mesh": source,
                        "world_from_object": p.world_from_object.tolist(), "support": p.support,
                        "mesh_world": mesh_rel})
    trimesh.util.concatenate(list(layout.table_parts().values())).export(mesh_dir / "table.ply")

    intr = Intrinsics.phone_default(args.width, args.height, args.focal_mm)
    gen = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    gen.update(blender=bpy.app.version_string, setup_s=round(t_setup - t0, 2),
               render_s=round(t_render - t_setup, 2), encode_s=round(t_encode - t_render, 2))
    gt = {
        "schema_version": SCHEMA_VERSION,
        "generator": gen,
        "fps": args.fps,
        "frame_count": args.frames,
        "width": args.width,
        "height": args.height,
        "intrinsics": intr.to_dict(),
        "frames": [{"frame": i, "world_from_cam": m.tolist()} for i, m in enumerate(world_from_cam, start=1)],
        "objects": objects,
        "table": {"mesh_world": "meshes/table.ply", "top_z": layout.TABLE_TOP_Z_M,
                  "size_xy": list(layout.TABLE_SIZE_M)},
        "planes": layout.room_planes(),
        "passes": {"depth": "depth/%04d.npy" if args.depth else None,
                   "masks": "masks/%04d.png" if args.masks else None,
                   "mask_ids": mask_ids if args.masks else {}},
        "video": None if args.frames_only else "clip.mp4",
        "frames_dir": "frames/frame_%04d.png",
    }
    gen["total_s"] = round(time.perf_counter() - t0, 2)
    write_json(out / "ground_truth.json", gt)
    return gt


def main(argv=None) -> int:
    args = parse_args(argv)
    gt = generate(args)
    g = gt["generator"]
    print(f"wrote {args.out}: {gt['frame_count']} frames {gt['width']}x{gt['height']}, "
          f"render {g['render_s']} s, total {g['total_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
