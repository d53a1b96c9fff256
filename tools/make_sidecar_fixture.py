"""Simulate phone sidecars (Stray Scanner folder, generic pose and IMU CSVs) for a generated clip.

Usage: .venv/bin/python tools/make_sidecar_fixture.py --clip bench/work/clips/orbit_320 --out DIR
    [--seed 0] [--depth-frames N]
See tools/clipgen/sidecars.py for what is written and which errors the phone is given.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
for p in (str(REPO), str(TOOLS)):
    if p not in sys.path:
        sys.path.insert(0, p)

from clipgen.sidecars import write_sidecars  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", required=True, type=Path, help="a tools/gen_clip.py output folder rendered with --depth")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--depth-frames", type=int, default=None, help="keep only the first N depth maps")
    args = ap.parse_args(argv)
    truth = write_sidecars(args.clip, args.out, args.seed, frames=args.depth_frames)
    print(f"wrote {args.out}: stray/, poses.csv, imu.csv, truth.json ({truth['frame_count']} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
