"""The MMD tab in the 3D viewport sidebar."""
from __future__ import annotations

import bpy

from . import deps, takes


class MMD_PT_main(bpy.types.Panel):
    bl_label = "MMD"
    bl_idname = "MMD_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "MMD"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        s = context.scene.mmd
        if not deps.torch_info().available:
            box = layout.box()
            box.label(text="PyTorch missing", icon="ERROR")
            box.operator("preferences.addon_show", text="Open Preferences").module = __package__
        col = layout.column(align=True)
        col.label(text="Input")
        col.operator("mmd.import_tracking", icon="IMPORT")
        col.operator("mmd.import_amass", icon="ARMATURE_DATA")
        box = layout.box()
        box.prop(s, "head_object")
        box.prop(s, "left_object")
        box.prop(s, "right_object")
        op = box.operator("mmd.import_objects", icon="OBJECT_DATA")
        for prop, obj in (("head", s.head_object), ("left", s.left_object), ("right", s.right_object)):
            setattr(op, prop, obj.name if obj else "")
        layout.prop(s, "take")
        if takes.is_take(s.take):
            d = s.take[takes.PROP]
            layout.label(text=f"{int(d['frames'])} frames at {float(d['fps']):g} fps ({d['kind']})")
            layout.operator("mmd.calibrate_tpose", icon="OUTLINER_OB_ARMATURE")
        col = layout.column()
        col.label(text="Reconstruction")
        col.prop(s, "steps")
        col.prop(s, "seed")
        col.prop(s, "overlap")
        col.prop(s, "device")
        col.prop(s, "proxy_mesh")
        row = layout.row()
        row.scale_y = 1.5
        row.operator("mmd.run", icon="PLAY")


CLASSES = (MMD_PT_main,)


def register() -> None:
    for c in CLASSES:
        bpy.utils.register_class(c)


def unregister() -> None:
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
