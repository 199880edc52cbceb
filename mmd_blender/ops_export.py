"""File > Export: the active result armature's motion as an AMASS .npz or a BVH (SMPL joint order)."""
from __future__ import annotations

import bpy
from bpy_extras.io_utils import ExportHelper

from . import pipeline, rig
from .model_api import model
from .ops_import import report_error


def _result_armature(context: bpy.types.Context) -> bpy.types.Object | None:
    obj = context.view_layer.objects.active if context.view_layer else None
    return obj if obj is not None and obj.type == "ARMATURE" and rig.MOTION_PROP in obj.keys() else None


class _ExportResult(ExportHelper):
    raw: bpy.props.BoolProperty(name="Raw Result", default=False,
                                description="Export the model's result before cleanup / smoothing (when kept)")

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _result_armature(context) is not None

    def write(self, path: str, motion) -> None:
        raise NotImplementedError

    def execute(self, context: bpy.types.Context) -> set[str]:
        obj = _result_armature(context)
        try:
            if obj is None:
                raise model.InputError("select an armature made by Run MMD (it keeps its motion)")
            prop = rig.RAW_MOTION_PROP if self.raw and rig.RAW_MOTION_PROP in obj.keys() else rig.MOTION_PROP
            motion, _start = rig.stored_motion(obj, prop)
            self.write(self.filepath, motion)
        except Exception as ex:
            return report_error(self, ex, self.filepath)
        self.report({"INFO"}, f"Exported {obj.name} ({motion.num_frames} frames at {motion.fps:g} fps) to {self.filepath}")
        return {"FINISHED"}


class VRMOCAP_OT_export_amass(bpy.types.Operator, _ExportResult):
    """Export the active result's motion as an AMASS SMPL-H .npz (SMPL joint order)"""

    bl_idname = "vrmocap.export_amass"
    bl_label = "Export AMASS Motion"
    filename_ext = ".npz"
    filter_glob: bpy.props.StringProperty(default="*.npz", options={"HIDDEN"})

    def write(self, path: str, motion) -> None:
        pipeline.export_amass(path, motion)


class VRMOCAP_OT_export_bvh(bpy.types.Operator, _ExportResult):
    """Export the active result's motion as a BVH on its own skeleton (SMPL joint names, metres)"""

    bl_idname = "vrmocap.export_bvh"
    bl_label = "Export BVH Motion"
    filename_ext = ".bvh"
    filter_glob: bpy.props.StringProperty(default="*.bvh", options={"HIDDEN"})

    def write(self, path: str, motion) -> None:
        pipeline.export_bvh(path, motion)


CLASSES = (VRMOCAP_OT_export_amass, VRMOCAP_OT_export_bvh)


def menu_export(self: bpy.types.Menu, _context: bpy.types.Context) -> None:
    self.layout.operator(VRMOCAP_OT_export_amass.bl_idname, text="AMASS Motion from MMD (.npz)")
    self.layout.operator(VRMOCAP_OT_export_bvh.bl_idname, text="BVH Motion from MMD (.bvh)")


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    bpy.types.TOPBAR_MT_file_export.append(menu_export)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
    _unregister_classes()
