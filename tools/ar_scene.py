"""./ar-scene through the venv's bpy module: isolated user folder, extension enabled, then the CLI.

AR_SCENE_USER_DIR picks the Blender user folder (default .blender_user/ in the repo);
AR_SCENE_ZIP installs a built extension zip instead of linking the source tree.
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_env  # noqa: E402

if __name__ == "__main__":
    argv = sys.argv[1:]
    user_dir = os.environ.get("AR_SCENE_USER_DIR", str(blender_env.REPO / ".blender_user"))
    blender_env.start(user_dir, os.environ.get("AR_SCENE_ZIP") or None)
    code = blender_env.cli_main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # skip bpy's atexit teardown (slow, and noisy on stdout)
