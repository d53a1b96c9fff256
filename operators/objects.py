"""Fix fitted objects by hand: re-verify a nudged pose, or fit another gallery entry to the same points."""
from __future__ import annotations

from dataclasses import replace

import bpy
import numpy as np

from ..addon import jobs, session
from ..core.fit_check import check_pose
from ..core.fitting import FitOptions, fit_gallery


def _fitted(context):
    obj = context.active_object
    return obj if obj is not None and "ar_gallery_id" in obj and "ar_object_index" in obj else None


def _fit_of(obj, result):
    """The fit `obj` was written from, or None once a later run has replaced the fits."""
    i = int(obj["ar_object_index"])
    if result is None or not 0 <= i < len(result.objects) or result.objects[i].gallery_id != obj["ar_gallery_id"]:
        return None
    return result.objects[i]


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
        fit = _fit_of(obj, result)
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


def _object_with_planes(points_xyz: np.ndarray, object_indices: np.ndarray, planes: list):
    """The object's points followed by every plane's inliers, and the planes with their inliers indexed into
    that array: the fit finds the object's support (and what lies on no plane) from the planes' own points,
    which index the whole cloud, not the object's share of it."""
    chunks, moved, start = [points_xyz[object_indices]], [], len(object_indices)
    for plane in planes:
        inliers = np.asarray(plane.inlier_indices, dtype=np.int64)
        chunks.append(points_xyz[inliers])
        moved.append(replace(plane, inlier_indices=np.arange(start, start + len(inliers))))
        start += len(inliers)
    return np.concatenate(chunks), moved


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
        old = _fit_of(obj, result)
        points, planes = _object_with_planes(result.reconstruction.points_xyz, old.point_indices, result.planes)
        fits = fit_gallery(points, planes, result.gallery, scale_known=True, options=FitOptions(entries=[self.entry]))
        fits = [f for f in fits if f.gallery_id == self.entry]
        if not fits:
            self.report({"WARNING"}, f"{self.entry} does not fit these points; the object is unchanged")
            return {"CANCELLED"}
        new = max(fits, key=lambda f: f.score)
        own = new.point_indices[new.point_indices < len(old.point_indices)]
        new.point_indices = old.point_indices[own]
        result.objects[index] = new
        jobs.apply_to_scene(context.scene, result)  # rewrites the fitted objects with the rest
        self.report({"INFO"}, f"{self.entry}: score {new.score:.2f}")
        return {"FINISHED"}

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)


CLASSES = (AR_SCENE_OT_verify_object, AR_SCENE_OT_refit_object)
