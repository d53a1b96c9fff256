"""Benchmark of the object densifier's accuracy → bench/results/densify.md.

The gallery fit and the occluders of unknown objects see objects through `core.densify`'s points, so their
noise caps both. For every object of the scene clips (bench/clips.py SCENE_CLIPS), the box around its true mesh
is densified twice from the clip's video: with the tracker's cameras (mapped onto the true ones by the Sim(3)
`bench.metrics.align_poses` fits, as the product sees them) and with the exact cameras (the densifier's own
error, apart from the tracker's). Each point is scored by its distance to the true surface; points within
5 mm of the table top are left out (the pipeline takes them for the plane). The tracked scene is not exactly a
similarity of the true one (at 320 px the self-calibrated focal length is a few percent off), so with the tracked
cameras some points land outside the true box and are lost: those rows measure the tracker's distortion as well.
`--variant "klt_window_px=5"` adds rows with other `DensifyOptions` (exact cameras), to compare settings.
Run: `python bench/densify.py [--clips a,b] [--variant OPTS]...`
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.clips import SCENE_CLIPS, ensure_clip  # noqa: E402
from bench.metrics import align_poses  # noqa: E402
from core.camera import Intrinsics, opencv_from_blender_cam  # noqa: E402
from core.densify import DensifyOptions, densify_regions  # noqa: E402
from core.footage import open_footage  # noqa: E402
from core.tracking import track  # noqa: E402

RESULTS = REPO / "bench" / "results" / "densify.md"
TABLE_CLEARANCE_M = 0.005
BOX_MARGIN_M = 0.01


def parse_options(text: str) -> DensifyOptions:
    """DensifyOptions from 'name=value, name=value' (values of the fields' own types)."""
    types = {f.name: type(getattr(DensifyOptions(), f.name)) for f in fields(DensifyOptions)}
    values = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in types:
            raise SystemExit(f"unknown DensifyOptions field {name!r}; known: {', '.join(types)}")
        kind = types[name]
        values[name] = value.strip().lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return DensifyOptions(**values)


def bench_clip(name: str, variants: list[str]) -> list[dict]:
    clip = ensure_clip(name)
    gt = json.loads((clip / "ground_truth.json").read_text())
    info = open_footage(clip / (gt.get("video") or "clip.mp4"))
    rec = track(info)
    true_cv = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))[rec.frames - 1]
    tracked = rec.transformed(align_poses(rec.world_from_cv_cam, true_cv))  # the tracked solve in the true world
    exact = replace(tracked, intrinsics=Intrinsics.from_dict(gt["intrinsics"]), world_from_cv_cam=true_cv)
    table_top = float(gt["table"]["top_z"])
    objects = [(o["name"], trimesh.load(clip / o["mesh_world"], process=False)) for o in gt["objects"]]
    boxes = [(m.bounds[0] - BOX_MARGIN_M, m.bounds[1] + BOX_MARGIN_M) for _, m in objects]
    surfaces = [cKDTree(trimesh.sample.sample_surface(m, 40000, seed=0)[0]) for _, m in objects]
    runs = [("tracked", tracked, DensifyOptions()), ("exact", exact, DensifyOptions())]
    for v in variants:
        runs.append((f"exact, {v}", exact, parse_options(v)))
    rows = []
    for label, r, opts in runs:
        t0 = time.perf_counter()
        dense = densify_regions(info, r, boxes, opts)
        seconds = time.perf_counter() - t0
        for (obj, _), surface, d in zip(objects, surfaces, dense):
            p = d.points_xyz[d.points_xyz[:, 2] > table_top + TABLE_CLEARANCE_M]
            row = {"clip": name, "object": obj, "cameras": label, "points": int(len(p)), "seconds": seconds}
            if len(p):
                dist, _ = surface.query(p)
                row.update({f"p{q}_mm": float(np.percentile(dist, q) * 1000) for q in (50, 75, 90)})
                row["within_3mm"] = float(np.mean(dist < 0.003))
            rows.append(row)
    return rows


def write_markdown(rows: list[dict], path: Path) -> None:
    lines = ["# Densifier accuracy", "",
             "`python bench/densify.py` — points that `core.densify` triangulates inside each true object's box "
             "(grown 1 cm) from the clip's video, scored by their distance to the true surface (points within "
             f"{TABLE_CLEARANCE_M * 1000:.0f} mm of the table top left out). 'tracked': the tracker's cameras after a "
             "Sim(3) onto the true ones (what the product densifies with); 'exact': the true cameras (the "
             "densifier's own error). Distances in mm.", "",
             "| clip | object | cameras | points | median | p75 | p90 | within 3 mm |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r["points"]:
            lines.append(f"| {r['clip']} | {r['object']} | {r['cameras']} | 0 | – | – | – | – |")
            continue
        lines.append(f"| {r['clip']} | {r['object']} | {r['cameras']} | {r['points']} | {r['p50_mm']:.1f} | "
                     f"{r['p75_mm']:.1f} | {r['p90_mm']:.1f} | {r['within_3mm']:.0%} |")
    labels = list(dict.fromkeys(r["cameras"] for r in rows))
    common = set.intersection(*({(r["clip"], r["object"]) for r in rows if r["points"] and r["cameras"] == label}
                                for label in labels))
    lines += ["", f"Per setting, over the {len(common)} objects that have points under every setting: the median of "
              "their median distances and the mean of their shares within 3 mm.", "",
              "| cameras | points | median of medians (mm) | mean within 3 mm |", "|---|---|---|---|"]
    for label in labels:
        sel = [r for r in rows if r["cameras"] == label and (r["clip"], r["object"]) in common]
        lines.append(f"| {label} | {sum(r['points'] for r in sel)} | {np.median([r['p50_mm'] for r in sel]):.1f} | "
                     f"{np.mean([r['within_3mm'] for r in sel]):.0%} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=",".join(SCENE_CLIPS))
    ap.add_argument("--variant", action="append", default=[], help="DensifyOptions overrides, e.g. 'klt_window_px=5'")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    rows = []
    for name in args.clips.split(","):
        t0 = time.perf_counter()
        rows += bench_clip(name, args.variant)
        print(f"{name}: {time.perf_counter() - t0:.1f} s", flush=True)
    write_markdown(rows, Path(args.out))
    print(Path(args.out).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
