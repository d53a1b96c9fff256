"""Add-on preferences: gallery folders, cache folder, proxy resolution, worker threads."""
from __future__ import annotations

import bpy


def package_name() -> str:
    """The extension's module name (`bl_ext.<repo>.ar_scene_author`)."""
    return __package__.rpartition(".")[0]


class ARSceneGalleryFolder(bpy.types.PropertyGroup):
    path: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH",
                                   description="A scan gallery folder (holds gallery.json)")


class ARScenePreferences(bpy.types.AddonPreferences):
    bl_idname = package_name()

    galleries: bpy.props.CollectionProperty(type=ARSceneGalleryFolder,
                                            description="Scan gallery folders searched when fitting objects")
    cache_dir: bpy.props.StringProperty(
        name="Cache Folder", subtype="DIR_PATH", default="",
        description="Where frames, tracks and reconstructions are cached; empty uses the extension's user folder")
    proxy_max_side: bpy.props.IntProperty(
        name="Proxy Resolution", default=960, min=240, max=4096,
        description="Track on frames downscaled so their longer side is at most this many pixels")
    worker_threads: bpy.props.IntProperty(
        name="Worker Threads", default=0, min=0, max=64,
        description="Threads for OpenCV and the solver; 0 uses every core")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "cache_dir")
        layout.prop(self, "proxy_max_side")
        layout.prop(self, "worker_threads")
        row = layout.row()
        row.label(text="Gallery folders (the first is used when a scene names none):")
        row.operator("ar_scene.prefs_gallery_add", text="", icon="ADD")
        for i, item in enumerate(self.galleries):
            row = layout.row(align=True)
            row.prop(item, "path", text="")
            row.operator("ar_scene.prefs_gallery_remove", text="", icon="X").index = i


class AR_SCENE_OT_prefs_gallery_add(bpy.types.Operator):
    """Add a gallery folder to the preferences"""

    bl_idname = "ar_scene.prefs_gallery_add"
    bl_label = "Add Gallery Folder"

    def execute(self, context):
        get(context).galleries.add()
        return {"FINISHED"}


class AR_SCENE_OT_prefs_gallery_remove(bpy.types.Operator):
    """Remove this gallery folder from the preferences (the folder itself is kept)"""

    bl_idname = "ar_scene.prefs_gallery_remove"
    bl_label = "Remove Gallery Folder"

    index: bpy.props.IntProperty(name="Index", description="Which gallery folder entry to remove")

    def execute(self, context):
        get(context).galleries.remove(self.index)
        return {"FINISHED"}


def get(context=None) -> ARScenePreferences | None:
    context = context or bpy.context
    addon = context.preferences.addons.get(package_name())
    return addon.preferences if addon else None


CLASSES = (ARSceneGalleryFolder, ARScenePreferences, AR_SCENE_OT_prefs_gallery_add, AR_SCENE_OT_prefs_gallery_remove)
