"""Ground-truth clip generator: a procedural room, a table and YCB scans rendered by Cycles.

`motion` and `layout` are pure numpy/trimesh (camera paths, geometry, resting poses);
`materials` and `blender_scene` build and render the scene through bpy.
"""
