"""Registers every module's CLASSES in one place, plus the `ar_scene` batch command."""
from __future__ import annotations

import bpy

from . import gallery_browser, preferences, properties
from ..operators import edit as op_edit, footage as op_footage, gallery as op_gallery, objects as op_objects
from ..operators import output as op_output, solve_quality as op_solve_quality, steps as op_steps
from ..panels import main as panel_main

_MODULES = (preferences, properties, gallery_browser, op_footage, op_steps, op_solve_quality, op_edit, op_output,
            op_gallery, op_objects, panel_main)
_cli_handle = None


def register() -> None:
    global _cli_handle
    for module in _MODULES:
        for cls in module.CLASSES:
            bpy.utils.register_class(cls)
        if hasattr(module, "register_extra"):
            module.register_extra()
    from . import cli

    _cli_handle = bpy.utils.register_cli_command("ar_scene", cli.main)


def unregister() -> None:
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    for module in reversed(_MODULES):
        if hasattr(module, "unregister_extra"):
            module.unregister_extra()
        for cls in reversed(module.CLASSES):
            bpy.utils.unregister_class(cls)
