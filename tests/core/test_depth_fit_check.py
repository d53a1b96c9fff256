"""Gallery fits checked against depth maps (core.depth_fit_check): a look-alike standing taller than the object
the phone measured, or one its sight lines pass through, is refuted, a fit of the right shape is not, and the
top gives no verdict without a view from above."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.camera import Intrinsics
from core.depth_fit_check import top_gap
from core.depth_views import DepthViews
from core.fitting import FitOptions, fit_gallery
from core.gallery import Gallery
from tests.core.test_depth_fusion import _look_at
from tests.core.test_depth_occluders import _ray_cast_boxes
from tests.core.test_fitting import _Plane

BRICK = np.array([0.091, 0.087, 0.051])  # a foam brick's size (m)
CAN_RADIUS, CAN_LENGTH = 0.034, 0.102  # a soup can's: lying on its side it is 1.7 cm taller than the brick
INTR = Intrinsics(200.0, 200.0, 127.5, 95.5, 256, 192)  # a phone LiDAR map's size


@pytest.fixture(scope="module")
def gallery(tmp_path_factory) -> Gallery:
    g = Gallery.create(tmp_path_factory.mktemp("depth_check") / "g")
    box = trimesh.creation.box(extents=BRICK)
    g.add_mesh(box.vertices, box.faces, "brick", proxy="hull")
    can = trimesh.creation.cylinder(radius=CAN_RADIUS, height=CAN_LENGTH, sections=48)
    g.add_mesh(can.vertices, can.faces, "can", symmetry="rotational:Z", proxy="hull")
    return g


def _ray_cast_lying_can(world_from_cam: np.ndarray) -> np.ndarray:
    """Depth along the camera axis of the floor and the can lying along x at the origin (`_lying_can_pose`)."""
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    d = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1) @ world_from_cam[:3, :3].T
    o = world_from_cam[:3, 3]
    r, half = CAN_RADIUS, CAN_LENGTH / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        oy, oz = o[1], o[2] - r  # the axis is y = 0, z = r
        a = d[..., 1] ** 2 + d[..., 2] ** 2
        b = 2 * (oy * d[..., 1] + oz * d[..., 2])
        t = (-b - np.sqrt(b * b - 4 * a * (oy**2 + oz**2 - r**2))) / (2 * a)
        t = np.where((np.abs(o[0] + t * d[..., 0]) <= half) & (t > 0), t, np.inf)
        for x_end in (-half, half):
            t_end = (x_end - o[0]) / d[..., 0]
            y, z = oy + t_end * d[..., 1], oz + t_end * d[..., 2]
            t = np.minimum(t, np.where((y**2 + z**2 <= r**2) & (t_end > 0), t_end, np.inf))
        depth = np.minimum(depth, t)
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)


def _views(ray_cast, height_m: float = 0.45, units_per_m: float = 1.0, seed: int = 0) -> DepthViews:
    """Twelve noisy depth maps (3 mm, as a phone's) of what ray_cast(world_from_cam) sees, from a ring of
    cameras 0.6 m out at height_m, in a world of units_per_m."""
    rng = np.random.default_rng(seed)
    poses = [_look_at(np.array([0.6 * np.cos(a), 0.6 * np.sin(a), height_m]), np.array([0.0, 0.0, 0.03]))
             for a in np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)]
    depths = [ray_cast(p) + rng.normal(0.0, 0.003, (INTR.height, INTR.width)).astype(np.float32) for p in poses]
    cameras = []
    for p in poses:
        cam = p.copy()
        cam[:3, 3] *= units_per_m
        cameras.append(cam)
    return DepthViews(depths, None, INTR, cameras, 1.0 / units_per_m)


def _box(size):
    """Ray-casts the floor and an axis-aligned box of `size` standing on it at the origin."""
    lo, hi = np.array([-size[0] / 2, -size[1] / 2, 0.0]), np.array([size[0] / 2, size[1] / 2, size[2]])
    return lambda world_from_cam: _ray_cast_boxes(world_from_cam, [(lo, hi)], INTR)


def _brick_pose(units_per_m: float = 1.0) -> np.ndarray:
    m = np.diag([units_per_m, units_per_m, units_per_m, 1.0])
    m[2, 3] = BRICK[2] / 2 * units_per_m
    return m


def _lying_can_pose(units_per_m: float = 1.0) -> np.ndarray:
    """The can's axis along world x, resting on the floor at the origin."""
    m = np.eye(4)
    m[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    m[:3, :3] *= units_per_m
    m[2, 3] = CAN_RADIUS * units_per_m
    return m


@pytest.mark.parametrize("units_per_m", [1.0, 2.5])
def test_the_right_shape_agrees_with_the_measured_top_a_taller_look_alike_does_not(gallery, units_per_m):
    views = _views(_box(BRICK), units_per_m=units_per_m)
    plane = (np.array([0.0, 0.0, 1.0]), 0.0)
    brick = top_gap(gallery.load_model("brick"), _brick_pose(units_per_m), *plane, views, 15.0)
    can = top_gap(gallery.load_model("can"), _lying_can_pose(units_per_m), *plane, views, 15.0)
    assert brick.points > 500 and can.points > 500
    assert abs(brick.gap_m) < 0.005, brick  # the solid's voxels and the depth noise only
    assert can.gap_m == pytest.approx(2 * CAN_RADIUS - BRICK[2], abs=0.005), can  # in metres in any world scale


def test_a_taller_measured_object_is_no_evidence_against_a_fit(gallery):
    """Something standing higher than the model (a can on a larger box) is not seen through the model."""
    views = _views(_box([0.12, 0.10, 0.09]))
    assert top_gap(gallery.load_model("can"), _lying_can_pose(), np.array([0.0, 0.0, 1.0]), 0.0, views,
                   15.0).gap_m < 0.0


def test_cameras_level_with_the_object_give_no_verdict(gallery):
    views = _views(_box(BRICK), height_m=0.06)  # 1 cm above the top, 0.6 m away: about 1° of elevation
    check = top_gap(gallery.load_model("can"), _lying_can_pose(), np.array([0.0, 0.0, 1.0]), 0.0, views, 15.0)
    assert check.points == 0


def _lying_can_points(gallery, rng, n=300, sigma=0.002) -> np.ndarray:
    model = gallery.load_model("can")
    pts = trimesh.transform_points(model.points, _lying_can_pose())
    pts = pts[pts[:, 2] > 0.004]  # the underside is not seen
    can = pts[rng.choice(len(pts), n, replace=False)] + rng.normal(0.0, sigma, (n, 3))
    floor = np.column_stack([rng.uniform(-0.5, 0.5, (800, 2)), rng.normal(0.0, 0.001, 800)])
    return np.concatenate([floor, can])


def test_fit_gallery_refutes_fits_the_depth_maps_saw_through(gallery):
    """The points say 'can lying down'. Without depth maps, or with depth maps of that can, it is fitted. Depth
    maps of the bare floor refute it by the sight lines through it; of a box with its footprint but 0.8 cm
    lower by the 1.5 % of them through it (at most 1 % may pass through a fit: with the tracked points' 10 %
    it is fitted); of such a box 1.7 cm lower by its top too, with the free-space test switched off."""
    points = _lying_can_points(gallery, np.random.default_rng(3))
    planes = [_Plane(np.array([0.0, 0.0, 1.0]), 0.0, np.arange(800), np.zeros((0, 3)))]

    def fitted(views, **options):
        objects = fit_gallery(points, planes, gallery, scale_known=True, depth_views=views,
                              options=FitOptions(**options))
        return min(objects, key=lambda f: np.linalg.norm(f.world_from_object[:2, 3]))

    assert fitted(None).gallery_id == "can"
    assert fitted(_views(_ray_cast_lying_can)).gallery_id == "can"
    bare = fitted(_views(_box([0.0, 0.0, 0.0])))
    assert bare.gallery_id is None
    assert "depth pixels the phone measured behind it (free-space violation)" in bare.warnings[0], bare.warnings
    lower = _views(_box([CAN_LENGTH, 2 * CAN_RADIUS, 2 * CAN_RADIUS - 0.008]))
    assert fitted(lower).gallery_id is None
    assert fitted(lower, max_blocked_ratio_depth=0.1).gallery_id == "can"
    top = fitted(_views(_box([CAN_LENGTH, 2 * CAN_RADIUS, BRICK[2]])), max_blocked_ratio_depth=1.0)
    assert top.gallery_id is None
    assert "taller than the top the depth maps measured" in top.warnings[0], top.warnings
