"""pybullet rigid bodies on known geometry: resting heights, no tunnelling, determinism, tilted gravity."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from core import physics
from core.occluders import plane_basis, plane_occluder
from core.physics import Body, PhysicsError, simulate

pytestmark = pytest.mark.skipif(not physics.available(), reason="pybullet is not installed")

G = 9.81
FPS = 30


def pose(position, rotation=np.eye(3)) -> np.ndarray:
    tf = np.eye(4)
    tf[:3, :3], tf[:3, 3] = rotation, position
    return tf


def slab_body(name: str, centre, normal, half_size: float) -> Body:
    basis = plane_basis(np.asarray(normal, float))
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half_size
    occ = plane_occluder(np.asarray(centre, float) + square @ basis, normal)
    return Body(name, "passive", "mesh", np.eye(4), occ.vertices, occ.faces)


FLOOR = slab_body("floor", [0, 0, 0], [0, 0, 1], 2.0)
TABLE = slab_body("table", [1.0, 0, 0.75], [0, 0, 1], 0.5)
#: A 10 cm cube whose origin is the middle of its bottom face (as a user often sets it), not its centre of mass.
CUBE_VERTICES = trimesh.creation.box([0.1, 0.1, 0.1]).vertices + [0, 0, 0.05]


def collision_parts(ycb_dir, name: str = "YcbMasterChefCan") -> list[np.ndarray]:
    """The V-HACD proxy's convex parts: connected components once texture seams are merged."""
    mesh = trimesh.load(str(ycb_dir / name / "collision.obj"), force="mesh")
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    return [np.asarray(part.vertices) for part in mesh.split(only_watertight=False, repair=False)]


def test_boxes_come_to_rest_on_floor_and_table_upright():
    tilt = trimesh.transformations.rotation_matrix(0.3, [1, 1, 0])[:3, :3]
    start = pose([0, 0, 0.3], tilt)
    bodies = [FLOOR, TABLE,
              Body("hull", "active", "convex_hull", start, vertices=CUBE_VERTICES, mass_kg=0.5),
              Body("box", "active", "box", pose([1.0, 0.1, 0.75 + 0.05 + 0.3]), half_extents_m=[0.05, 0.05, 0.05])]
    out = simulate(bodies, [0, 0, -G], FPS, 1, 90)
    assert set(out) == {"hull", "box"} and out["hull"].shape == (90, 4, 4)
    np.testing.assert_allclose(out["hull"][0], start, atol=1e-9)  # frame 1 is the initial pose
    # The hull's origin is its bottom face: resting means origin height 0 (the COM would sit at 5 cm).
    hull_bottom = out["hull"][:, 2, 3]
    box_bottom = out["box"][:, 2, 3] - 0.05 - 0.75
    for bottom, poses in ((hull_bottom, out["hull"]), (box_bottom, out["box"])):
        assert abs(bottom[-1]) < 0.005
        assert np.ptp(bottom[-30:]) < 0.001  # stays there
        assert poses[-1, 2, 2] > np.cos(np.radians(2.0))  # upright
    assert np.all(hull_bottom > -0.005) and np.all(box_bottom > -0.005)  # never sinks in


def test_result_keeps_the_body_scale():
    start = pose([0.2, 0, 0.2]) @ np.diag([2.0, 2.0, 2.0, 1.0])
    out = simulate([FLOOR, Body("big", "active", "convex_hull", start, vertices=CUBE_VERTICES)], [0, 0, -G], FPS, 1, 45)
    final = out["big"][-1]
    np.testing.assert_allclose(np.linalg.norm(final[:3, :3], axis=0), 2.0, atol=1e-6)
    assert abs(final[2, 3]) < 0.005  # a 20 cm cube, still resting on its bottom face


def sphere_clearance(centres: np.ndarray, parts: list[np.ndarray], world_from_can: np.ndarray) -> np.ndarray:
    """Per frame, the distance from the sphere centre to the can's convex parts (negative inside one)."""
    hulls = [trimesh.convex.convex_hull(p).apply_transform(world_from_can) for p in parts]
    samples = np.concatenate([trimesh.sample.sample_surface_even(h, 20000, seed=0)[0] for h in hulls])
    dist = cKDTree(samples).query(centres)[0]  # over-estimates by under a sample spacing (~1 mm)
    for h in hulls:
        eq = np.concatenate([h.face_normals, -np.sum(h.face_normals * h.triangles[:, 0], axis=1)[:, None]], 1)
        inside = np.all(centres @ eq[:, :3].T + eq[:, 3] < 0, axis=1)
        dist[inside] = -1.0
    return dist


@pytest.mark.parametrize("name, offset_m", [("YcbMasterChefCan", 0.0), ("YcbMasterChefCan", 0.05),
                                            ("YcbPowerDrill", 0.0)])
