"""Build the extension zip(s): download the locked wheels per platform, stage, build, validate.

Usage: python tools/build_extension.py [--platform linux-x64 ...|--all] [--out dist]

Wheels come unmodified from PyPI (`pip download --only-binary`), driven by requirements.lock.
A platform is built only when every required wheel exists for it; optional ones (pybullet)
are left out where PyPI has none, and the add-on degrades (physics through Blender's bake).
Each zip is built with Blender's own `blender_ext.py build --split-platforms` and checked
with `blender_ext.py validate`.
"""
from __future__ import annotations

import argparse
import platform
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PYTHON_VERSION = "3.11"  # Blender 4.2–5.0 bundle CPython 3.11

#: Blender platform → pip --platform tags to try (newest first).
PLATFORM_TAGS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_14_0_arm64", "macosx_13_0_arm64", "macosx_12_0_arm64", "macosx_11_0_arm64"],
    "macos-x64": ["macosx_13_0_x86_64", "macosx_12_0_x86_64", "macosx_11_0_x86_64", "macosx_10_15_x86_64"],
}


def current_platform() -> str:
    system = {"Linux": "linux", "Windows": "windows", "Darwin": "macos"}[platform.system()]
    arch = "arm64" if platform.machine().lower() in ("arm64", "aarch64") else "x64"
    return f"{system}-{arch}"


def blender_ext_script() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("bpy")  # the bpy wheel ships Blender's extension tooling
    found = list(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit("blender_ext.py not found inside the bpy package")
    return found[0]


def read_lock() -> list[tuple[str, bool]]:
    """(requirement, optional) for every bundled line of requirements.lock."""
    out = []
    for line in (REPO / "requirements.lock").read_text().splitlines():
        req, _, comment = line.partition("#")
        req = req.strip()
        if not req or "dev-only" in comment:
            continue
        out.append((req, "optional" in comment))
    return out


def download_wheels(plat: str, wheel_dir: Path) -> list[Path] | None:
    """Download every locked wheel for `plat`; None when a required one is missing."""
    wheel_dir.mkdir(parents=True, exist_ok=True)
    wheels = []
    for req, optional in read_lock():
        name = re.split(r"[=<>!~ ]", req)[0].lower().replace("-", "_")
        before = set(wheel_dir.glob("*.whl"))
        for tag in PLATFORM_TAGS[plat]:
            cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary", ":all:",
                   "--python-version", PYTHON_VERSION, "--platform", tag, "-d", str(wheel_dir), req]
            if subprocess.run(cmd, capture_output=True).returncode == 0:
                break
        new = [w for w in wheel_dir.glob("*.whl") if w.name.lower().startswith(name + "-")]
        if not new:
            if optional:
                print(f"  {plat}: {req} has no wheel; left out (optional)")
                continue
            print(f"  {plat}: {req} has no wheel; platform skipped")
            return None
        newest = sorted(set(new) - before) or new
        wheels.append(sorted(newest)[-1])
    return wheels


def stage(plat_wheels: dict[str, list[Path]], stage_dir: Path) -> None:
    """Copy the extension files and wheels, and write the manifest's platforms and wheels."""
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    manifest = tomllib.loads((REPO / "blender_manifest.toml").read_text())
    excludes = manifest["build"]["paths_exclude_pattern"]
    roots = [p.strip("/") for p in excludes if p.startswith("/")]

    def ignore(folder, names):
        rel = Path(folder).relative_to(REPO)
        return [n for n in names if (str(rel) == "." and n in roots) or n == "__pycache__" or n.endswith(".pyc")]

    shutil.copytree(REPO, stage_dir, ignore=ignore)
    wheels_dir = stage_dir / "wheels"
    wheels_dir.mkdir()
    by_name = {w.name: w for ws in plat_wheels.values() for w in ws}  # pure wheels are shared by platforms
    all_wheels = [by_name[name] for name in sorted(by_name)]
    for w in all_wheels:
        shutil.copy2(w, wheels_dir / w.name)
    text = (REPO / "blender_manifest.toml").read_text()
    listing = "platforms = [" + ", ".join(f'"{p}"' for p in plat_wheels) + "]\n"
    listing += "wheels = [\n" + "".join(f'  "./wheels/{w.name}",\n' for w in all_wheels) + "]\n"
    text = text.replace("# platforms = [...]\n# wheels = [...]\n", listing)
    (stage_dir / "blender_manifest.toml").write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORM_TAGS),
                        help="platform(s) to build (default: this machine's)")
    parser.add_argument("--all", action="store_true", help="build every supported platform")
    parser.add_argument("--out", default=str(REPO / "dist"))
    args = parser.parse_args(argv)
    plats = sorted(PLATFORM_TAGS) if args.all else (args.platform or [current_platform()])
    wheel_cache = REPO / "build" / "wheels"
    plat_wheels = {}
    for plat in plats:
        print(f"wheels for {plat} ...")
        wheels = download_wheels(plat, wheel_cache / plat)
        if wheels is not None:
            plat_wheels[plat] = wheels
    if not plat_wheels:
        print("no platform could be built", file=sys.stderr)
        return 1
    stage_dir = REPO / "build" / "stage"
    stage(plat_wheels, stage_dir)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tool = blender_ext_script()
    subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(stage_dir), "--output-dir", str(out),
                    "--split-platforms"], check=True)
    version = tomllib.loads((REPO / "blender_manifest.toml").read_text())["version"]
    for plat in plat_wheels:
        zip_path = out / f"ar_scene_author-{version}-{plat.replace('-', '_')}.zip"
        if not zip_path.exists():
            raise SystemExit(f"expected {zip_path} from Blender's build")
        subprocess.run([sys.executable, str(tool), "validate", str(zip_path)], check=True)
        print(f"built and validated {zip_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
