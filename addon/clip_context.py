"""Run `bpy.ops.clip.*` operators without a user-opened Clip Editor (also headless).

Blender's tracking RNA cannot delete tracks, and many clip operators need a Clip Editor
context: we borrow the first area of a window, switch it to the Clip Editor for the call,
and put it back.
"""
from __future__ import annotations

import contextlib

import bpy


@contextlib.contextmanager
def clip_editor(clip: bpy.types.MovieClip):
    """Yield with `bpy.context` overridden to a Clip Editor showing `clip`."""
    window = bpy.context.window or bpy.context.window_manager.windows[0]
    area = next((a for a in window.screen.areas if a.type == "CLIP_EDITOR"), None)
    borrowed = area is None
    if borrowed:
        area = window.screen.areas[0]
        old_type, old_ui_type = area.type, area.ui_type
        area.type = "CLIP_EDITOR"
    space = area.spaces.active
    old_clip = space.clip
    space.clip = clip
    region = next(r for r in area.regions if r.type == "WINDOW")
    try:
        with bpy.context.temp_override(window=window, area=area, region=region, space_data=space,
                                       edit_movieclip=clip):
            yield
    finally:
        space.clip = old_clip
        if borrowed:
            area.type = old_type
            area.ui_type = old_ui_type


def delete_tracks(clip: bpy.types.MovieClip, names: set[str]) -> None:
    """Delete the camera-object tracks called `names`; every other track keeps its selection."""
    tracks = clip.tracking.tracks
    if not any(t.name in names for t in tracks):
        return
    selection = {t.name: t.select for t in tracks}
    for t in tracks:
        t.select = t.name in names
    with clip_editor(clip):
        bpy.ops.clip.delete_track(confirm=False)
    for t in clip.tracking.tracks:
        t.select = selection.get(t.name, False)
