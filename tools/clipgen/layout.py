"""Scene geometry in world metres (Z up, floor z = 0): room, table, objects resting in stable poses.

Pure numpy/trimesh so the ground truth (meshes, planes, poses) never depends on Blender.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

ROOM_HALF_M = 3.0
WALL_HEIGHT_M = 2.7
TABLE_SIZE_M = (1.2, 0.8)
TABLE_TOP_Z_M = 0.75
TABLE_THICKNESS_M = 0.04
LEG_SIZE_M = 0.05
#: Objects float this far above their support, so their flat bottoms never z-fight with it.
REST_GAP_M = 0.0003
DISTRACTOR_KINDS = ("torus", "rounded_box", "cone", "capsule", "cylinder")


@dataclass
class Placed:
    """One object in the scene: its source-frame mesh and the pose that puts it on its support."""

    name: str
    gallery_id: str | None
    source_mesh: str | None
    mesh: trimesh.Trimesh  # in the source frame (metres)
    world_from_object: np.ndarray
    support: str  # "table" | "floor"

    def mesh_world(self) -> trimesh.Trimesh:
        m = self.mesh.copy()
        m.apply_transform(self.world_from_object)
        return m


def room_planes() -> list[dict]:
    """Floor, four walls (normals pointing into the room) and the table top, with world boundaries."""
    h, z = ROOM_HALF_M, WALL_HEIGHT_M
    planes = [{"label": "floor", "normal": [0.0, 0.0, 1.0], "offset": 0.0,
               "polygon": [[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]]}]
    for axis, sign in ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)):
        normal = [0.0, 0.0, 0.0]
        normal[axis] = -sign  # the wall at +h faces −axis
        other = 1 - axis
        corners = []
        for a, zz in ((-h, 0.0), (h, 0.0), (h, z), (-h, z)):
            p = [0.0, 0.0, zz]
            p[axis], p[other] = sign * h, a
            corners.append(p)
        planes.append({"label": "wall", "normal": normal, "offset": h, "polygon": corners})
    sx, sy = TABLE_SIZE_M[0] / 2, TABLE_SIZE_M[1] / 2
    planes.append({"label": "table", "normal": [0.0, 0.0, 1.0], "offset": -TABLE_TOP_Z_M,
                   "polygon": [[-sx, -sy, TABLE_TOP_Z_M], [sx, -sy, TABLE_TOP_Z_M],
                               [sx, sy, TABLE_TOP_Z_M], [-sx, sy, TABLE_TOP_Z_M]]})
    return planes


def table_parts() -> dict[str, trimesh.Trimesh]:
    """The table top and four legs, in world coordinates (the table stands at the origin)."""
    sx, sy = TABLE_SIZE_M
    top = trimesh.creation.box((sx, sy, TABLE_THICKNESS_M))
    top.apply_translation([0.0, 0.0, TABLE_TOP_Z_M - TABLE_THICKNESS_M / 2])
    parts = {"table_top": top}
    leg_h = TABLE_TOP_Z_M - TABLE_THICKNESS_M
    inset = 0.06 + LEG_SIZE_M / 2
    for i, (dx, dy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        leg = trimesh.creation.box((LEG_SIZE_M, LEG_SIZE_M, leg_h))
        leg.apply_translation([dx * (sx / 2 - inset), dy * (sy / 2 - inset), leg_h / 2])
        parts[f"table_leg_{i}"] = leg
    return parts


def _solid_angles(triangles: np.ndarray, apex: np.ndarray) -> np.ndarray:
    """Solid angle of each triangle seen from `apex` (Van Oosterom–Strackee)."""
    a, b, c = (triangles[:, i] - apex for i in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    num = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb \
        + np.einsum("ij,ij->i", b, c) * la
    return 2.0 * np.arctan2(num, den)


def stable_poses(mesh: trimesh.Trimesh, min_probability: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Resting transforms (on z = 0, centre of mass above the origin) and their probabilities.

    A convex-hull facet is a stable rest when the centre of mass projects inside it; its
    probability is the solid angle it subtends from the centre of mass (the chance a random
    drop lands on it). The hull's centre of mass stands in for the scan's, which is not watertight.
    """
    hull = mesh.convex_hull
    com = hull.center_mass
    in_facet = np.zeros(len(hull.faces), bool)
    groups = [np.asarray(f) for f in hull.facets]
    for f in groups:
        in_facet[f] = True
    groups += [np.array([i]) for i in np.flatnonzero(~in_facet)]
    omegas = _solid_angles(hull.triangles, com)
    transforms, probs = [], []
    for g in groups:
        normal = hull.face_normals[g[0]]
        tris = hull.triangles[g]
        foot = com - np.dot(com - tris[0, 0], normal) * normal
        bary = trimesh.triangles.points_to_barycentric(tris, np.repeat(foot[None], len(g), axis=0))
        if not np.any(np.all(bary >= -1e-9, axis=1)):
            continue
        rot = trimesh.geometry.align_vectors(normal, [0.0, 0.0, -1.0])
        verts = trimesh.transform_points(hull.vertices, rot)
        c = trimesh.transform_points(com[None], rot)[0]
        rot[:3, 3] = [-c[0], -c[1], -verts[:, 2].min()]
        transforms.append(rot)
        probs.append(omegas[g].sum() / (4.0 * np.pi))
    probs = np.asarray(probs)
    keep = probs >= min_probability
    if not keep.any():
        keep = probs == probs.max()
    order = np.argsort(-probs[keep])
    return np.asarray(transforms)[keep][order], probs[keep][order] / probs[keep].sum()


