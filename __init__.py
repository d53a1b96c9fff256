"""AR Scene Author: turn phone footage into an AR-ready Blender scene.

Blender loads this extension as `bl_ext.<repo>.ar_scene_author`; everything is in the
sub-packages (`addon`, `operators`, `panels`, `core`), registered from `addon.registration`.
"""


def register():
    from .addon import registration

    registration.register()


def unregister():
    from .addon import registration

    registration.unregister()
