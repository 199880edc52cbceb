"""Per-scene settings (Scene.mmd): the active take, the run options the panel shows, the picked objects."""
from __future__ import annotations

import bpy

from . import takes
from .preferences import DEVICE_ITEMS

RUN_DEVICE_ITEMS = [("PREFS", "Preferences", "Use the device set in the add-on preferences"), *DEVICE_ITEMS]


def _is_take(_self: "MMDSceneSettings", coll: bpy.types.Collection) -> bool:
    return takes.is_take(coll)


def _is_object(_self: "MMDSceneSettings", obj: bpy.types.Object) -> bool:
    return obj.type != "ARMATURE"


class MMDSceneSettings(bpy.types.PropertyGroup):
    take: bpy.props.PointerProperty(name="Take", type=bpy.types.Collection, poll=_is_take,
                                    description="The imported tracking Run MMD reconstructs")
    steps: bpy.props.IntProperty(name="Steps", default=0, min=0, soft_max=1000,
                                 description="Diffusion steps (0: the model's default)")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0, description="Random seed of the sampler")
    overlap: bpy.props.IntProperty(name="Window Overlap", default=-1, min=-1, soft_max=196,
                                   description="Frames shared by consecutive windows (-1: the model's default)")
    device: bpy.props.EnumProperty(name="Device", items=RUN_DEVICE_ITEMS, default="PREFS")
    proxy_mesh: bpy.props.BoolProperty(name="Body Mesh", default=True,
                                       description="Add a simple skinned body mesh so the result renders")
    head_object: bpy.props.PointerProperty(name="Head", type=bpy.types.Object, poll=_is_object)
    left_object: bpy.props.PointerProperty(name="Left Hand", type=bpy.types.Object, poll=_is_object)
    right_object: bpy.props.PointerProperty(name="Right Hand", type=bpy.types.Object, poll=_is_object)


CLASSES = (MMDSceneSettings,)


def register() -> None:
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.Scene.mmd = bpy.props.PointerProperty(type=MMDSceneSettings)


def unregister() -> None:
    del bpy.types.Scene.mmd
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
