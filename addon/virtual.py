"""Virtual content: the user's objects in the "Virtual" collection are what gets composited.

The demo's sample objects are built here procedurally (a monkey head and a ball with simple
materials), so they work in every Blender from 4.2 on without appending a version-specific .blend.
"""
from __future__ import annotations

import bmesh
import bpy
import numpy as np
from mathutils import Matrix

from .scene_writer import generated_kind, mark_generated

VIRTUAL_COLLECTION = "Virtual"


def virtual_collection(scene: bpy.types.Scene) -> bpy.types.Collection:
    """The user's "Virtual" collection (created empty if missing; never cleared by a re-run)."""
    coll = bpy.data.collections.get(VIRTUAL_COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(VIRTUAL_COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def append_virtual(scene: bpy.types.Scene, blend_path: str) -> list[bpy.types.Object]:
    """Append the objects of the "Virtual" collection of another .blend into this scene's, where they stand:
    a batch run starts from an empty file, so this is how its simulation and preview get content."""
    from pathlib import Path

    from ..core.errors import ARSceneError

    path = Path(blend_path)
    if not path.is_file():
        raise ARSceneError(f"{path}: no such .blend file (--virtual)")
    try:
        with bpy.data.libraries.load(str(path.resolve()), link=False) as (source, target):
            if VIRTUAL_COLLECTION not in source.collections:
                found = ", ".join(source.collections) or "none"
                raise ARSceneError(f"{path}: has no {VIRTUAL_COLLECTION!r} collection to append (its collections: "
                                   f"{found}); put the virtual objects in one")
            target.collections = [VIRTUAL_COLLECTION]
    except OSError as exc:  # not a .blend, or unreadable
        raise ARSceneError(f"{path}: cannot be read as a .blend file ({exc})") from exc
    appended = target.collections[0]
    objects = list(appended.all_objects)
    if appended.name == VIRTUAL_COLLECTION:  # this file had none: the appended collection is its Virtual
        virtual_collection(scene)
        return objects
    into = virtual_collection(scene)
    for obj in objects:
        into.objects.link(obj)
    bpy.data.collections.remove(appended)
    return objects


def virtual_objects(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    coll = bpy.data.collections.get(VIRTUAL_COLLECTION)
    return [o for o in coll.all_objects if o.type == "MESH"] if coll else []


def _material(name: str, rgb: tuple[float, float, float], roughness: float) -> bpy.types.Material:
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    mat.diffuse_color = (*rgb, 1.0)
    return mat


def _mesh_object(name: str, build, material: bpy.types.Material, coll) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    build(bm)
    bm.to_mesh(mesh)
    bm.free()
    for poly in mesh.polygons:
        poly.use_smooth = True
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    mark_generated(obj, "virtual_sample")
    coll.objects.link(obj)
    return obj


def add_demo_samples(scene: bpy.types.Scene, behind_point: np.ndarray, drop_point: np.ndarray,
                     size_m: float = 0.12) -> list[bpy.types.Object]:
    """A monkey head standing at `behind_point` (partly hidden by a real object) and a ball
    above `drop_point` to fall onto the table. Re-running replaces only these samples."""
    coll = virtual_collection(scene)
    for obj in list(coll.objects):
        if generated_kind(obj) == "virtual_sample":
            bpy.data.objects.remove(obj, do_unlink=True)
    monkey = _mesh_object("Sample Monkey",
                          lambda bm: bmesh.ops.create_monkey(bm, matrix=Matrix.Scale(size_m / 2, 4)),
                          _material("Sample Orange", (0.9, 0.35, 0.05), 0.35), coll)
    lowest = min(v.co.z for v in monkey.data.vertices)  # stands on the point, not through the support
    monkey.location = (float(behind_point[0]), float(behind_point[1]), float(behind_point[2]) - lowest + 0.002)
    ball = _mesh_object("Sample Ball",
                        lambda bm: bmesh.ops.create_uvsphere(bm, u_segments=32, v_segments=16, radius=size_m * 0.3),
                        _material("Sample Blue", (0.1, 0.3, 0.9), 0.2), coll)
    ball.location = (float(drop_point[0]), float(drop_point[1]), float(drop_point[2]) + 0.3)
    return [monkey, ball]
