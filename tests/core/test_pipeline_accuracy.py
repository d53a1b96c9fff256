"""End to end on a generated clip with exact ground truth: track, then orient, in core alone."""
import json
from pathlib import Path

import numpy as np
import pytest

from bench.metrics import ate
from core.camera import opencv_from_blender_cam
from core.pipeline import ProcessOptions, run_core

CLIP = Path(__file__).resolve().parents[1] / "data" / "clips" / "orbit_320"


@pytest.fixture(scope="module")
def truth():
    gt = json.loads((CLIP / "ground_truth.json").read_text())
    poses = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))
    return gt, poses


@pytest.fixture(scope="module")
def tracked():
    return run_core(CLIP / "clip.mp4", ProcessOptions(track_only=True))


def test_every_frame_registered_with_subpixel_error(tracked, truth):
    gt, _ = truth
    rec = tracked.reconstruction
    assert list(rec.frames) == list(range(1, gt["frame_count"] + 1))
    assert rec.mode == "full"
    assert rec.quality["mean_reprojection_error_px"] < 0.5


def test_trajectory_matches_ground_truth(tracked, truth):
    _, true_poses = truth
    rec = tracked.reconstruction
    result = ate(rec.world_from_cv_cam, true_poses[rec.frames - 1])
    assert result["ate_pct"] < 0.3


def test_focal_length_is_self_calibrated(tracked, truth):
    gt, _ = truth
    fx_true = gt["intrinsics"]["fx"]
    assert tracked.reconstruction.intrinsics.fx == pytest.approx(fx_true, rel=0.03)
    assert not any(tracked.reconstruction.intrinsics.distortion_params)  # the renders have no distortion


def test_a_known_distance_sets_the_scale_and_the_gallery_is_fitted_at_it(tracked, truth, monkeypatch):
    """Set Scale's distance is a measured scale: the gallery is fitted at it, not left to rescale the scene."""
    import copy

    from core import pipeline

    gt, poses = truth
    rec = tracked.reconstruction
    a, b = rec.world_from_cv_cam[0, :3, 3], rec.world_from_cv_cam[-1, :3, 3]
    true_m = float(np.linalg.norm(poses[rec.frames[-1] - 1][:3, 3] - poses[rec.frames[0] - 1][:3, 3]))
    asked = {}

    def fit_gallery(*args, scale_known, **kwargs):
        asked["scale_known"] = scale_known
        return []

    monkeypatch.setattr(pipeline, "fit_gallery", fit_gallery)
    result = copy.deepcopy(tracked)
    gallery = str(Path(__file__).resolve().parents[2] / "blend_assets" / "gallery")
    pipeline.run_orient_and_fit(result, ProcessOptions(gallery_dir=gallery, user_distance=(a, b, true_m)))
    assert result.orientation["scale"]["source"] == "user_distance" and asked["scale_known"] is True
    world = result.reconstruction.world_from_cv_cam
    assert np.linalg.norm(world[-1, :3, 3] - world[0, :3, 3]) == pytest.approx(true_m, rel=1e-6)
