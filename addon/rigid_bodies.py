"""Rigid-body proxies in Blender's rigid body world, and the simulation that animates virtual objects.

Real surfaces and fitted objects are passive bodies (plane slabs; the gallery's convex parts);
the user's virtual objects are active. With pybullet (`core.physics`), the simulation runs in
core and is baked to keyframes — deterministic and headless; the virtual objects' rigid bodies
are then marked Animated so Blender follows the keys. Without pybullet, Blender's own rigid
body world is baked instead.
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
import trimesh

from ..core import physics
from ..core.occluders import plane_basis, plane_occluder
from ..core.progress import ProgressFn, no_progress
from . import scene_writer
from .virtual import virtual_objects

GRAVITY_M_S2 = 9.81
SUPPORT_LABELS = {"floor", "table"}
#: The floor runs on past what the cameras measured of it: its physics slab is the outline's bounding
#: rectangle grown by this much (scene units, metres once scaled), so what rolls off a table or an object, or
#: drops where the sparse cloud held no floor point, still lands on it.
FLOOR_MARGIN = 3.0


def _add_rigid_body(obj: bpy.types.Object, kind: str, shape: str) -> None:
    if obj.rigid_body is None:
        with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj]):
            bpy.ops.rigidbody.object_add(type=kind)
    obj.rigid_body.type = kind
    obj.rigid_body.collision_shape = shape
    obj.rigid_body.friction = 0.6
    obj.rigid_body.restitution = 0.0


def ensure_world(scene: bpy.types.Scene) -> bpy.types.RigidBodyWorld:
    if scene.rigidbody_world is None:
        with bpy.context.temp_override(scene=scene):
            bpy.ops.rigidbody.world_add()
    world = scene.rigidbody_world
    world.point_cache.frame_start = scene.frame_start
    world.point_cache.frame_end = scene.frame_end
    return world


def _proxy_parts(gallery, entry) -> list[np.ndarray]:
    return [np.asarray(trimesh.load(str(Path(gallery.root) / p), force="mesh", process=False).vertices)
            for p in entry.paths("proxy")]


def build_passive_proxies(scene: bpy.types.Scene, planes: list, objects: list, gallery,
                          occluders: list = ()) -> list[physics.Body]:
    """Passive proxies in the "AR Physics" collection (hidden in renders); returns them as core bodies.

    Support planes become slabs, fitted objects their gallery entry's convex parts, and unknown objects
    (`occluders` of kind "unknown") their closed occluder mesh, so virtual things land on them too."""
    coll = scene_writer.generated_collection(scene, "physics")
    scene_writer.clear_generated(coll)
    ensure_world(scene)
    bodies = []
    for i, plane in enumerate(planes):
        if plane.label not in SUPPORT_LABELS:
            continue
        outline = _grown_rectangle(plane.polygon, plane.normal, FLOOR_MARGIN) if plane.label == "floor" else plane.polygon
        slab = plane_occluder(outline, plane.normal, thickness_m=0.05, name=f"support {i}")
        obj = scene_writer.new_object(f"AR Physics {plane.label} {i}",
                                       scene_writer.mesh_from_arrays(f"AR Physics {i}", slab.vertices, slab.faces), coll)
        _add_rigid_body(obj, "PASSIVE", "MESH")
        bodies.append(physics.Body(obj.name, "passive", "mesh", np.eye(4), slab.vertices, slab.faces))
    for fit in objects:
        if fit.gallery_id is None or gallery is None:
            continue
        entry = gallery.get(fit.gallery_id)
        parts = _proxy_parts(gallery, entry)
        for k, part in enumerate(parts):
            hull = trimesh.convex.convex_hull(part)
            obj = scene_writer.new_object(f"AR Physics {entry.name} {k}",
                                           scene_writer.mesh_from_arrays(f"AR Physics {entry.name} {k}",
                                                                         hull.vertices, hull.faces), coll)
            obj.matrix_world = scene_writer.to_matrix(fit.world_from_object)
            _add_rigid_body(obj, "PASSIVE", "CONVEX_HULL")
        bodies.append(physics.Body(f"AR Physics {entry.name}", "passive", "convex_parts",
                                   np.asarray(fit.world_from_object, dtype=np.float64), parts=parts))
    for occ in occluders:
        if occ.kind != "unknown":
            continue
        obj = scene_writer.new_object(f"AR Physics {occ.name}",
                                       scene_writer.mesh_from_arrays(f"AR Physics {occ.name}", occ.vertices,
                                                                     occ.faces), coll)
        _add_rigid_body(obj, "PASSIVE", "MESH")
        bodies.append(physics.Body(obj.name, "passive", "mesh", np.eye(4), occ.vertices, occ.faces))
    for obj in coll.objects:
        obj.hide_render = True
        obj.display_type = "WIRE"
    return bodies


def _grown_rectangle(polygon: np.ndarray, normal: np.ndarray, margin: float) -> np.ndarray:
    """The polygon's bounding rectangle in its plane, grown by margin on every side (counter-clockwise about normal)."""
    basis = plane_basis(normal)
    uv = np.asarray(polygon, dtype=np.float64) @ basis.T
    lo, hi = uv.min(axis=0) - margin, uv.max(axis=0) + margin
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    return corners @ basis + n * float(np.mean(np.asarray(polygon) @ n))


def _active_body(obj: bpy.types.Object) -> physics.Body:
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(depsgraph).to_mesh()
    verts = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", verts)
    obj.evaluated_get(depsgraph).to_mesh_clear()
    return physics.Body(obj.name, "active", "convex_hull", np.array(obj.matrix_world), verts.reshape(-1, 3),
                        mass_kg=0.5)


def simulate(scene: bpy.types.Scene, passive: list[physics.Body], progress: ProgressFn = no_progress) -> str:
    """Animate the virtual objects falling onto the real scene; returns the engine used."""
    actives = virtual_objects(scene)
    for obj in actives:
        _add_rigid_body(obj, "ACTIVE", "CONVEX_HULL")
    world = ensure_world(scene)
    fps = scene.render.fps / scene.render.fps_base
    if not physics.available():
        with bpy.context.temp_override(scene=scene, point_cache=world.point_cache):
            bpy.ops.ptcache.bake(bake=True)
        return "blender"
    current = scene.frame_current
    if current != scene.frame_start:  # an earlier simulation's keys have moved the objects since the start
        scene.frame_set(scene.frame_start)
    bodies = passive + [_active_body(o) for o in actives]
    scene.frame_set(current)
    tracks = physics.simulate(bodies, (0.0, 0.0, -GRAVITY_M_S2), fps, scene.frame_start, scene.frame_end,
                              progress=progress)
    for obj in actives:
        obj.animation_data_clear()
        obj.rotation_mode = "QUATERNION"
        for frame, pose in enumerate(tracks[obj.name], start=scene.frame_start):
            obj.matrix_world = scene_writer.to_matrix(pose)
            obj.keyframe_insert("location", frame=frame)
            obj.keyframe_insert("rotation_quaternion", frame=frame)
        obj.rigid_body.kinematic = True  # Blender follows the pybullet keys; untick to re-simulate in Blender
    return "pybullet"
