"""Gallery authoring from Blender: add selected mesh objects to a scan gallery; browse it."""
from __future__ import annotations

import bpy
import numpy as np

from ..addon import gallery_browser
from ..core.errors import ARSceneError, GalleryEntryExistsError, GallerySizeError
from ..core.gallery import Gallery


def evaluated_mesh_arrays(obj: bpy.types.Object, depsgraph) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the object with its modifiers and object scale applied (not its location/rotation)."""
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        co = np.zeros(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", co)
        tris = np.zeros(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", tris)
    finally:
        evaluated.to_mesh_clear()
    scale = np.array(obj.matrix_world.to_scale())
    return co.reshape(-1, 3) * scale, tris.reshape(-1, 3)


class AR_SCENE_OT_gallery_add(bpy.types.Operator):
    """Add the selected mesh objects to the scan gallery (modifiers and object scale applied)"""

    bl_idname = "ar_scene.gallery_add"
    bl_label = "Add to Gallery"
    bl_options = {"REGISTER"}

    gallery_dir: bpy.props.StringProperty(name="Gallery", subtype="DIR_PATH",
                                          description="Gallery folder; empty uses the scene's gallery")
    name: bpy.props.StringProperty(name="Name", description="Display name; empty uses the object's name")
    size_m: bpy.props.FloatProperty(name="Real Size", default=0.0, min=0.0, unit="LENGTH",
                                    description="Real largest extent; 0 keeps the size as modelled "
                                                "(in the scene's units)")
    up: bpy.props.EnumProperty(name="Up Axis", default="Z", description="Which axis of the object points up",
                               items=[(a, a, f"{a} is up") for a in ("Z", "Y", "X", "-Z", "-Y", "-X")])
    symmetry: bpy.props.StringProperty(name="Symmetry", default="none",
                                       description="none, n-fold:AXIS:N (e.g. n-fold:Z:4) or rotational:AXIS; "
                                                   "AXIS is X, Y, Z or a direction x/y/z")
    replace: bpy.props.BoolProperty(name="Replace", default=False, description="Rebuild entries that already exist")

    @classmethod
    def poll(cls, context):
        if not any(o.type == "MESH" for o in context.selected_objects):
            cls.poll_message_set("Select one or more mesh objects")
            return False
        return True

    def execute(self, context):
        folder = bpy.path.abspath(self.gallery_dir or context.scene.ar_scene.gallery_dir)
        if not folder:
            self.report({"ERROR"}, "Choose a gallery folder")
            return {"CANCELLED"}
        meshes = [o for o in context.selected_objects if o.type == "MESH"]
        if self.name and len(meshes) > 1:
            self.report({"ERROR"}, "A name can only be given when one object is selected")
            return {"CANCELLED"}
        depsgraph = context.evaluated_depsgraph_get()
        metres = context.scene.unit_settings.scale_length  # per Blender unit: a scene in mm has 0.001
        added = []
        try:
            gallery = Gallery.open_or_create(folder)
            for obj in meshes:
                vertices, faces = evaluated_mesh_arrays(obj, depsgraph)
                entry = gallery.add_mesh(vertices * metres, faces, self.name or obj.name,
                                         size_m=self.size_m * metres or None, up=self.up, symmetry=self.symmetry,
                                         replace=self.replace,
                                         source_label=f"{bpy.path.basename(bpy.data.filepath) or 'blend'}:{obj.name}")
                added.append(entry.id)
        except GallerySizeError as exc:  # core's message names the command line's options
            self.report({"ERROR"}, f"{obj.name} is {exc.size_m:.3g} m across at the scene's Unit Scale ({metres:g}), "
                                   "not a plausible object size: set Real Size to its real largest extent, "
                                   "or correct the Unit Scale")
            return {"CANCELLED"}
        except GalleryEntryExistsError as exc:  # core's message names the command line's options too
            self.report({"ERROR"}, f"The gallery already has an entry {exc.entry_id!r} ({exc.name}): tick Replace to "
                                   "rebuild it, or give another Name")
            return {"CANCELLED"}
        except ARSceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        context.scene.ar_scene.gallery_dir = folder
        gallery_browser.refresh(context.scene)
        self.report({"INFO"}, f"Added {', '.join(added)} to {folder}")
        return {"FINISHED"}

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)


class AR_SCENE_OT_gallery_refresh(bpy.types.Operator):
    """Reload the gallery's entries and thumbnails"""

    bl_idname = "ar_scene.gallery_refresh"
    bl_label = "Refresh Gallery"

    def execute(self, context):
        try:
            gallery_browser.refresh(context.scene)
        except ARSceneError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


CLASSES = (AR_SCENE_OT_gallery_add, AR_SCENE_OT_gallery_refresh)
