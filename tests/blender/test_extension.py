"""The built zip installs and registers; the batch command and footage import work through bpy."""
import json
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1] / "data"


def test_zip_installs_and_registers_everything(bpy, ext):
    assert ext.__name__ == "bl_ext.user_default.ar_scene_author"
    assert hasattr(bpy.types.Scene, "ar_scene")
    for op in ("import_footage", "run_all"):
        assert hasattr(bpy.ops.ar_scene, op)
    assert "AR_SCENE_PT_footage_view3d" in dir(bpy.types)


def test_bundled_wheels_are_importable(bpy):
    import cv2  # noqa: F401
    import trimesh  # noqa: F401
    import scipy  # noqa: F401
    import pycolmap  # noqa: F401


def test_cli_help_and_usage_errors(cli, capsys):
    assert cli("--help") == 0
    assert "process" in capsys.readouterr().out
    for sub in ("process", "track", "planes", "gallery", "demo"):
        assert cli(sub, "--help") == 0
    assert cli("process") == 2
    assert cli("process", DATA / "h264.mp4", "--frames", "x") == 2
    assert cli("no-such-command") == 2
    assert "error" in capsys.readouterr().err


def test_process_writes_report_and_blend(bpy, cli, tmp_path):
    out = tmp_path / "out"
    assert cli("process", DATA / "h264.mp4", "--out", out) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["schema_version"] == 1
    assert report["footage"]["frame_count"] == 12 and report["footage"]["codec"] == "h264"
    assert [f["frame"] for f in report["frames"]] == list(range(1, 13))
    assert report["intrinsics"]["fx"] == pytest.approx(26 / 36 * 96)
    for stage, status in report["stages"].items():
        assert status["status"] in ("done", "skipped", "degraded"), stage
        if status["status"] == "skipped":
            assert status["reason"]
    assert not list(out.glob(".*"))  # no temp files left behind
    bpy.ops.wm.open_mainfile(filepath=str(out / "scene.blend"))
    scene = bpy.context.scene
    clip = scene.active_clip
    assert clip is not None and tuple(clip.size) == (96, 64)
    assert (scene.frame_start, scene.frame_end) == (1, 12)
    assert (scene.render.resolution_x, scene.render.resolution_y) == (96, 64)
    assert scene.render.fps / scene.render.fps_base == pytest.approx(24.0)
    cam = scene.camera
    assert cam.data.background_images[0].clip == clip
    assert cam.data.lens == pytest.approx(26.0)


@pytest.mark.parametrize("name,exit_code", [("missing.mp4", 1), ("not_a_video.mp4", 1), ("truncated.mp4", 1)])
def test_bad_footage_leaves_outputs_untouched(bpy, cli, tmp_path, capsys, name, exit_code):
    out = tmp_path / "out"
    out.mkdir()
    (out / "scene.blend").write_bytes(b"previous")
    assert cli("process", DATA / name, "--out", out) == exit_code
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and name in err[-1]
    assert (out / "scene.blend").read_bytes() == b"previous"
    assert not (out / "report.json").exists()


def test_import_footage_operator_sets_up_the_scene(bpy):
    result = bpy.ops.ar_scene.import_footage(filepath=str(DATA / "portrait_rot90.mov"))
    assert result == {"FINISHED"}
    scene = bpy.context.scene
    assert (scene.render.resolution_x, scene.render.resolution_y) == (64, 96)
    assert tuple(scene.active_clip.size) == (64, 96)
    assert scene.camera.data.sensor_fit == "VERTICAL"
    assert scene.ar_scene.footage_path.endswith("portrait_rot90.mov")


def test_import_bad_footage_changes_nothing(bpy):
    before = (len(bpy.data.movieclips), len(bpy.data.objects))
    with pytest.raises(RuntimeError, match="not a video"):
        bpy.ops.ar_scene.import_footage(filepath=str(DATA / "not_a_video.mp4"))
    assert (len(bpy.data.movieclips), len(bpy.data.objects)) == before


def test_rerun_keeps_user_objects(bpy, cli, tmp_path):
    bpy.ops.mesh.primitive_cube_add(location=(1, 2, 3))
    cube = bpy.context.active_object
    cube.name = "UserCube"
    from importlib import import_module

    jobs = import_module("bl_ext.user_default.ar_scene_author.addon.jobs")
    for _ in range(2):
        jobs.process(str(DATA / "h264.mp4"), str(tmp_path / "o"))
    assert bpy.data.objects["UserCube"].location[:] == pytest.approx((1, 2, 3))
    cams = [o for o in bpy.data.objects if o.get("ar_scene_generated") and o.type == "CAMERA"]
    assert len(cams) == 1
