"""The "VR Mocap" tab in the 3D viewport sidebar (and its sub-panels).

Not "MMD": mmd_tools (the MikuMikuDance add-on) owns that tab, its operators are mmd_tools.* and it registers
Object.mmd_root / mmd_type ...; ours are the "VR Mocap" tab, vrmocap.* operators and Scene.vr_mocap."""
from __future__ import annotations

import bpy

from . import deps, ghost, heatmap, takes
from .properties import LEGEND_STEPS
from .model_api import model

# What the metrics box lists, in model.eval.evaluate's table order (labels: model.eval.metrics.TABLE_HEADERS).
PANEL_METRICS = ("mpjre", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe", "jitter")


class _Sidebar:
    """Where the add-on's panels live: the 3D viewport's sidebar, tab "VR Mocap"."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "VR Mocap"


class VRMOCAP_PT_main(_Sidebar, bpy.types.Panel):
    bl_label = "MMD for Blender"
    bl_idname = "VRMOCAP_PT_main"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        s = context.scene.vr_mocap
        if not deps.torch_info().available:
            box = layout.box()
            box.label(text="PyTorch missing", icon="ERROR")
            box.operator("preferences.addon_show", text="Open Preferences").module = __package__
        col = layout.column(align=True)
        col.label(text="Input")
        col.operator("vrmocap.import_tracking", icon="IMPORT")
        col.operator("vrmocap.import_amass", icon="ARMATURE_DATA")
        col.operator("vrmocap.benchmark", icon="EXPERIMENTAL")
        box = layout.box()
        box.prop(s, "head_object")
        box.prop(s, "left_object")
        box.prop(s, "right_object")
        op = box.operator("vrmocap.import_objects", icon="OBJECT_DATA")
        for prop, obj in (("head", s.head_object), ("left", s.left_object), ("right", s.right_object)):
            setattr(op, prop, obj.name if obj else "")
        layout.prop(s, "take")
        if takes.is_take(s.take):
            d = s.take[takes.PROP]
            layout.label(text=f"{int(d['frames'])} frames at {float(d['fps']):g} fps ({d['kind']})")
            layout.operator("vrmocap.calibrate_tpose", icon="OUTLINER_OB_ARMATURE")
        col = layout.column()
        col.label(text="Reconstruction")
        col.prop(s, "steps")
        col.prop(s, "seed")
        col.prop(s, "overlap")
        col.prop(s, "variation")
        col.prop(s, "device")
        col.prop(s, "proxy_mesh")
        row = layout.row()
        row.scale_y = 1.5
        row.operator("vrmocap.run", icon="PLAY")


def metric_rows(metrics: dict) -> list[tuple[str, str]]:
    """(label, value) lines of the metrics box, formatted as model.eval.evaluate's table (2 decimals)."""
    headers = model.TABLE_HEADERS
    rows = []
    for k in PANEL_METRICS:
        v = metrics.get(k)
        rows.append((headers[k], "n/a" if v is None else f"{float(v):.2f}"))
    return rows


class VRMOCAP_PT_heatmap(_Sidebar, bpy.types.Panel):
    bl_label = "Ground Truth & Heatmap"
    bl_idname = "VRMOCAP_PT_heatmap"
    bl_parent_id = "VRMOCAP_PT_main"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        s = context.scene.vr_mocap
        obj = heatmap.active_heatmap(context)
        row = layout.row(align=True)
        row.operator("vrmocap.import_ground_truth", icon="IMPORT")
        row.operator("vrmocap.compare", text="", icon="FILE_REFRESH")
        row = layout.row(align=True)
        row.prop(s, "ghost_wire", toggle=True)
        row.prop(s, "ghost_in_front", toggle=True)
        if obj is None:
            layout.label(text="No heatmap yet: benchmark a ground truth, or import one", icon="INFO")
            return
        gt = ghost.ghost_of(obj)
        layout.label(text=f"{obj.name}  vs  {gt.name if gt else '(ground truth)'}", icon="ARMATURE_DATA")
        metrics = heatmap.metrics_of(obj)
        box = layout.box()
        box.label(text=f"Metrics ({int(metrics.get('n_frames') or 0)} frames)")
        grid = box.grid_flow(row_major=True, columns=2, even_columns=True, align=True)
        for label, value in metric_rows(metrics):
            grid.label(text=label)
            grid.label(text=value)
        summary = heatmap.summary_of(obj)
        box = layout.box()
        box.label(text="Worst joints")
        for item in summary["worst_joints"]:
            box.label(text=f"{item['joint']}: {item['mean_cm']:.2f} cm")
        a, b = summary["worst_range"]
        box.label(text=f"Worst {summary['window_s']:g} s: frames {heatmap.scene_frame(obj, context.scene, a)}"
                       f"-{heatmap.scene_frame(obj, context.scene, b)} ({summary['worst_range_cm']:.2f} cm)")
        box.label(text=f"Worst frame: {heatmap.scene_frame(obj, context.scene, summary['worst_frame'])} "
                       f"({summary['worst_frame_cm']:.2f} cm)")
        box.operator("vrmocap.jump_worst_frame", icon="TIME")
        now = heatmap.frame_errors(obj, context.scene)
        if now is not None:
            box.label(text=f"This frame: mean {float(now.mean()):.2f} cm, max {float(now.max()):.2f} cm")
        for w in heatmap.warnings_of(obj):
            layout.label(text=w, icon="ERROR")
        col = layout.column(align=True)
        col.prop(s, "heatmap_colormap")
        row = col.row(align=True)
        row.prop(s, "heatmap_min")
        row.prop(s, "heatmap_max")
        col.prop(s, "heatmap_bones")
        draw_legend(layout, s)
        row = layout.row(align=True)
        row.operator("vrmocap.export_errors", icon="EXPORT")
        row.operator("vrmocap.export_summary", icon="EXPORT")


def legend_labels(lo: float, hi: float, steps: int = LEGEND_STEPS) -> tuple[str, str, str]:
    """(left end, right end, note) of the legend row."""
    return f"{lo:g}", f"{hi:g} cm", f"{(hi - lo) / steps:.3g} cm per box; errors above {hi:g} cm take the last colour"


def draw_legend(layout: bpy.types.UILayout, s: "bpy.types.PropertyGroup") -> None:
    """The colour bar: min, a row of colour boxes (display-only colour properties), max; a note below."""
    left, right, note = legend_labels(s.heatmap_min, s.heatmap_max)
    col = layout.column(align=True)
    col.label(text="Legend: joint position error")
    row = col.row(align=True)
    row.label(text=left)
    for k in range(LEGEND_STEPS):
        row.prop(s, f"legend_{k}", text="")
    row.label(text=right)
    col.label(text=note)


class VRMOCAP_PT_retarget(_Sidebar, bpy.types.Panel):
    """Retarget the result onto your own character (body in ops_retarget.draw_panel)."""

    bl_label = "Retarget onto Your Character"
    bl_idname = "VRMOCAP_PT_retarget"
    bl_parent_id = "VRMOCAP_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context: bpy.types.Context) -> None:
        from . import ops_retarget

        ops_retarget.draw_panel(self.layout, context)


class VRMOCAP_PT_cleanup(_Sidebar, bpy.types.Panel):
    """How Run turns the model's output into the animation: performer size, pins, feet, smoothing, keys, rig."""

    bl_label = "Performer, Cleanup & Rig"
    bl_idname = "VRMOCAP_PT_cleanup"
    bl_parent_id = "VRMOCAP_PT_main"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        s = context.scene.vr_mocap
        col = layout.column(align=True)
        col.prop(s, "calibrate")
        sub = col.row()
        sub.active = s.calibrate
        sub.prop(s, "performer_height")
        col = layout.column(align=True)
        col.prop(s, "pin")
        col.prop(s, "feet")
        row = col.row(align=True)
        row.prop(s, "smooth")
        sub = row.row()
        sub.active = s.smooth
        sub.prop(s, "smooth_sigma", text="")
        row = col.row(align=True)
        row.prop(s, "reduce_keys")
        sub = row.row()
        sub.active = s.reduce_keys
        sub.prop(s, "key_tolerance", text="")
        col = layout.column(align=True)
        col.prop(s, "naming")
        col.prop(s, "root_bone")
        col.prop(s, "in_place")
        col.prop(s, "onto_selected")
        from . import rig

        active = context.view_layer.objects.active if context.view_layer else None
        if s.onto_selected and rig.is_ours(active):
            layout.label(text=f"Run adds a new action to {active.name}", icon="ACTION")


CLASSES = (VRMOCAP_PT_main, VRMOCAP_PT_heatmap, VRMOCAP_PT_cleanup, VRMOCAP_PT_retarget)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
