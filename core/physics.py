"""Rigid-body simulation of virtual objects among the real scene's proxies, baked to one pose per frame.

pybullet runs headless (DIRECT), with a fixed step of 1 / (fps · substeps) and deterministic pair ordering, so
the same scene always bakes the same keyframes. Passive bodies (planes, fitted real objects) are static; active
bodies (the virtual objects) get mass, a centre of mass and an inertia computed from their own shape, because
pybullet would otherwise put the centre of mass at the object's origin, wherever the user left it.

pybullet ships wheels for few platforms; where it is missing `available()` is False and the add-on uses
Blender's own rigid-body bake instead.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import QhullError

from .errors import ARSceneError
from .occluders import convex_hull_mesh
from .progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress

SHAPES = ("mesh", "convex_parts", "convex_hull", "sphere", "box")
#: Physics steps per second by default. Bullet pushes bodies apart after they overlap: at 240 Hz a 6 cm cube
#: dropped 15 cm sinks 9 mm into what it lands on for a frame, at 1 kHz under 1 mm (it costs nothing here).
STEP_HZ = 1000.0


class PhysicsError(ARSceneError):
    """The simulation cannot run (pybullet missing) or a body is set up so it cannot be simulated."""


@dataclass
class Body:
    """A rigid body in its own frame; `world_from_body` may carry a (non-shearing) scale, as Blender objects do.

    Geometry by shape: "mesh" uses `vertices`/`faces` (static: exact triangles; active: their convex hull, as
    dynamic concave meshes are not supported), "convex_hull" uses `vertices`, "convex_parts" uses `parts` (a
    list of (V, 3) point sets, each one convex piece), "sphere" uses `radius_m` and "box" `half_extents_m` about
    the origin, or, when those are None, the bounding box of `vertices`. Friction and restitution multiply
    pairwise (Bullet's rule).
    """

    name: str
    kind: str  # "passive" | "active"
    shape: str  # one of SHAPES
    world_from_body: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    parts: list[np.ndarray] | None = None
    radius_m: float | None = None
    half_extents_m: np.ndarray | None = None
    mass_kg: float = 1.0
    friction: float = 0.5
    restitution: float = 0.0


def available() -> bool:
    """True when pybullet can be imported (PyPI has wheels for few platforms)."""
    try:
        _pybullet()
    except ImportError:
        return False
    return True


def _pybullet():
    import pybullet  # prints its build time on stderr

    return pybullet


def split_scale(world_from_body: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(rigid 4×4, per-axis scale (3,)) with world_from_body = rigid @ diag(scale, 1)."""
    m = np.asarray(world_from_body, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise PhysicsError(f"body '{name}': world_from_body is not a finite 4×4 matrix")
    scale = np.linalg.norm(m[:3, :3], axis=0)
    if np.any(scale < 1e-9):
        raise PhysicsError(f"body '{name}' has zero scale on an axis; apply or fix its scale")
    rot = m[:3, :3] / scale
    if np.linalg.det(rot) < 0:
        scale[0], rot[:, 0] = -scale[0], -rot[:, 0]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-4:
        raise PhysicsError(f"body '{name}' is sheared (non-uniform scale under a rotated parent); apply its scale")
    rigid = np.eye(4)
    rigid[:3, :3], rigid[:3, 3] = rot, m[:3, 3]
    return rigid, scale


def _quat_xyzw(rot: np.ndarray) -> list[float]:
    q = trimesh.transformations.quaternion_from_matrix(np.block([[rot, np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]))
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


def _matrix(position, quat_xyzw) -> np.ndarray:
    x, y, z, w = quat_xyzw
    tf = trimesh.transformations.quaternion_matrix([w, x, y, z])
    tf[:3, 3] = position
    return tf


def _bounds_centre_half(vertices: np.ndarray | None, name: str) -> tuple[np.ndarray, np.ndarray]:
    if vertices is None or len(vertices) == 0:
        raise PhysicsError(f"body '{name}' has neither a size nor vertices to take one from")
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


@dataclass
class _Geometry:
    """A body's collision geometry (body frame, scale applied) and its uniform-density mass properties."""

    shape: str
    centre: np.ndarray  # sphere/box centre
    radius: float = 0.0
    half_extents: np.ndarray | None = None
    vertices: np.ndarray | None = None  # mesh / hull
    faces: np.ndarray | None = None  # mesh (static, concave)
    parts: list[np.ndarray] | None = None
    com: np.ndarray | None = None
    inertia: np.ndarray | None = None  # (3, 3) about com, per kg


def _hull(points: np.ndarray, name: str) -> trimesh.Trimesh:
    try:
        hull = trimesh.Trimesh(*convex_hull_mesh(points), process=False)
    except QhullError:
        raise PhysicsError(f"body '{name}': its points are flat or too few, so they enclose no volume") from None
    if hull.volume <= 0:
        raise PhysicsError(f"body '{name}': its points enclose no volume")
    return hull


def _mass_properties(hulls: list[trimesh.Trimesh]) -> tuple[np.ndarray, np.ndarray]:
    """(centre of mass, inertia per kg about it) of the union of convex pieces at uniform density."""
    volumes = np.array([h.volume for h in hulls])
    com = np.sum([v * h.center_mass for v, h in zip(volumes, hulls)], axis=0) / volumes.sum()
    inertia = np.zeros((3, 3))
    for v, h in zip(volumes, hulls):
        h.density = 1.0 / volumes.sum()  # total mass 1 kg
        d = h.center_mass - com
        inertia += h.moment_inertia + (v / volumes.sum()) * (d @ d * np.eye(3) - np.outer(d, d))
    return com, inertia


def _geometry(body: Body, scale: np.ndarray) -> _Geometry:
    name = body.name
    verts = None if body.vertices is None else np.asarray(body.vertices, dtype=np.float64).reshape(-1, 3) * scale
    if body.shape == "sphere":
        if body.radius_m is not None:
            centre, radius = np.zeros(3), float(body.radius_m) * float(np.abs(scale).max())
        else:
            centre, half = _bounds_centre_half(verts, name)
            radius = float(half.max())
        if radius <= 0:
            raise PhysicsError(f"body '{name}': sphere radius must be positive")
        return _Geometry("sphere", centre, radius=radius, com=centre, inertia=0.4 * radius ** 2 * np.eye(3))
    if body.shape == "box":
        if body.half_extents_m is not None:
            centre, half = np.zeros(3), np.abs(np.asarray(body.half_extents_m, dtype=np.float64) * scale)
        else:
            centre, half = _bounds_centre_half(verts, name)
        if np.any(half <= 0):
            raise PhysicsError(f"body '{name}': box extents must be positive")
        size2 = (2.0 * half) ** 2
        inertia = np.diag([size2[1] + size2[2], size2[0] + size2[2], size2[0] + size2[1]]) / 12.0
        return _Geometry("box", centre, half_extents=half, com=centre, inertia=inertia)
    if body.shape == "convex_parts":
        if not body.parts:
            raise PhysicsError(f"body '{name}' has no convex parts")
        hulls = [_hull(np.asarray(p, dtype=np.float64).reshape(-1, 3) * scale, name) for p in body.parts]
        com, inertia = _mass_properties(hulls)
        return _Geometry("convex_parts", com, parts=[np.asarray(h.vertices) for h in hulls], com=com, inertia=inertia)
    if verts is None or len(verts) < 4:
        raise PhysicsError(f"body '{name}' ({body.shape}) needs at least 4 vertices")
    if body.shape == "mesh" and body.kind == "passive":
        if body.faces is None or len(body.faces) == 0:
            raise PhysicsError(f"body '{name}' (mesh) has no faces")
        return _Geometry("mesh", np.zeros(3), vertices=verts, faces=np.asarray(body.faces, dtype=np.int64))
    hull = _hull(verts, name)
    com, inertia = _mass_properties([hull])
    return _Geometry("convex_hull", com, vertices=np.asarray(hull.vertices), com=com, inertia=inertia)


def _write_parts_obj(path: Path, parts: list[np.ndarray]) -> None:
    """One OBJ object per convex part: pybullet loads such a file as a compound of convex hulls."""
    lines, base = [], 1
    for k, part in enumerate(parts):
        hull = trimesh.Trimesh(*convex_hull_mesh(part), process=False)
        lines.append(f"o part{k}")
        lines.extend(f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in hull.vertices)
        lines.extend(f"f {a + base} {b + base} {c + base}" for a, b, c in hull.faces)
        base += len(hull.vertices)
    path.write_text("\n".join(lines) + "\n")


def _collision_shape(p, client: int, geom: _Geometry, obj_path: Path) -> int:
    if geom.shape == "sphere":
        return p.createCollisionShape(p.GEOM_SPHERE, radius=geom.radius, collisionFramePosition=geom.centre.tolist(),
                                      physicsClientId=client)
    if geom.shape == "box":
        return p.createCollisionShape(p.GEOM_BOX, halfExtents=geom.half_extents.tolist(),
                                      collisionFramePosition=geom.centre.tolist(), physicsClientId=client)
    if geom.shape == "mesh":
        return p.createCollisionShape(p.GEOM_MESH, vertices=geom.vertices.tolist(),
                                      indices=geom.faces.reshape(-1).tolist(), flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
                                      physicsClientId=client)
    if geom.shape == "convex_hull":
        return p.createCollisionShape(p.GEOM_MESH, vertices=geom.vertices.tolist(),
                                      flags=p.URDF_INITIALIZE_SAT_FEATURES, physicsClientId=client)
    _write_parts_obj(obj_path, geom.parts)
    return p.createCollisionShape(p.GEOM_MESH, fileName=str(obj_path), flags=p.URDF_INITIALIZE_SAT_FEATURES,
                                  physicsClientId=client)


def _validate(bodies: list[Body]) -> None:
    names = [b.name for b in bodies]
    if len(set(names)) != len(names):
        raise PhysicsError("two rigid bodies share a name; names must be unique")
    for b in bodies:
        if b.kind not in ("passive", "active"):
            raise PhysicsError(f"body '{b.name}': kind must be 'passive' or 'active', not '{b.kind}'")
        if b.shape not in SHAPES:
            raise PhysicsError(f"body '{b.name}': shape must be one of {', '.join(SHAPES)}, not '{b.shape}'")
        if b.kind == "active" and not (np.isfinite(b.mass_kg) and b.mass_kg > 0):
            raise PhysicsError(f"active body '{b.name}' has mass {b.mass_kg} kg; give it a positive mass")


def simulate(bodies: list[Body], gravity_world, fps: float, frame_start: int, frame_end: int, substeps: int | None = None,
             solver_iterations: int = 50, progress: ProgressFn = no_progress,
             should_cancel: CancelFn = never_cancel) -> dict[str, np.ndarray]:
    """Simulate from each body's `world_from_body` at `frame_start` to `frame_end` (inclusive).

    Returns name -> (frames, 4, 4) world_from_body per frame for every active body, in the same form as the
    input (scale included), the first frame being the initial pose. substeps: physics steps per frame
    (None: STEP_HZ / fps).
    """
    if not available():
        raise PhysicsError("pybullet is not installed for this platform; use Blender's rigid body bake instead")
    if frame_end < frame_start:
        raise PhysicsError(f"the frame range {frame_start}–{frame_end} is empty")
    if not fps > 0:
        raise PhysicsError("fps must be positive")
    substeps = int(np.ceil(STEP_HZ / fps)) if substeps is None else int(substeps)
    if substeps < 1:
        raise PhysicsError("substeps must be positive")
    gravity = np.asarray(gravity_world, dtype=np.float64).reshape(3)
    _validate(bodies)
    p = _pybullet()
    frames = frame_end - frame_start + 1
    client = p.connect(p.DIRECT)
    try:
        p.setGravity(*gravity.tolist(), physicsClientId=client)
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / (fps * substeps), numSubSteps=1,
                                    numSolverIterations=int(solver_iterations), deterministicOverlappingPairs=1,
                                    physicsClientId=client)
        active = []  # (name, pybullet id, link_from_com, scale)
        with tempfile.TemporaryDirectory(prefix="arscene_physics_") as tmp:
            for k, body in enumerate(bodies):
                check_cancel(should_cancel)
                rigid, scale = split_scale(body.world_from_body, body.name)
                geom = _geometry(body, scale)
                shape = _collision_shape(p, client, geom, Path(tmp) / f"body{k}.obj")
                if shape < 0:
                    raise PhysicsError(f"body '{body.name}': pybullet could not build its collision shape")
                link_from_com = np.eye(4)
                mass = 0.0
                if body.kind == "active":
                    moments, axes = np.linalg.eigh(geom.inertia * body.mass_kg)
                    if np.linalg.det(axes) < 0:
                        axes[:, 0] = -axes[:, 0]
                    link_from_com[:3, :3], link_from_com[:3, 3] = axes, geom.com
                    mass = float(body.mass_kg)
                uid = p.createMultiBody(mass, shape, basePosition=rigid[:3, 3].tolist(),
                                        baseOrientation=_quat_xyzw(rigid[:3, :3]),
                                        baseInertialFramePosition=link_from_com[:3, 3].tolist(),
                                        baseInertialFrameOrientation=_quat_xyzw(link_from_com[:3, :3]),
                                        physicsClientId=client)
                # No linear damping (Bullet's default 0.04 slows free fall visibly against the footage).
                dynamics = {"lateralFriction": float(body.friction), "restitution": float(body.restitution),
                            "linearDamping": 0.0}
                if body.kind == "active":
                    dynamics["localInertiaDiagonal"] = np.maximum(moments, 1e-12).tolist()
                p.changeDynamics(uid, -1, physicsClientId=client, **dynamics)
                if body.kind == "active":
                    active.append((body.name, uid, np.linalg.inv(link_from_com), np.diag([*scale, 1.0])))
        out = {name: np.empty((frames, 4, 4)) for name, *_ in active}

        def record(frame: int) -> None:
            for name, uid, com_from_link, scale4 in active:
                pos, quat = p.getBasePositionAndOrientation(uid, physicsClientId=client)
                out[name][frame] = _matrix(pos, quat) @ com_from_link @ scale4

        record(0)
        for frame in range(1, frames):
            check_cancel(should_cancel)
            for _ in range(substeps):
                p.stepSimulation(physicsClientId=client)
            record(frame)
            progress(frame / max(frames - 1, 1), f"simulating frame {frame_start + frame} of {frame_end}")
    finally:
        p.disconnect(physicsClientId=client)
    return out
