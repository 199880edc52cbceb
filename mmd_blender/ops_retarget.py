"""Retarget operators and the Retarget panel's body: detect the mapping, save / load it as JSON, retarget.

The mapping list lives in Scene.vr_mocap.retarget (retarget_props.py); the panel class is in panels.py and calls
:func:`draw_panel`. The Retarget operator is undoable and shows progress (cursor and status bar)."""
from __future__ import annotations

from pathlib import Path

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import retarget
from .model_api import model
from .ops_import import report_error


def settings(context: bpy.types.Context):
    return context.scene.vr_mocap.retarget


def fill_detected(s, target: bpy.types.Object) -> str | None:
    """Detect the target's mapping into the list; returns the error line instead of raising."""
    try:
        det = retarget.detect(target)
    except Exception as ex:  # noqa: BLE001 (an unreadable rig: the list stays, the panel shows why)
        from . import pipeline

        s.detected = f"detection failed: {pipeline.error_line(ex)}"
        return s.detected
    how = {"names": "names", "names+topology": "names + topology", "topology": "topology"}[det.method]
    s.set_mapping(det.mapping, target.name, f"{det.label} ({how}), {len(det.mapping)}/22 joints")
    return None


def _default_source(context: bpy.types.Context):
    s = settings(context)
    if s.source is not None:
        return s.source
    obj = context.active_object
    if retarget.is_result(obj):
        return obj
    results = [o for o in context.scene.objects if retarget.is_result(o)]
    return results[-1] if results else None


class VRMOCAP_OT_retarget_detect(bpy.types.Operator):
    """Detect which target bone plays each SMPL joint (name presets, else the bone hierarchy)"""

    bl_idname = "vrmocap.retarget_detect"
    bl_label = "Detect Mapping"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        if s.target is None:
            self.report({"ERROR"}, "pick a target armature first")
            return {"CANCELLED"}
        err = fill_detected(s, s.target)
        if err:
            self.report({"ERROR"}, err)
            return {"CANCELLED"}
        self.report({"INFO"}, f"{s.target.name}: {s.detected}")
        return {"FINISHED"}


class VRMOCAP_OT_retarget_save_map(bpy.types.Operator, ExportHelper):
    """Save the mapping as JSON ({smpl_joint: bone}, the importers' joint-map format)"""

    bl_idname = "vrmocap.retarget_save_map"
    bl_label = "Save Mapping"
    filename_ext = ".json"
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            path = model.write_target_map(self.filepath, settings(context).mapping())
        except Exception as ex:
            return report_error(self, ex, self.filepath)
        self.report({"INFO"}, f"Saved the mapping to {path}")
        return {"FINISHED"}


class VRMOCAP_OT_retarget_load_map(bpy.types.Operator, ImportHelper):
    """Load a mapping from JSON ({smpl_joint: bone}); its bones are checked against the target"""

    bl_idname = "vrmocap.retarget_load_map"
    bl_label = "Load Mapping"
    bl_options = {"REGISTER", "UNDO"}
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        try:
            mapping = model.read_target_map(self.filepath)
            if s.target is not None:
                model.resolve_target_map(mapping, retarget.read_rig(s.target))
        except Exception as ex:
            return report_error(self, ex, self.filepath)
        s.set_mapping(mapping, s.target.name if s.target else "", f"loaded {Path(self.filepath).name}")
        self.report({"INFO"}, f"Loaded {len(mapping)} joints from {Path(self.filepath).name}")
        return {"FINISHED"}


