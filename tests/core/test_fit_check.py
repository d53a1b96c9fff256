"""Re-verifying a gallery object's pose: exact points score 1, a nudge lowers the score."""
from pathlib import Path

import numpy as np
import pytest

from core.fit_check import check_pose
from core.gallery import Gallery

SAMPLE_GALLERY = Path(__file__).resolve().parents[2] / "blend_assets" / "gallery"


@pytest.fixture(scope="module")
def model():
    return Gallery.open(SAMPLE_GALLERY).load_model("ycbcrackerbox")


def _pose(t, yaw=0.3, scale=1.0):
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = scale * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = t
    return m


def test_points_on_the_surface_score_one(model):
    pose = _pose([0.4, -0.2, 0.75])
    pts = model.points[::7] @ pose[:3, :3].T + pose[:3, 3]
    check = check_pose(model, pose, pts)
    assert check.score > 0.99 and check.inlier_ratio == 1.0 and check.residual_m < 1e-9


def test_a_nudge_lowers_the_score_and_scale_is_respected(model):
    pose = _pose([0.0, 0.0, 0.0], scale=2.0)  # a fit made before the metric scale was known
    pts = model.points[::7] @ pose[:3, :3].T
    assert check_pose(model, pose, pts).score > 0.99
    nudged = pose.copy()
    nudged[0, 3] += 0.01
    worse = check_pose(model, nudged, pts)
    assert worse.score < 0.8 and worse.inlier_ratio < 0.9


def test_no_points(model):
    assert check_pose(model, np.eye(4), np.zeros((0, 3))).score == 0.0
