"""The generated clips the benchmarks run on: one recipe each (tools/gen_clip.py options), rendered on demand.

A clip is rendered once into bench/work/clips/NAME and re-rendered only when its recipe changes (the recipe
is checked against the generator options its ground_truth.json records), so every benchmark can be run from
a clean clone: the tracking clips (bench/tracking.py) and the scenes with object masks and (most) depth that
the occlusion, gallery, sidecar and plane benchmarks add. Run `python bench/clips.py [NAME ...]` to render
them ahead (about an hour for all on 2 cores).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLIPS_DIR = REPO / "bench" / "work" / "clips"

#: The tracking benchmark's clips: name → gen_clip options. Focal lengths: 26 mm default, 22.1 (−15 %), 29.9 (+15 %).
TRACKING_CLIPS = {
    "orbit_960": dict(width=960, height=540, frames=60, motion="orbit", focal_mm=26.0, seed=11, samples=4),
    "walk_960": dict(width=960, height=540, frames=60, motion="walk", focal_mm=22.1, seed=12, samples=4),
    "pan_960": dict(width=960, height=540, frames=60, motion="pan", focal_mm=29.9, seed=13, samples=4),
    "rotate_960": dict(width=960, height=540, frames=60, motion="rotate", focal_mm=26.0, seed=14, samples=4),
    "shake_960": dict(width=960, height=540, frames=60, motion="shake", focal_mm=22.1, seed=15, samples=4,
                      motion_blur=True, noise=0.01),
    "orbit_1080": dict(width=1920, height=1080, frames=40, motion="orbit", focal_mm=29.9, seed=16, samples=2,
                       noise=0.005),
    # a second blurred shake: what is tuned on shake_960 is checked here
    "shake_b_960": dict(width=960, height=540, frames=60, motion="shake", focal_mm=26.0, seed=41, samples=4,
                        motion_blur=True, noise=0.01),
}
QUICK_CLIPS = {
    "quick_orbit_640": dict(width=640, height=360, frames=40, motion="orbit", focal_mm=22.1, seed=21, samples=6),
    "quick_pan_640": dict(width=640, height=360, frames=40, motion="pan", focal_mm=26.0, seed=22, samples=6),
}
TRACKING_COMMON = dict(objects="3", distractors=2, fps=30, fixed_noise=False)

#: name → gen_clip options (unset ones take gen_clip's defaults: 26 mm focal, 30 fps, 8 samples, no noise).
SCENE_CLIPS = {
    # Scenes of the shipped sample clip and the test clip (blend_assets/sample, tests/data/clips/orbit_320), with
    # masks and meshes; those two were rendered before the generator drew new render noise per frame, so the
    # benchmark's renders are not bit-identical to them.
    "demo_480": dict(width=480, height=270, frames=48, fps=24, seed=3, motion="orbit", noise=0.01, samples=8,
                     objects="YcbMustardBottle,YcbCrackerBox,YcbTomatoSoupCan", distractors=1, masks=True),
    "orbit_320": dict(width=320, height=180, frames=40, seed=0, motion="orbit", objects="2", distractors=1,
                      depth=True, masks=True),
    # quick_orbit_640's footage with depth
    "orbit_640d": dict(width=640, height=360, frames=40, seed=21, motion="orbit", focal_mm=22.1, samples=6,
                       objects="3", distractors=2, depth=True, masks=True),
    "orbit_960d": dict(width=960, height=540, frames=60, seed=31, motion="orbit", objects="3", distractors=1,
                       depth=True, masks=True),
    "walk_320": dict(width=320, height=180, frames=40, seed=1, motion="walk", objects="3", distractors=1,
                     depth=True, masks=True),
    # the demo's scene (the sample gallery's three objects) as a LiDAR capture: gallery fits checked by depth
    "demo_640d": dict(width=640, height=360, frames=48, fps=24, seed=3, motion="orbit", noise=0.01, samples=6,
                      objects="YcbMustardBottle,YcbCrackerBox,YcbTomatoSoupCan", distractors=1, depth=True,
                      masks=True),
}


#: Every recipe, complete.
RECIPES = {**{n: {**TRACKING_COMMON, **r} for n, r in {**TRACKING_CLIPS, **QUICK_CLIPS}.items()}, **SCENE_CLIPS}


def ensure_clip(name: str) -> Path:
    """The clip's folder, rendering it first unless a cached one with the same recipe exists."""
    recipe = RECIPES[name]
    out = CLIPS_DIR / name
    gt_path = out / "ground_truth.json"
    if gt_path.exists() and (out / "clip.mp4").exists():
        gen = json.loads(gt_path.read_text())["generator"]
        if all(gen.get(k) == v for k, v in recipe.items()):
            return out
    cmd = [sys.executable, str(REPO / "tools" / "gen_clip.py"), "--out", str(out)]
    for key, value in recipe.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            cmd.append(flag)
        elif value is not False:
            cmd += [flag, str(value)]
    print(f"[clips] rendering {name} ...", flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out


def main(argv=None) -> int:
    names = (argv if argv is not None else sys.argv[1:]) or list(RECIPES)
    unknown = [n for n in names if n not in RECIPES]
    if unknown:
        print(f"unknown clip(s) {', '.join(unknown)}; known: {', '.join(RECIPES)}", file=sys.stderr)
        return 2
    for name in names:
        print(ensure_clip(name), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