class VRMOCAP_OT_retarget(bpy.types.Operator):
    """Key the MMD result onto the target armature as one new action (its rest pose and other actions stay)"""

    bl_idname = "vrmocap.retarget"
    bl_label = "Retarget"
    bl_options = {"REGISTER", "UNDO"}

    source: bpy.props.StringProperty(name="Source", description="MMD result armature (default: the panel's)")
    target: bpy.props.StringProperty(name="Target", description="Target armature (default: the panel's)")

    def execute(self, context: bpy.types.Context) -> set[str]:
        s = settings(context)
        src = bpy.data.objects.get(self.source) if self.source else _default_source(context)
        tgt = bpy.data.objects.get(self.target) if self.target else s.target
        try:
            if src is None or not retarget.is_result(src):
                raise model.OptionError("no MMD result to retarget: run MMD (or pick the Source armature)")
            if tgt is None or tgt.type != "ARMATURE":
                raise model.OptionError("pick the Target armature to retarget onto")
            if tgt.mode == "EDIT":
                raise model.OptionError(f"{tgt.name} is in Edit Mode: leave it first (its rest pose is read, not changed)")
            if tgt == s.target:
                if not s.joints:
                    err = fill_detected(s, tgt)
                    if err:
                        raise model.JointMapError(err)
                mapping = s.mapping()
            else:  # a target named by the caller: its own detected mapping, the panel's list stays
                mapping = None
            wm = context.window_manager
            wm.progress_begin(0, 1000)
            try:
                def progress(done: int, total: int) -> None:
                    wm.progress_update(int(1000 * done / max(total, 1)))
                    if context.workspace is not None:
                        context.workspace.status_text_set(f"Retarget: frame {done}/{total}")

                res = retarget.retarget(context.scene, src, tgt, mapping, scale_root=s.scale_root,
                                        progress=progress)
            finally:
                wm.progress_end()
                if context.workspace is not None:
                    context.workspace.status_text_set(None)
        except Exception as ex:
            return report_error(self, ex)
        self.report({"INFO"}, f"Retargeted {src.name} onto {tgt.name}: action {res.action.name}, "
                              f"{res.motion.num_frames} frames, {len(res.keyed_bones)} bones ({res.solve})")
        return {"FINISHED"}


def draw_panel(layout: bpy.types.UILayout, context: bpy.types.Context) -> None:
    """The Retarget panel: source, target, the mapping list (editable, unmapped rows in red), save / load,
    the Retarget button."""
    s = settings(context)
    col = layout.column(align=True)
    col.prop(s, "source")
    col.prop(s, "target")
    tgt = s.target
    if tgt is None:
        layout.label(text="Pick your character's armature", icon="INFO")
        return
    row = layout.row(align=True)
    row.operator("vrmocap.retarget_detect", icon="VIEWZOOM")
    row.operator("vrmocap.retarget_load_map", text="", icon="FILEBROWSER")
    row.operator("vrmocap.retarget_save_map", text="", icon="FILE_TICK")
    if s.detected:
        layout.label(text=s.detected, icon="ERROR" if s.detected.startswith("detection failed") else "CHECKMARK")
    unmapped = [r.joint for r in s.joints if not r.bone]
    missing = [r.joint for r in s.joints if r.bone and r.bone not in tgt.data.bones]
    if s.joints and s.mapped_for != tgt.name:
        layout.label(text=f"The list was made for {s.mapped_for or 'another armature'}: Detect again", icon="ERROR")
    if unmapped:
        layout.label(text=f"Unmapped: {', '.join(unmapped)}", icon="ERROR")
    if missing:
        layout.label(text=f"Not in {tgt.name}: {', '.join(missing)}", icon="ERROR")
    layout.prop(s, "show_mapping", text="Mapping (SMPL joint -> bone)", icon="TRIA_DOWN" if s.show_mapping else "TRIA_RIGHT",
                emboss=False)
    if s.show_mapping:
        box = layout.box()
        col = box.column(align=True)
        for row_data in s.joints:
            row = col.row(align=True)
            row.alert = not row_data.bone or row_data.bone not in tgt.data.bones
            row.prop_search(row_data, "bone", tgt.data, "bones", text=row_data.joint)
    layout.prop(s, "scale_root")
    row = layout.row()
    row.scale_y = 1.5
    row.operator("vrmocap.retarget", icon="ARMATURE_DATA")


CLASSES = (VRMOCAP_OT_retarget_detect, VRMOCAP_OT_retarget_save_map, VRMOCAP_OT_retarget_load_map, VRMOCAP_OT_retarget)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
