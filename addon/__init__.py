"""Blender side: registration, preferences, scene properties, and the only code that turns
core results into Blender data (`scene_writer`)."""
