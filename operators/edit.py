"""Direct manipulation: set the floor or the scale from selected points, place objects on planes."""
from __future__ import annotations

import bpy
import numpy as np

from ..addon import jobs, scene_writer, session, user_edits
from ..core.errors import ARSceneError
from ..core.fitting import refit_object
from ..core.planes import fit_plane


def _points_object(scene):
    coll = scene_writer.generated_collection(scene, "tracking")
    return next((o for o in coll.objects if scene_writer.generated_kind(o) == "points"), None)


def selected_points(context) -> np.ndarray:
    """World positions of the selected vertices of the "AR Points" object (select them in Edit Mode)."""
    obj = _points_object(context.scene)
    if obj is None:
        return np.zeros((0, 3))
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    mesh = obj.data
    sel = np.zeros(len(mesh.vertices), dtype=bool)
    mesh.vertices.foreach_get("select", sel)
    co = np.zeros(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world)
    return co.reshape(-1, 3)[sel] @ m[:3, :3].T + m[:3, 3]


def oriented_result(context):
    """The scene's current result, recomputed (tracking from the cache, with the file's own Set Floor and Set
    Scale replayed) if this session has none."""
    result = session.get(context.scene)
    if result is None or result.tracked is None:
        scene = context.scene
        result = jobs.compute_steps(bpy.path.abspath(scene.ar_scene.footage_path), session.options_from_scene(scene),
                                    "occluders" if scene.ar_scene.gallery_dir else "orient")
        user_edits.replay(scene, result)
        session.put(scene, result)
    return result


def _poll_tracked(cls, context) -> bool:
    if not context.scene.ar_scene.frames_registered:
        cls.poll_message_set("Track the camera first")
        return False
    return True


class AR_SCENE_OT_set_floor(bpy.types.Operator):
    """Make the plane through the selected points (or the active AR plane) the floor at z = 0"""

    bl_idname = "ar_scene.set_floor"
    bl_label = "Set Floor"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _poll_tracked(cls, context)

    def execute(self, context):
        active = context.active_object
        if active is not None and "ar_normal" in active:
            normal, offset = np.array(active["ar_normal"]), float(active["ar_offset"])
        else:
            pts = selected_points(context)
            if len(pts) < 3:
                self.report({"ERROR"}, "Select at least 3 points of 'AR Points' in Edit Mode, or an AR plane")
                return {"CANCELLED"}
            normal, offset = fit_plane(pts)
        try:
            result = oriented_result(context)
        except ARSceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        user_edits.record_floor(context.scene, result, normal, offset)
        user_edits.replay(context.scene, result)
        if active is not None and active.mode == "EDIT":
            bpy.ops.object.mode_set(mode="OBJECT")
        jobs.apply_to_scene(context.scene, result)
        self.report({"INFO"}, "Floor set")
        return {"FINISHED"}


def _refit_at_scene_scale(result) -> list[str]:
    """Fit each fitted object's own entry again at the scene's new scale: scaled with the scene, a gallery object
    no longer has its real size. An object its entry does not fit at this scale stays as scaled (the distance may
    be wrong, and it is the artist's to say); returns their names."""
    unfit = []
    for i, obj in enumerate(result.objects):
        if obj.gallery_id is None:
            continue
        new = refit_object(result.reconstruction.points_xyz, result.planes, result.gallery, obj.point_indices,
                           obj.gallery_id)
        if new is None:
            unfit.append(result.gallery.get(obj.gallery_id).name)
        else:
            result.objects[i] = new
    return unfit


class AR_SCENE_OT_set_scale(bpy.types.Operator):
    """Scale the scene so the two selected points are the given distance apart"""

    bl_idname = "ar_scene.set_scale"
    bl_label = "Set Scale"
    bl_options = {"REGISTER", "UNDO"}

    distance_m: bpy.props.FloatProperty(name="Distance", default=0.0, min=0.0, unit="LENGTH",
                                        description="Real distance between the points; 0 uses the scene setting")

    @classmethod
    def poll(cls, context):
        return _poll_tracked(cls, context)

    def execute(self, context):
        pts = selected_points(context)
        if len(pts) != 2:
            self.report({"ERROR"}, f"Select exactly 2 points of 'AR Points' in Edit Mode ({len(pts)} selected)")
            return {"CANCELLED"}
        distance = self.distance_m or context.scene.ar_scene.scale_distance_m
        current = float(np.linalg.norm(pts[1] - pts[0]))
        if current <= 0:
            self.report({"ERROR"}, "The two points coincide")
            return {"CANCELLED"}
        try:
            result = oriented_result(context)
        except ARSceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        factor = distance / current
        user_edits.record_scale(context.scene, result, pts[0], pts[1], distance)
        user_edits.replay(context.scene, result)
        if context.active_object is not None and context.active_object.mode == "EDIT":
            bpy.ops.object.mode_set(mode="OBJECT")
        unfit = _refit_at_scene_scale(result)
        jobs.apply_edited_objects(context.scene, result, session.options_from_scene(context.scene))
        refitted = sum(o.gallery_id is not None for o in result.objects) - len(unfit)
        message = f"Scaled by {factor:.4f}" + (f"; {refitted} fitted object(s) refitted at their real size"
                                                if refitted else "")
        if unfit:
            self.report({"WARNING"}, message + f"; {', '.join(unfit)} do(es) not fit at this scale and stay scaled "
                                               "with the scene (check the distance)")
        else:
            self.report({"INFO"}, message)
        return {"FINISHED"}


class AR_SCENE_OT_place_on_plane(bpy.types.Operator):
    """Move the selected virtual objects so they rest on the nearest AR plane below them"""

    bl_idname = "ar_scene.place_on_plane"
    bl_label = "Place on Plane"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        movable = [o for o in context.selected_objects if o.type == "MESH" and not scene_writer.generated_kind(o)]
        if not movable:
            cls.poll_message_set("Select virtual (non-generated) mesh objects")
            return False
        if not any("ar_normal" in o for o in context.scene.objects):
            cls.poll_message_set("Orient the scene first: there are no AR planes")
            return False
        return True

    def execute(self, context):
        planes = [o for o in context.scene.objects if "ar_normal" in o and o.get("ar_label") in ("floor", "table")]
        planes = planes or [o for o in context.scene.objects if "ar_normal" in o]
        depsgraph = context.evaluated_depsgraph_get()
        moved = 0
        for obj in context.selected_objects:
            if obj.type != "MESH" or scene_writer.generated_kind(obj):
                continue
            mesh = obj.evaluated_get(depsgraph).to_mesh()
            co = np.zeros(len(mesh.vertices) * 3)
            mesh.vertices.foreach_get("co", co)
            obj.evaluated_get(depsgraph).to_mesh_clear()
            m = np.array(obj.matrix_world)
            world = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
            centre = world.mean(axis=0)
            best = None
            for p in planes:
                n, d = np.array(p["ar_normal"]), float(p["ar_offset"])
                height = float(centre @ n + d)  # how far above the plane the object's centre is
                if height > -0.05 and (best is None or height < best[0]):
                    best = (height, n, d)
            if best is None:
                continue
            _, n, d = best
            lift = -float(np.min(world @ n + d))
            obj.location = tuple(np.array(obj.location) + lift * n)
            moved += 1
        self.report({"INFO"}, f"Placed {moved} object(s)")
        return {"FINISHED"} if moved else {"CANCELLED"}


CLASSES = (AR_SCENE_OT_set_floor, AR_SCENE_OT_set_scale, AR_SCENE_OT_place_on_plane)