def test_sphere_never_passes_through_convex_parts(ycb_dir, name, offset_m):
    parts = collision_parts(ycb_dir, name)
    lo = np.min([p.min(axis=0) for p in parts], axis=0)
    hi = np.max([p.max(axis=0) for p in parts], axis=0)
    centre_xy = 0.5 * (lo[:2] + hi[:2])
    world_from_can = pose([-centre_xy[0], -centre_xy[1], -lo[2]])
    top = hi[2] - lo[2]
    radius = 0.02
    bodies = [FLOOR, Body("can", "passive", "convex_parts", world_from_can, parts=parts),
              Body("ball", "active", "sphere", pose([offset_m, 0, top + 0.3]), radius_m=radius, mass_kg=0.1)]
    out = simulate(bodies, [0, 0, -G], FPS, 1, 60)
    centres = out["ball"][:, :3, 3]
    clearance = sphere_clearance(centres, parts, world_from_can)
    assert radius - 0.004 < clearance.min() < radius + 0.003  # touched it, never went in
    if name == "YcbMasterChefCan" and offset_m == 0.0:  # dropped on the lid's centre: it stays on the lid
        assert abs(centres[-1, 2] - (top + radius)) < 0.005
    elif name == "YcbMasterChefCan":  # dropped onto the rim: it rolls off and ends on the floor
        assert abs(centres[-1, 2] - radius) < 0.005
        assert np.linalg.norm(centres[-1, :2]) > 0.05 + radius - 0.005


def test_active_convex_parts_stand_on_the_floor(ycb_dir):
    parts = collision_parts(ycb_dir)
    lo = np.min([p.min(axis=0) for p in parts], axis=0)
    out = simulate([FLOOR, Body("can", "active", "convex_parts", pose([0, 0, 0.1 - lo[2]]), parts=parts, mass_kg=0.4)],
                   [0, 0, -G], FPS, 1, 60)
    final = out["can"][-1]
    assert abs(final[2, 3] + lo[2]) < 0.005  # bottom on the floor
    assert final[2, 2] > np.cos(np.radians(2.0))


def test_two_runs_are_identical():
    rot = trimesh.transformations.rotation_matrix(0.7, [1, 0.3, 0])[:3, :3]
    bodies = [FLOOR,
              Body("a", "active", "convex_hull", pose([0, 0, 0.4], rot), vertices=CUBE_VERTICES),
              Body("b", "active", "sphere", pose([0.03, 0.02, 0.7]), radius_m=0.04, restitution=0.5),
              Body("c", "active", "box", pose([-0.05, 0, 0.9], rot), half_extents_m=[0.1, 0.02, 0.03])]
    first = simulate(bodies, [0, 0, -G], FPS, 1, 60)
    second = simulate(bodies, [0, 0, -G], FPS, 1, 60)
    for name in first:
        assert np.array_equal(first[name], second[name])
    assert np.ptp(first["a"][:, 2, 3]) > 0.1  # it really moved


def test_gravity_along_a_tilted_up_vector():
    up = np.array([0.3, -0.2, 1.0])
    up /= np.linalg.norm(up)
    basis = plane_basis(up)
    align = np.stack([basis[0], basis[1], up], axis=1)  # body z along up
    floor = slab_body("tilted floor", [0, 0, 0], up, 2.0)
    start = pose(0.3 * up + 0.1 * basis[0], align)
    out = simulate([floor, Body("cube", "active", "convex_hull", start, vertices=CUBE_VERTICES)], -G * up, FPS, 1, 60)
    final = out["cube"][-1]
    assert abs(final[:3, 3] @ up) < 0.005
    assert final[:3, 2] @ up > np.cos(np.radians(2.0))
    # In free fall (the first 0.2 s) it falls straight along -up, not along world -z.
    fall = out["cube"][:7, :3, 3] - start[:3, 3]
    drop = fall @ up
    sub = int(np.ceil(physics.STEP_HZ / FPS))
    steps, dt = np.arange(7) * sub, 1.0 / (FPS * sub)  # semi-implicit Euler, `sub` substeps a frame
    np.testing.assert_allclose(drop, -0.5 * G * dt ** 2 * steps * (steps + 1), atol=1e-4)
    assert np.abs(fall - drop[:, None] * up).max() < 1e-6


def test_bad_bodies_and_missing_pybullet_raise_clear_errors(monkeypatch):
    with pytest.raises(PhysicsError, match="positive mass"):
        simulate([Body("x", "active", "sphere", np.eye(4), radius_m=0.1, mass_kg=0.0)], [0, 0, -G], FPS, 1, 2)
    with pytest.raises(PhysicsError, match="shape must be one of"):
        simulate([Body("x", "active", "cone", np.eye(4))], [0, 0, -G], FPS, 1, 2)
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    with pytest.raises(PhysicsError, match="sheared"):
        simulate([Body("x", "active", "sphere", sheared, radius_m=0.1)], [0, 0, -G], FPS, 1, 2)
    monkeypatch.setattr(physics, "available", lambda: False)
    with pytest.raises(PhysicsError, match="pybullet is not installed"):
        simulate([FLOOR], [0, 0, -G], FPS, 1, 2)


def test_a_dropped_cube_never_sinks_into_what_it_lands_on():
    """Bullet separates bodies after they overlap, so a coarse step lets an impact sink in for a frame."""
    corners = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.08, 0.08) for z in (-0.036, 0.036)])
    box = Body("box", "passive", "convex_parts", np.eye(4), parts=[corners])  # as a fitted object's proxy
    start = pose([0.0, 0.0, 0.036 + 0.15 + 0.03], np.eye(3))
    cube = Body("cube", "active", "box", start, half_extents_m=np.array([0.03, 0.03, 0.03]))
    bottom = simulate([box, cube], [0, 0, -G], FPS, 1, 45)["cube"][:, 2, 3] - 0.03
    assert bottom.min() > 0.036 - 0.001  # it lands on the box top and stays there
    assert abs(bottom[-1] - 0.036) < 0.001
    coarse = simulate([box, cube], [0, 0, -G], FPS, 1, 45, substeps=8)["cube"][:, 2, 3] - 0.03
    assert coarse.min() < 0.036 - 0.004  # what the default step rate prevents