def distractor_mesh(kind: str, rng: np.random.Generator) -> trimesh.Trimesh:
    """A procedural object that is not in the YCB gallery, about 10–20 cm across."""
    if kind == "torus":
        major = rng.uniform(0.06, 0.09)
        return trimesh.creation.torus(major, major * rng.uniform(0.3, 0.45), major_sections=48, minor_sections=24)
    if kind == "rounded_box":
        half = rng.uniform(0.04, 0.09, size=3)
        sphere = trimesh.creation.icosphere(subdivisions=4)
        n = sphere.vertices
        e = 0.25  # superellipsoid exponent: a box with rounded edges
        sphere.vertices = np.sign(n) * np.abs(n) ** e * half
        return sphere
    if kind == "cone":
        return trimesh.creation.cone(rng.uniform(0.05, 0.08), rng.uniform(0.12, 0.2), sections=48)
    if kind == "capsule":
        return trimesh.creation.capsule(rng.uniform(0.08, 0.16), rng.uniform(0.03, 0.05), count=[24, 24])
    if kind == "cylinder":
        return trimesh.creation.cylinder(rng.uniform(0.03, 0.07), rng.uniform(0.08, 0.2), sections=48)
    raise ValueError(f"unknown distractor kind {kind!r}")


def _support_region(support: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(lower xy, upper xy, surface z) of where objects may stand on a support."""
    if support == "table":
        half = np.array(TABLE_SIZE_M) / 2
        return -half, half, TABLE_TOP_Z_M
    return np.array([-1.1, -0.85]), np.array([1.1, 0.85]), 0.0


def place_objects(items: list[tuple[str, str | None, str | None, trimesh.Trimesh, str]],
                  rng: np.random.Generator) -> list[Placed]:
    """Rest each (name, gallery_id, source, mesh, support) in a random stable pose, random yaw, no overlaps."""
    placed: list[Placed] = []
    discs: list[tuple[np.ndarray, float]] = []  # (xy, radius) of everything placed so far
    table_half = np.array(TABLE_SIZE_M) / 2
    for name, gallery_id, source, mesh, support in items:
        transforms, probs = stable_poses(mesh)
        rest = transforms[rng.choice(len(probs), p=probs)]
        yaw = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1])
        local = yaw @ rest
        verts = trimesh.transform_points(mesh.convex_hull.vertices, local)
        radius = float(np.linalg.norm(verts[:, :2], axis=1).max())
        lo, hi, z = _support_region(support)
        margin = radius + 0.01
        for _ in range(500):
            xy = rng.uniform(lo + margin, hi - margin) if support == "table" else rng.uniform(lo, hi)
            if support == "floor" and np.all(np.abs(xy) < table_half + radius + 0.08):
                continue  # under or against the table
            if all(np.linalg.norm(xy - c) > r + radius + 0.02 for c, r in discs):
                break
        else:
            raise RuntimeError(f"no free spot for {name} on the {support}")
        discs.append((xy, radius))
        world = np.eye(4)
        world[:3, 3] = [xy[0], xy[1], z + REST_GAP_M]
        placed.append(Placed(name, gallery_id, source, mesh, world @ local, support))
    return placed


def load_scan(path: Path) -> trimesh.Trimesh:
    """A YCB scan as stored (metres, source frame kept: no re-centring, no vertex merging)."""
    return trimesh.load(str(path), force="mesh", process=False)
