"""MMD for Blender: full-body SMPL animation from a VR recording (head + two controllers).

The Blender layer is thin: operators, panels, properties and preferences live in their own modules;
formats and math are in the ``model`` package (vendored inside the built extension). Nothing here runs
at import time, so ``python -m mmd_blender.dev.package`` works without bpy.
"""
from __future__ import annotations

_cli_handle = None


def _modules() -> tuple:
    """The modules that register classes, in registration order (imported here, not at package import)."""
    from . import (ops_export, ops_heatmap, ops_import, ops_prefs, ops_retarget, ops_run, panels, preferences,
                   properties)

    return (preferences, properties, ops_prefs, ops_import, ops_run, ops_heatmap, ops_retarget, ops_export, panels)


def register() -> None:
    global _cli_handle
    import bpy

    from . import cli, preferences

    for module in _modules():
        module.register()
    preferences.activate_paths()
    _cli_handle = bpy.utils.register_cli_command("mmd_convert", cli.main)


def unregister() -> None:
    global _cli_handle
    import bpy

    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    for module in reversed(_modules()):
        module.unregister()
