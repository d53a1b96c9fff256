"""The clip generator's ground truth agrees with what Cycles rendered (poses, intrinsics, masks, depth)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image

from core.camera import Intrinsics, invert_rigid, opencv_from_blender_cam, project
from core.footage import iter_frames, open_footage

REPO = Path(__file__).resolve().parents[2]
W, H, FRAMES = 160, 90, 4


@pytest.fixture(scope="module")
def clip(tmp_path_factory, ycb_dir) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("clip")
    cmd = [sys.executable, str(REPO / "tools" / "gen_clip.py"), "--out", str(out), "--width", str(W),
           "--height", str(H), "--frames", str(FRAMES), "--samples", "2", "--masks", "--depth", "--seed", "3",
           "--objects", "YcbCrackerBox,YcbMustardBottle,YcbTomatoSoupCan", "--distractors", "1",
           "--ycb-dir", str(ycb_dir)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    return out, json.loads((out / "ground_truth.json").read_text())


def _cams(gt):
    intr = Intrinsics.from_dict(gt["intrinsics"])
    cams = [invert_rigid(opencv_from_blender_cam(np.array(f["world_from_cam"]))) for f in gt["frames"]]
    return intr, cams


def test_structure_and_video(clip):
    out, gt = clip
    assert gt["schema_version"] == 1 and gt["frame_count"] == FRAMES == len(gt["frames"])
    assert [f["frame"] for f in gt["frames"]] == list(range(1, FRAMES + 1))
    assert gt["intrinsics"]["cx"] == pytest.approx((W - 1) / 2) and gt["intrinsics"]["cy"] == pytest.approx((H - 1) / 2)
    assert gt["intrinsics"]["fx"] == pytest.approx(26.0 / 36.0 * W)
    for plane in gt["planes"]:
        assert np.linalg.norm(plane["normal"]) == pytest.approx(1.0)
        poly = np.array(plane["polygon"])
        assert np.abs(poly @ plane["normal"] + plane["offset"]).max() < 1e-9
    assert {p["label"] for p in gt["planes"]} >= {"floor", "table", "wall"}
    info = open_footage(out / "clip.mp4")
    assert (info.width, info.height, info.frame_count, info.codec) == (W, H, FRAMES, "h264")
    # The video holds the rendered frames: compression loss and a small YUV range shift only.
    for number, img in iter_frames(info):
        diff = img.astype(float) - cv2.imread(str(out / "frames" / f"frame_{number:04d}.png"))
        assert np.abs(diff.mean(axis=(0, 1))).max() < 3.5 and np.abs(diff).mean() < 10.0


def test_objects_rest_on_their_support(clip):
    out, gt = clip
    for obj in gt["objects"]:
        world = trimesh.load(out / obj["mesh_world"], process=False)
        src = trimesh.load(obj["source_mesh"], force="mesh", process=False)
        mapped = trimesh.transform_points(src.vertices, np.array(obj["world_from_object"]))
        np.testing.assert_allclose(np.sort(mapped, axis=0), np.sort(world.vertices, axis=0), atol=1e-6)
        ground = 0.75 if obj["support"] == "table" else 0.0
        assert world.vertices[:, 2].min() == pytest.approx(ground, abs=1e-3)


def test_masks_surround_projected_centroids(clip):
    out, gt = clip
    intr, cams = _cams(gt)
    ids = gt["passes"]["mask_ids"]
    seen = 0
    for f, cam in enumerate(cams, start=1):
        mask = np.asarray(Image.open(out / (gt["passes"]["masks"] % f)))
        assert mask.shape == (H, W) and mask.dtype == np.uint8
        for obj in gt["objects"]:
            ys, xs = np.nonzero(mask == ids[obj["name"]])
            if len(xs) < 10:
                continue
            centroid = trimesh.load(out / obj["mesh_world"], process=False).vertices.mean(axis=0)
            u, v = project(intr, cam, centroid[None])[0]
            assert xs.min() - 1 <= u <= xs.max() + 1 and ys.min() - 1 <= v <= ys.max() + 1, obj["name"]
            seen += 1
    assert seen >= FRAMES  # at least one object visible per frame on average


def test_table_silhouette_matches_mask(clip):
    """Rasterise the GT table mesh with the GT camera: sub-pixel errors in fx, cx or the pose would show."""
    out, gt = clip
    intr, cams = _cams(gt)
    table = trimesh.load(out / "meshes" / "table.ply", process=False)
    table_id = gt["passes"]["mask_ids"]["table"]
    other_ids = [i for n, i in gt["passes"]["mask_ids"].items() if n != "table"]
    for f, cam in enumerate(cams, start=1):
        mask = np.asarray(Image.open(out / (gt["passes"]["masks"] % f)))
        uv = project(intr, cam, table.vertices)
        shift = 4
        drawn = np.zeros((H, W), np.uint8)
        tris = np.rint(uv[table.faces] * (1 << shift)).astype(np.int32)
        for tri in tris:  # one at a time: fillPoly would cancel overlapping triangles
            cv2.fillConvexPoly(drawn, tri, 1, lineType=cv2.LINE_8, shift=shift)
        valid = ~np.isin(mask, other_ids)  # objects standing on the table hide it
        rendered = (mask == table_id) & valid
        drawn = drawn.astype(bool) & valid
        iou = (rendered & drawn).sum() / (rendered | drawn).sum()
        assert rendered.sum() > 300 and iou > 0.93, (f, iou)


def test_depth_lies_on_room_planes(clip):
    out, gt = clip
    intr, cams = _cams(gt)
    planes = [p for p in gt["planes"] if p["label"] in ("floor", "wall")]
    normals = np.array([p["normal"] for p in planes])
    offsets = np.array([p["offset"] for p in planes])
    vs, us = np.mgrid[0:H, 0:W]
    rays = np.stack([(us - intr.cx) / intr.fx, (vs - intr.cy) / intr.fy, np.ones_like(us, float)], axis=-1)
    for f, cam in enumerate(cams, start=1):
        depth = np.load(out / (gt["passes"]["depth"] % f))
        mask = np.asarray(Image.open(out / (gt["passes"]["masks"] % f)))
        assert depth.shape == (H, W) and depth.dtype == np.float32
        sel = (mask == 0) & np.isfinite(depth)
        pts_cam = rays[sel] * depth[sel][:, None]
        world_from_cam = invert_rigid(cam)
        pts = pts_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        dist = np.abs(pts @ normals.T + offsets).min(axis=1)
        assert sel.sum() > 0.5 * H * W
        assert np.median(dist) < 0.01 and np.mean(dist < 0.03) > 0.95, (f, np.median(dist))


@pytest.mark.parametrize("size", [(320, 180), (181, 321)])
def test_blender_camera_matches_opencv_intrinsics(size):
    """Emissive spots at known points render where core.camera.project puts them (cx = (w - 1) / 2)."""
    res = subprocess.run([sys.executable, str(REPO / "tools" / "clipgen" / "check_projection.py"), *map(str, size)],
                         check=True, capture_output=True, text=True, timeout=300)
    errors = np.array(json.loads(res.stdout.strip().splitlines()[-1])["errors_px"])
    assert len(errors) == 6 and errors.max() < 0.3 and errors.mean() < 0.15, errors


def test_same_seed_gives_the_same_clip(tmp_path, ycb_dir):
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        subprocess.run([sys.executable, str(REPO / "tools" / "gen_clip.py"), "--out", str(out), "--width", "64",
                        "--height", "36", "--frames", "2", "--samples", "2", "--seed", "5", "--objects", "2",
                        "--motion", "walk", "--noise", "0.01", "--frames-only", "--ycb-dir", str(ycb_dir)],
                       check=True, capture_output=True, timeout=300)
        outs.append(out)
    gts = [json.loads((o / "ground_truth.json").read_text()) for o in outs]
    assert gts[0]["frames"] == gts[1]["frames"] and gts[0]["objects"][0]["name"] == gts[1]["objects"][0]["name"]
    np.testing.assert_array_equal(np.array(gts[0]["objects"][0]["world_from_object"]),
                                  np.array(gts[1]["objects"][0]["world_from_object"]))
    for f in (1, 2):
        a, b = (np.asarray(Image.open(o / "frames" / f"frame_{f:04d}.png")) for o in outs)
        np.testing.assert_array_equal(a, b)
    assert not (outs[0] / "clip.mp4").exists()
