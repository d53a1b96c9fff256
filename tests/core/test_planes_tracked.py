"""Plane detection and orientation on a real tracker cloud (sparse, noisy, in arbitrary units).

The fixture is the camera tracker's output for the generated clip tests/data/clips/orbit_320
(`python bench/planes.py --save-fixture tests/data/clips/orbit_320`): the cloud
(tracked_points.ply), the solved cameras and, per point, the true surface its 2D track lies
on (tracked_points.npz, from triangulating the track with the true cameras; -1 = none).

The tracked cloud itself is distorted by the tracker (after the Umeyama alignment of the
camera centres its planes are 2-5 deg and up to ~0.4 m off the true ones; see
bench/results/planes.md), so the detector is held to the planes fitted to the tracker's own
points of each true surface, and the metric checks are the ones that distortion leaves intact.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.metrics import umeyama
from core.camera import opencv_from_blender_cam
from core.orient import orient_scene
from core.planes import detect_planes, fit_plane, label_planes
from core.pointio import read_ply

CLIP = Path(__file__).resolve().parents[1] / "data" / "clips" / "orbit_320"


def angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(min(1.0, abs(float(np.dot(a, b)))))))


def robust_plane(points):
    normal, offset = fit_plane(points)
    for _ in range(5):
        resid = np.abs(points @ normal + offset)
        normal, offset = fit_plane(points[resid <= 3.0 * 1.4826 * np.median(resid)])
    return normal, offset


@pytest.fixture(scope="module")
def tracked():
    points, _ = read_ply(CLIP / "tracked_points.ply")
    data = np.load(CLIP / "tracked_points.npz")
    gt = json.loads((CLIP / "ground_truth.json").read_text())
    true_cv = opencv_from_blender_cam(np.array([f["world_from_cam"] for f in gt["frames"]]))[data["frames"] - 1]
    metric_from_rec = umeyama(data["world_from_cv_cam"][:, :3, 3], true_cv[:, :3, 3])
    planes = detect_planes(points)
    orientation = orient_scene(points, list(planes), data["world_from_cv_cam"])
    return {"points": points, "surface": data["true_surface"].astype(int), "truth": gt["planes"],
            "planes": planes, "orientation": orientation, "metric_from_rec": metric_from_rec}


def matches(t) -> dict[int, int]:
    """true plane index -> detected plane index, by the surface most of a plane's inliers lie on."""
    out = {}
    for j, p in enumerate(t["planes"]):
        votes = np.bincount(t["surface"][p.inlier_indices] + 1, minlength=len(t["truth"]) + 1)[1:]
        i = int(np.argmax(votes))
        assert votes[i] >= 0.6 * votes.sum(), f"plane {j} ({p.label}) mixes surfaces: {votes}"
        assert i not in out, f"true plane {i} ({t['truth'][i]['label']}) detected twice"
        out[i] = j
    return out


def test_finds_floor_table_and_walls_and_nothing_else(tracked):
    seen = [i for i in range(len(tracked["truth"])) if np.sum(tracked["surface"] == i) >= 30]
    assert sorted(tracked["truth"][i]["label"] for i in seen) == ["floor", "table", "wall", "wall"]
    found = matches(tracked)
    assert sorted(found) == seen  # every surface seen by >= 30 points, and no spurious plane
    labelled = label_planes(tracked["planes"], tracked["orientation"].up, tracked["planes"].distance_threshold)
    for i, j in found.items():
        assert labelled[j].label == tracked["truth"][i]["label"]


def test_planes_agree_with_the_trackers_own_points(tracked):
    """The detector's error apart from the tracker's: vs a robust fit to each surface's tracked points."""
    s = float(np.cbrt(np.linalg.det(tracked["metric_from_rec"][:3, :3])))
    for i, j in matches(tracked).items():
        p = tracked["planes"][j]
        seen = tracked["points"][tracked["surface"] == i]
        normal, offset = robust_plane(seen)
        centre = seen.mean(axis=0)
        centre -= (normal @ centre + offset) * normal
        assert angle_deg(p.normal, normal) < 3.5, tracked["truth"][i]["label"]
        assert s * abs(p.normal @ centre + p.offset) < 0.02, tracked["truth"][i]["label"]


def test_metric_layout_and_up(tracked):
    """Table 0.75 m over the floor, walls upright, up from the planes: within the tracker's distortion
    (its floor and table top are ~3 deg apart, so they are not held parallel here)."""
    m = tracked["metric_from_rec"]
    s = float(np.cbrt(np.linalg.det(m[:3, :3])))
    by_label = {}
    for i, j in matches(tracked).items():
        by_label.setdefault(tracked["truth"][i]["label"], []).append(tracked["planes"][j])
    floor, table = by_label["floor"][0], by_label["table"][0]
    up = tracked["orientation"].up
    table_height_m = s * abs(floor.normal @ table.polygon.mean(axis=0) + floor.offset)
    assert abs(table_height_m - 0.75) < 0.07  # 0.78 m between the planes fitted to the tracked points
    for wall in by_label["wall"]:
        assert 85.0 < angle_deg(floor.normal, wall.normal) <= 90.0  # 86.0 and 88.1 deg (88.3, 88.6 fitted to the points)
    assert angle_deg(up, floor.normal) < 2.5
    assert tracked["orientation"].up_source == "planes+camera"
    up_true_rec = np.linalg.solve(m[:3, :3] / s, [0.0, 0.0, 1.0])
    assert float(np.degrees(np.arccos(up @ up_true_rec))) < 5.0  # the cloud's own tilt is ~3 deg
