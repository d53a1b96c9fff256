"""Fix fitted objects by hand: re-verify a nudged pose, or fit another gallery entry to the same points."""
from __future__ import annotations

import bpy
import numpy as np

from ..addon import jobs, session
from ..core.fit_check import check_pose
from ..core.fitting import refit_object


def _fitted(context):
    obj = context.active_object
    return obj if obj is not None and "ar_gallery_id" in obj and "ar_object_index" in obj else None


def _fit_of(obj, result):
    """The fit `obj` was written from, or None once a later run has replaced the fits."""
    i = int(obj["ar_object_index"])
    if result is None or not 0 <= i < len(result.objects) or result.objects[i].gallery_id != obj["ar_gallery_id"]:
        return None
    return result.objects[i]


def _make_active(context, index: int) -> None:
    """Select the rewritten object of fit `index` alone, as the artist had selected the one it replaces."""
    obj = next((o for o in context.scene.objects if o.get("ar_object_index") == index and "ar_gallery_id" in o), None)
    if obj is not None:
        for other in context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj


def _poll_fitted(cls, context) -> bool:
    obj = _fitted(context)
    if obj is None:
        cls.poll_message_set("Select a fitted gallery object (in 'AR Objects')")
        return False
    result = session.get(context.scene)
    if result is None:
        cls.poll_message_set("Run Fit Gallery in this session first")
        return False
    if _fit_of(obj, result) is None:
        cls.poll_message_set("This object is left from an earlier fit: run Fit Gallery again")
        return False
    return True


class AR_SCENE_OT_verify_object(bpy.types.Operator):
    """Re-score the active fitted object at its current (hand-nudged) pose against its points; its holdout and
    rigid body follow the pose"""

    bl_idname = "ar_scene.verify_object"
    bl_label = "Verify Pose"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _poll_fitted(cls, context)

    def execute(self, context):
        obj = _fitted(context)
        result = session.get(context.scene)
        fit = _fit_of(obj, result)
        model = result.gallery.load_model(obj["ar_gallery_id"])
        points = result.reconstruction.points_xyz[fit.point_indices]
        check = check_pose(model, np.array(obj.matrix_world), points)
        fit.world_from_object = np.array(obj.matrix_world)
        fit.score, fit.inlier_ratio, fit.residual_m = check.score, check.inlier_ratio, check.residual_m
        index = int(obj["ar_object_index"])
        jobs.apply_edited_objects(context.scene, result, session.options_from_scene(context.scene))
        _make_active(context, index)
        self.report({"INFO"}, f"score {check.score:.2f}, {check.inlier_ratio:.0%} of points on the surface")
        return {"FINISHED"}


def _entries(self, context):
    result = session.get(context.scene)
    if result is None or result.gallery is None:
        return [("NONE", "No gallery", "")]
    return [(e.id, e.name, f"Fit {e.name} to this object's points") for e in result.gallery.entries]


class AR_SCENE_OT_refit_object(bpy.types.Operator):
    """Fit another gallery entry to the active fitted object's points"""

    bl_idname = "ar_scene.refit_object"
    bl_label = "Fit Another Entry"
    bl_options = {"REGISTER", "UNDO"}

    entry: bpy.props.EnumProperty(name="Entry", items=_entries, description="The gallery entry to fit instead")

    @classmethod
    def poll(cls, context):
        return _poll_fitted(cls, context)

    def execute(self, context):
        obj = _fitted(context)
        result = session.get(context.scene)
        index = int(obj["ar_object_index"])
        new = refit_object(result.reconstruction.points_xyz, result.planes, result.gallery,
                           _fit_of(obj, result).point_indices, self.entry)
        if new is None:
            self.report({"WARNING"}, f"{self.entry} does not fit these points; the object is unchanged")
            return {"CANCELLED"}
        result.objects[index] = new
        jobs.apply_edited_objects(context.scene, result, session.options_from_scene(context.scene))
        _make_active(context, index)
        self.report({"INFO"}, f"{self.entry}: score {new.score:.2f}")
        return {"FINISHED"}

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)


CLASSES = (AR_SCENE_OT_verify_object, AR_SCENE_OT_refit_object)
