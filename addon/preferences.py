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
        layout.label(text="Gallery folders:")
        for item in self.galleries:
            layout.prop(item, "path", text="")


def get(context=None) -> ARScenePreferences | None:
    context = context or bpy.context
    addon = context.preferences.addons.get(package_name())
    return addon.preferences if addon else None


CLASSES = (ARSceneGalleryFolder, ARScenePreferences)
