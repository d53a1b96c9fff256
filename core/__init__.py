"""Pure-Python core of AR Scene Author: footage → reconstruction → planes → fits → occluders.

Nothing in this package imports Blender (bpy, mathutils, bmesh); a test enforces it.
Functions take numpy arrays and plain dataclasses, and `progress`/`should_cancel`
callbacks (see `core.progress`).
"""
