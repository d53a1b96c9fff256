"""Camera paths of the clip generator: phone height, table in view, tripod centres fixed."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

from clipgen.motion import MOTIONS, camera_path  # noqa: E402
from core.camera import Intrinsics, invert_rigid, opencv_from_blender_cam, project  # noqa: E402

TARGET = np.array([0.0, 0.0, 0.8])


@pytest.mark.parametrize("motion", MOTIONS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paths_keep_the_table_in_view(motion, seed):
    poses = camera_path(motion, 90, 30.0, np.random.default_rng(seed), TARGET)
    assert poses.shape == (90, 4, 4)
    np.testing.assert_allclose(poses[:, :3, :3] @ np.swapaxes(poses[:, :3, :3], 1, 2),
                               np.broadcast_to(np.eye(3), (90, 3, 3)), atol=1e-9)
    assert np.all((poses[:, 2, 3] > 1.15) & (poses[:, 2, 3] < 1.65))
    intr = Intrinsics.phone_default(960, 540)
    for pose in poses:
        u, v = project(intr, invert_rigid(opencv_from_blender_cam(pose)), TARGET[None])[0]
        assert 0.1 * 960 < u < 0.9 * 960 and 0.1 * 540 < v < 0.9 * 540
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    if motion in ("pan", "rotate"):
        assert steps.max() == 0.0  # tripod: the centre never moves
    else:
        assert np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]) > 0.3  # real baseline for SfM


def test_shake_is_faster_than_handheld():
    def angular_speed(motion):
        r = camera_path(motion, 90, 30.0, np.random.default_rng(4), TARGET)[:, :3, :3]
        rel = np.swapaxes(r[:-1], 1, 2) @ r[1:]
        return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))).mean()
    assert angular_speed("shake") > 2.0 * angular_speed("orbit")
