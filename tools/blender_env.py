"""Start the bpy module with an isolated Blender user folder and the extension enabled.

Used by ./ar-scene, `make demo` and the test suite. Two ways to provide the extension:
- `zip_path`: install a built zip (`extensions.package_install_files`), as a user would;
- otherwise a development link: the repo itself appears as the extension (deps from .venv).
Must run before anything else imports bpy, because Blender reads BLENDER_USER_RESOURCES once.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXTENSION_ID = "ar_scene_author"
REPO_MODULE = "user_default"
MODULE = f"bl_ext.{REPO_MODULE}.{EXTENSION_ID}"


def start(user_dir: str | os.PathLike, zip_path: str | os.PathLike | None = None):
    """Import bpy with `user_dir` as the Blender user folder; install/enable the extension; return bpy."""
    user_dir = Path(user_dir).resolve()
    user_dir.mkdir(parents=True, exist_ok=True)
    if "bpy" in sys.modules and os.environ.get("BLENDER_USER_RESOURCES") != str(user_dir):
        raise RuntimeError("bpy was imported before the isolated user folder was set")
    os.environ["BLENDER_USER_RESOURCES"] = str(user_dir)
    ext_dir = user_dir / "extensions" / REPO_MODULE
    ext_dir.mkdir(parents=True, exist_ok=True)
    target = ext_dir / EXTENSION_ID
    if zip_path is None and not target.is_symlink():
        _remove(target)
        target.symlink_to(REPO, target_is_directory=True)
    elif zip_path is not None and target.is_symlink():
        target.unlink()
    import bpy

    if zip_path is not None:
        bpy.ops.extensions.package_install_files(filepath=str(Path(zip_path).resolve()), repo=REPO_MODULE,
                                                 enable_on_install=True, overwrite=True)
    if MODULE not in bpy.context.preferences.addons:
        bpy.ops.preferences.addon_enable(module=MODULE)
    if MODULE not in bpy.context.preferences.addons:
        raise RuntimeError(f"could not enable {MODULE}")
    return bpy


def _remove(path: Path) -> None:
    import shutil

    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)


def cli_main(argv: list[str]) -> int:
    """Run the extension's batch command in this process (the same function `blender -c ar_scene` calls)."""
    import importlib

    return importlib.import_module(f"{MODULE}.addon.cli").main(argv)
