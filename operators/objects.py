"""Fix fitted objects by hand: re-verify a nudged pose, or fit another gallery entry to the same points."""
from __future__ import annotations

import bpy
import numpy as np

from ..addon import jobs, scene_writer, session
from ..core.fit_check import check_pose
from ..core.fitting import FitOptions, fit_gallery


def _fitted(context):
    obj = context.active_object
    return obj if obj is not None and "ar_gallery_id" in obj and "ar_object_index" in obj else None


def _poll_fitted(cls, context) -> bool:
    if _fitted(context) is None:
        cls.poll_message_set("Select a fitted gallery object (in 'AR Objects')")
        return False
    if session.get(context.scene) is None:
        cls.poll_message_set("Run Fit Gallery in this session first")
        return False
    return True


class AR_SCENE_OT_verify_object(bpy.types.Operator):
    """Re-score the active fitted object at its current (hand-nudged) pose against its points"""

    bl_idname = "ar_scene.verify_object"
    bl_label = "Verify Pose"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _poll_fitted(cls, context)

    def execute(self, context):
        obj = _fitted(context)
        result = session.get(context.scene)
        fit = result.objects[obj["ar_object_index"]]
        model = result.gallery.load_model(obj["ar_gallery_id"])
        points = result.reconstruction.points_xyz[fit.point_indices]
        check = check_pose(model, np.array(obj.matrix_world), points)
        obj["ar_score"], obj["ar_inlier_ratio"] = check.score, check.inlier_ratio
        obj["ar_residual_m"] = check.residual_m or 0.0
        fit.world_from_object = np.array(obj.matrix_world)
        fit.score, fit.inlier_ratio, fit.residual_m = check.score, check.inlier_ratio, check.residual_m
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
        index = obj["ar_object_index"]
        old = result.objects[index]
        rec = result.reconstruction
        fits = fit_gallery(rec.points_xyz[old.point_indices], result.planes, result.gallery, scale_known=True,
                           options=FitOptions(entries=[self.entry]))
        fits = [f for f in fits if f.gallery_id == self.entry]
        if not fits:
            self.report({"WARNING"}, f"{self.entry} does not fit these points; the object is unchanged")
            return {"CANCELLED"}
        new = max(fits, key=lambda f: f.score)
        new.point_indices = old.point_indices[new.point_indices]
        result.objects[index] = new
        scene_writer.write_fitted_objects(context.scene, result.objects, result.gallery)
        jobs.apply_to_scene(context.scene, result)
        self.report({"INFO"}, f"{self.entry}: score {new.score:.2f}")
        return {"FINISHED"}

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)


CLASSES = (AR_SCENE_OT_verify_object, AR_SCENE_OT_refit_object)
