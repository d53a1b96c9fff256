"""Blender tests: one isolated user folder per session, the built zip installed once, and the
file reset around each test (`read_homefile(app_template="")` keeps extensions enabled)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import blender_env  # noqa: E402


def _zip_path(tmp_root: Path) -> Path:
    given = os.environ.get("AR_SCENE_ZIP")
    if given:
        return Path(given)
    out = tmp_root / "dist"
    subprocess.run([sys.executable, str(REPO / "tools" / "build_extension.py"), "--out", str(out)], check=True)
    return next(out.glob("ar_scene_author-*.zip"))


@pytest.fixture(scope="session")
def bpy_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("blender")
    return blender_env.start(root / "user", _zip_path(root))


@pytest.fixture
def bpy(bpy_session):
    bpy_session.ops.wm.read_homefile(app_template="")
    yield bpy_session
    bpy_session.ops.wm.read_homefile(app_template="")


@pytest.fixture
def ext(bpy):
    """The installed extension's package (bl_ext.user_default.ar_scene_author)."""
    import importlib

    return importlib.import_module(blender_env.MODULE)


@pytest.fixture
def cli(bpy):
    return lambda *argv: blender_env.cli_main([str(a) for a in argv])
