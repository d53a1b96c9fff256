"""Stable resting poses of a rigid object on a horizontal plane, with their probabilities.

trimesh.poses.compute_stable_poses needs networkx, which the project does not ship, so this does the same
quasi-static estimate with numpy: drop the object's convex hull in many random orientations, let it roll
face to face until it rests, and count where it comes to rest. A face holds the object when the centre of mass
projects inside it; otherwise the object tips over the edge the projection lies beyond (the one with the most
negative barycentric coordinate), which always lowers the centre of mass. Rest poses that differ only by a yaw
about the vertical, or by the object's symmetry, are merged.

Only rests within 3° of each other are merged: a scan's slightly domed bottom often has two faces a few degrees
apart that can each hold the object, and the fit (which keeps the object on its rest and turns it only about the
vertical) cannot tilt one into the other, so merging them would tilt the fitted object by those degrees.
"""
from __future__ import annotations

import numpy as np
import trimesh

from .gallery_symmetry import symmetry_rotations


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = np.pi * (1.0 + 5.0**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def _roll_targets(hull: trimesh.Trimesh, com: np.ndarray) -> np.ndarray:
    """For each hull face, the face the object resting on it rolls onto next (itself when it holds)."""
    tri = hull.triangles
    n = hull.face_normals
    foot = com[None] - np.einsum("ij,ij->i", n, com[None] - tri[:, 0])[:, None] * n  # COM projected on each face
    bary = trimesh.triangles.points_to_barycentric(tri, foot)
    # Coordinate k < 0: the foot lies beyond the edge opposite vertex k. A hair of tolerance (in metres) keeps
    # a foot on the shared edge of two coplanar triangles at rest on either.
    beyond = np.argmin(bary, axis=1)
    holds = bary.min(axis=1) * np.sqrt(hull.area_faces) >= -1e-9
    edge_to_face = {}
    for (a, b), (u, v) in zip(hull.face_adjacency, hull.face_adjacency_edges):
        edge_to_face[(a, min(u, v), max(u, v))] = b
        edge_to_face[(b, min(u, v), max(u, v))] = a
    faces = hull.faces
    target = np.arange(len(faces))
    for f in np.flatnonzero(~holds):
        k = beyond[f]
        u, v = faces[f][(k + 1) % 3], faces[f][(k + 2) % 3]
        target[f] = edge_to_face.get((f, min(u, v), max(u, v)), f)
    return target


def rest_rotation(down_normal: np.ndarray) -> np.ndarray:
    """Smallest rotation taking the object-frame unit vector `down_normal` to −Z."""
    a = down_normal / np.linalg.norm(down_normal)
    b = np.array([0.0, 0.0, -1.0])
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-9:  # a is +Z: turn half a revolution about X
        return np.diag([1.0, -1.0, -1.0])
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def stable_poses(mesh: trimesh.Trimesh, center_mass: np.ndarray, symmetry: str = "none",
                 n_drops: int = 3000, merge_deg: float = 3.0, min_probability: float = 0.01, max_poses: int = 16):
    """(transforms (K,4,4), probabilities (K,)) sorted by probability.

    Each transform maps mesh coordinates to a rest frame: the object lies on z = 0 (its lowest point at 0)
    with its centre of mass above the origin. Probabilities are the fractions of random drops ending there.
    """
    hull = mesh.convex_hull
    com = np.asarray(center_mass, dtype=np.float64)
    normals = hull.face_normals
    dist = np.einsum("ij,ij->i", normals, hull.triangles[:, 0] - com)  # COM-to-face-plane distance (> 0)
    roll_to = _roll_targets(hull, com)

    # First contact: the hull face the ray from the COM along gravity leaves through.
    down = _fibonacci_sphere(n_drops)
    cos = down @ normals.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cos > 1e-9, dist[None] / cos, np.inf)
    face = np.argmin(t, axis=1)
    for _ in range(len(hull.faces)):
        nxt = roll_to[face]
        if np.array_equal(nxt, face):
            break
        face = nxt

    # Merge rest faces whose down directions agree up to yaw (same normal) or the object's symmetry.
    sym = symmetry_rotations(symmetry)
    faces, counts = np.unique(face, return_counts=True)
    order = np.argsort(-counts)
    reps: list[tuple[np.ndarray, int]] = []
    cos_merge = np.cos(np.radians(merge_deg))
    for f, n in zip(faces[order], counts[order]):
        nrm = normals[f]
        for i, (rep, m) in enumerate(reps):
            if np.max(sym @ rep @ nrm) >= cos_merge:
                reps[i] = (rep, m + n)
                break
        else:
            reps.append((nrm, int(n)))
    reps.sort(key=lambda r: -r[1])
    transforms, probs = [], []
    for nrm, n in reps[:max_poses]:
        p = n / n_drops
        if p < min_probability:
            continue
        rot = rest_rotation(nrm)
        pts = hull.vertices @ rot.T
        com_r = rot @ com
        tf = np.eye(4)
        tf[:3, :3] = rot
        tf[:3, 3] = [-com_r[0], -com_r[1], -pts[:, 2].min()]
        transforms.append(tf)
        probs.append(p)
    return np.array(transforms), np.array(probs)
