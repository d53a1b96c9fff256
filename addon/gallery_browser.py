"""The gallery browser: entries as a UIList with thumbnail previews."""
from __future__ import annotations

from pathlib import Path

import bpy
import bpy.utils.previews

from ..core.gallery import Gallery

_previews = None


class ARSceneGalleryItem(bpy.types.PropertyGroup):
    entry_id: bpy.props.StringProperty(name="Id", description="The entry's id in gallery.json")
    label: bpy.props.StringProperty(name="Name", description="The entry's display name")
    info: bpy.props.StringProperty(name="Info", description="Size, triangles and proxy")
    thumbnail: bpy.props.StringProperty(name="Thumbnail", subtype="FILE_PATH", description="thumbnail.png")


class AR_SCENE_UL_gallery(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        icon_id = icon_for(item.thumbnail)
        row = layout.row()
        if icon_id:
            row.label(text=item.label, icon_value=icon_id)
        else:
            row.label(text=item.label, icon="MESH_DATA")
        row.label(text=item.info)


def icon_for(path: str) -> int:
    if _previews is None or not path or not Path(path).is_file():
        return 0
    if path not in _previews:
        _previews.load(path, path, "IMAGE")
    return _previews[path].icon_id


def refresh(scene: bpy.types.Scene) -> None:
    """Re-read the scene's gallery folder into `Scene.ar_scene_gallery`."""
    items = scene.ar_scene_gallery
    items.clear()
    folder = bpy.path.abspath(scene.ar_scene.gallery_dir)
    if not folder or not (Path(folder) / "gallery.json").is_file():
        return
    gallery = Gallery.open(folder)
    for entry in gallery.entries:
        item = items.add()
        item.entry_id, item.label = entry.id, entry.name
        dims = " × ".join(f"{e * 100:.1f}" for e in entry.extents_m) + " cm" if entry.extents_m else ""
        item.info = dims
        thumbs = entry.paths("thumbnail")
        item.thumbnail = str(Path(folder) / thumbs[0]) if thumbs else ""


CLASSES = (ARSceneGalleryItem, AR_SCENE_UL_gallery)


def register_extra() -> None:
    global _previews
    _previews = bpy.utils.previews.new()
    bpy.types.Scene.ar_scene_gallery = bpy.props.CollectionProperty(type=ARSceneGalleryItem)
    bpy.types.Scene.ar_scene_gallery_index = bpy.props.IntProperty(name="Gallery Entry", default=0,
                                                                   description="The selected gallery entry")


def unregister_extra() -> None:
    global _previews
    del bpy.types.Scene.ar_scene_gallery_index
    del bpy.types.Scene.ar_scene_gallery
    if _previews is not None:
        bpy.utils.previews.remove(_previews)
        _previews = None
