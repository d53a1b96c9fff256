"""The `ar_scene` batch command: `blender -b -c ar_scene <subcommand> ...` and `./ar-scene`.

Exit codes: 0 success, 2 bad arguments, 1 bad input (one-line error on stderr).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from pathlib import Path

from ..core import pipeline
from ..core.errors import ARSceneError, Cancelled, SidecarError
from ..core.gallery_mesh import UNITS_M
from ..core.sidecar_table import TIME_UNITS, parse_column, parse_columns
from ..core.sidecars import POSE_CONVENTIONS


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so Blender's process is not torn down."""

    def error(self, message):
        raise _UsageError(f"{self.prog}: error: {message}")

    def exit(self, status=0, message=None):
        if message:
            (sys.stderr if status else sys.stdout).write(message)
        raise SystemExit(status)


def _frames(text: str) -> tuple[int, int]:
    try:
        return pipeline.parse_frame_range(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def _column(text: str) -> str:
    try:
        parse_column(text)
    except SidecarError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ar-scene", description="Turn phone footage into an AR-ready Blender scene.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("process", help="run the whole pipeline on a clip",
                       description="Track, orient, fit the gallery and write scene.blend + report.json.")
    p.add_argument("footage", help="video file, image folder, sequence pattern (name_%%04d.jpg), "
                                   "or a phone capture folder (Stray Scanner: rgb.mp4 + odometry.csv)")
    p.add_argument("--gallery", metavar="DIR", help="scan gallery folder to fit objects from")
    p.add_argument("--out", metavar="DIR", default="out", help="output folder (default: out)")
    p.add_argument("--preview", action="store_true", help="render preview.mp4 (Cycles, CPU)")
    p.add_argument("--simulate", action="store_true", help="simulate and bake rigid-body physics")
    p.add_argument("--virtual", metavar="FILE.blend",
                   help="append the objects of that file's 'Virtual' collection: what --simulate drops and "
                        "--preview composites (in the scene's metres, Z up, floor at z = 0)")
    p.add_argument("--frames", metavar="A:B", type=_frames, help="only footage frames A..B (1-based)")
    p.add_argument("--focal-mm", metavar="F", type=_positive, help="35 mm-equivalent focal length prior")
    p.add_argument("--camera-height-m", metavar="H", type=_positive,
                   help="the camera's height over the floor while filming, for the metric scale when nothing "
                        "better sets it (a fitted gallery object, the phone's poses); default 1.4")
    p.add_argument("--sidecar", metavar="FILE",
                   help="phone IMU or pose log (CSV/JSON) recorded with the video (capture folders need none)")
    p.add_argument("--sidecar-convention", choices=tuple(POSE_CONVENTIONS),
                   help="camera convention of a pose log: arkit/arcore/opengl/blender look along -Z with y up, "
                        "opencv/colmap along +Z with y down (a JSON log may name its own)")
    p.add_argument("--sidecar-time-unit", choices=tuple(TIME_UNITS),
                   help="unit of the log's timestamps (default: from the header, else the sample rate)")
    p.add_argument("--sidecar-accel-unit", choices=("g", "m/s2"),
                   help="unit of an IMU log's accelerations (default: from the header, else the magnitudes)")
    p.add_argument("--sidecar-gyro-unit", choices=("rad/s", "deg/s"),
                   help="unit of an IMU log's rotation rates (default: from the header, else the magnitudes)")
    p.add_argument("--sidecar-column", metavar="ROLE=NAME[,NAME...]", type=_column, action="append",
                   help="the log's column(s) for a role where its header is not recognised, repeatable: time, "
                        "accel/gyro/gravity (x,y,z) for an IMU log; time, frame, position (x,y,z), "
                        "quaternion (x,y,z,w) for a pose log")

    t = sub.add_parser("track", help="solve the camera only", description="Track the camera; write report.json, points.ply, scene.blend.")
    t.add_argument("footage")
    t.add_argument("--out", metavar="DIR", required=True)
    t.add_argument("--frames", metavar="A:B", type=_frames)
    t.add_argument("--focal-mm", metavar="F", type=_positive)

    pl = sub.add_parser("planes", help="detect planes in a point file (PLY or PCD)",
                        description="Detect planes in a point cloud and print them.")
    pl.add_argument("points", help="a .ply or .pcd file")
    pl.add_argument("--json", action="store_true", help='print {"planes": [...]} as JSON')

    g = sub.add_parser("gallery", help="author a scan gallery", description="Create and maintain scan galleries.")
    gsub = g.add_subparsers(dest="gallery_command", required=True, parser_class=_Parser)
    ga = gsub.add_parser("add", help="add mesh files to a gallery")
    ga.add_argument("files", nargs="+", metavar="FILE", help="OBJ, PLY, STL, GLB or glTF")
    ga.add_argument("--gallery", metavar="DIR", required=True)
    ga.add_argument("--name", help="display name (one file only)")
    ga.add_argument("--id", help="entry id (one file only; default: from the name)")
    size = ga.add_mutually_exclusive_group()
    size.add_argument("--size-m", type=_positive, metavar="X", help="real size in metres (largest extent)")
    size.add_argument("--unit", choices=tuple(UNITS_M), help="unit of the file's coordinates")
    ga.add_argument("--up", choices=("X", "Y", "Z", "-X", "-Y", "-Z"),
                    help="up axis of the file (default: Y for glTF/GLB, else Z; a negative one as --up=-Y)")
    ga.add_argument("--replace", action="store_true", help="rebuild an entry that already exists")
    ga.add_argument("--proxy", choices=("vhacd", "hull"), default="vhacd",
                    help="physics proxy: convex parts by V-HACD (default; the hull where it fails) or one convex hull")
    ga.add_argument("--symmetry", default="none",
                    help="none | n-fold:AXIS:N | rotational:AXIS, comma-separated (AXIS: X, Y, Z or a direction x/y/z)")
    for name, helptext in (("list", "list the entries"), ("check", "verify every file and hash")):
        gp = gsub.add_parser(name, help=helptext)
        gp.add_argument("--gallery", metavar="DIR", required=True)
    gr = gsub.add_parser("remove", help="remove an entry")
    gr.add_argument("id")
    gr.add_argument("--gallery", metavar="DIR", required=True)

    d = sub.add_parser("demo", help="run the pipeline on the bundled sample clip",
                       description="Process the bundled sample footage with the bundled gallery.")
    d.add_argument("--out", metavar="DIR", default="out/demo")
    d.add_argument("--no-preview", action="store_true", help="skip rendering preview.mp4")
    return parser


def _print_progress(fraction: float, message: str) -> None:
    print(f"[{fraction * 100:5.1f}%] {message}", file=sys.stderr, flush=True)


def _summary(report: dict, out: str) -> str:
    frames = report["frames"]
    registered = sum(f["registered"] for f in frames)
    skipped = [k for k, v in report["stages"].items() if v["status"] == "skipped"]
    line = f"wrote {Path(out) / 'report.json'}: {registered}/{len(frames)} frames registered"
    if skipped:
        line += f"; skipped: {', '.join(skipped)}"
    return line


@contextlib.contextmanager
def _blender_output_to_stderr():
    """Blender's logs go to stderr while a job runs, so stdout holds only the command's own lines: its render log
    is written to file descriptor 1 from C, operator reports ("Info: Saved copy as ...") to sys.stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _empty_file(frames: tuple[int, int] | None = None) -> None:
    """Batch runs build their scene from an empty file (no startup cube, light or camera); its track
    settings hold the processed `frames`, so re-tracking the saved scene in the UI tracks the same range."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    if frames is not None:
        settings = bpy.context.scene.ar_scene
        settings.frame_start, settings.frame_end = frames


#: process's --sidecar-X options, named as the sidecar loaders' keywords.
_SIDECAR_OPTIONS = ("convention", "time_unit", "accel_unit", "gyro_unit")


def _check_out_dir(out: str) -> None:
    """Refuse an --out that cannot become a folder before the minutes of tracking, not after them."""
    path = Path(out).absolute()
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        raise ARSceneError(f"{existing}: exists and is not a folder (--out {out})")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ARSceneError(f"{existing}: folder is not writable (--out {out})")


def cmd_process(args) -> int:
    from . import jobs

    _check_out_dir(args.out)
    _empty_file(args.frames)
    if args.virtual:
        import bpy

        from .virtual import append_virtual

        append_virtual(bpy.context.scene, args.virtual)
    sidecar_options = {k: v for k in _SIDECAR_OPTIONS if (v := getattr(args, f"sidecar_{k}"))}
    if args.sidecar_column:
        try:
            sidecar_options["columns"] = parse_columns(args.sidecar_column)
        except SidecarError as exc:
            raise _UsageError(f"ar-scene process: error: --sidecar-column: {exc}") from None
    if sidecar_options and not args.sidecar:
        raise _UsageError("ar-scene process: error: the --sidecar-* options need --sidecar FILE")
    options = pipeline.ProcessOptions(frames=args.frames, focal_mm=args.focal_mm,
                                      camera_height_m=args.camera_height_m, gallery_dir=args.gallery,
                                      preview=args.preview, simulate=args.simulate, sidecar=args.sidecar,
                                      sidecar_options=sidecar_options)
    with _blender_output_to_stderr():
        report = jobs.process(args.footage, args.out, options, progress=_print_progress)
    print(_summary(report, args.out))
    return 0


def cmd_track(args) -> int:
    from . import jobs

    _check_out_dir(args.out)
    _empty_file(args.frames)
    options = pipeline.ProcessOptions(frames=args.frames, focal_mm=args.focal_mm, track_only=True)
    with _blender_output_to_stderr():
        report = jobs.process(args.footage, args.out, options, progress=_print_progress)
    print(_summary(report, args.out))
    return 0


def cmd_demo(args) -> int:
    from . import jobs

    _check_out_dir(args.out)
    _empty_file()
    if not jobs.SAMPLE_FOOTAGE.is_file():
        raise ARSceneError(f"the bundled sample clip is missing: {jobs.SAMPLE_FOOTAGE}")
    gallery = str(jobs.SAMPLE_GALLERY) if (jobs.SAMPLE_GALLERY / "gallery.json").is_file() else None
    options = pipeline.ProcessOptions(gallery_dir=gallery, preview=not args.no_preview, simulate=True)
    with _blender_output_to_stderr():
        report = jobs.process(str(jobs.SAMPLE_FOOTAGE), args.out, options, progress=_print_progress, demo_samples=True)
    print(_summary(report, args.out))
    return 0


def cmd_planes(args) -> int:
    from ..core.planes import planes_to_json

    result = planes_to_json(args.points)
    if args.json:
        print(json.dumps(result))
    else:
        for i, p in enumerate(result["planes"]):
            print(f"plane {i}: {p['label']:<6} normal={p['normal']} offset={p['offset']:.4f} "
                  f"inliers={p['inliers']} area={p['area_m2']:.3f}")
    return 0


def cmd_gallery(args) -> int:
    from ..core.gallery import Gallery

    if args.gallery_command == "add":
        if (args.name or args.id) and len(args.files) > 1:
            raise _UsageError("ar-scene gallery add: error: --name and --id need exactly one FILE")
        gallery = Gallery.open_or_create(args.gallery)
        for path in args.files:
            entry = gallery.add(path, name=args.name, size_m=args.size_m, unit=args.unit, up=args.up,
                                symmetry=args.symmetry, entry_id=args.id, replace=args.replace, proxy=args.proxy,
                                progress=_print_progress)
            print(f"added {entry.summary()}")
    elif args.gallery_command == "list":
        for entry in Gallery.open(args.gallery).entries:
            print(entry.summary())
    elif args.gallery_command == "remove":
        Gallery.open(args.gallery).remove(args.id)
        print(f"removed {args.id}")
    elif args.gallery_command == "check":
        problems = Gallery.open(args.gallery).check()
        for problem in problems:
            print(str(problem))
        if problems:
            print(f"{len(problems)} problem(s) found", file=sys.stderr)
            return 1
        print("gallery OK")
    return 0


COMMANDS = {"process": cmd_process, "track": cmd_track, "demo": cmd_demo, "planes": cmd_planes,
            "gallery": cmd_gallery}


def main(argv: list[str]) -> int:
    try:
        args = build_parser().parse_args(argv)
        return COMMANDS[args.command](args)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except _UsageError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except Cancelled:
        print("error: cancelled", file=sys.stderr)
        return 1
    except ARSceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a file or folder the command reads or writes (a rename's: its target, not the temp)
        where = exc.filename2 or exc.filename
        print(f"error: {where}: {exc.strerror}" if where and exc.strerror else f"error: {exc}", file=sys.stderr)
        return 1
