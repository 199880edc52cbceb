"""The MMD tab in the 3D viewport sidebar (and its Heatmap & Metrics sub-panel)."""
from __future__ import annotations

import bpy

from . import deps, ghost, heatmap, takes
from .properties import LEGEND_STEPS
from .model_api import model

# What the metrics box lists, in model.eval.evaluate's table order (labels: model.eval.metrics.TABLE_HEADERS).
PANEL_METRICS = ("mpjre", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe", "jitter")


class _Sidebar:
    """Where the add-on's panels live: the 3D viewport's sidebar, tab "MMD"."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "MMD"


class MMD_PT_main(_Sidebar, bpy.types.Panel):
    bl_label = "MMD"
    bl_idname = "MMD_PT_main"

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
        col.operator("mmd.benchmark", icon="EXPERIMENTAL")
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


def metric_rows(metrics: dict) -> list[tuple[str, str]]:
    """(label, value) lines of the metrics box, formatted as model.eval.evaluate's table (2 decimals)."""
    headers = model.TABLE_HEADERS
    rows = []
    for k in PANEL_METRICS:
        v = metrics.get(k)
        rows.append((headers[k], "n/a" if v is None else f"{float(v):.2f}"))
    return rows


class MMD_PT_heatmap(_Sidebar, bpy.types.Panel):
    bl_label = "Ground Truth & Heatmap"
    bl_idname = "MMD_PT_heatmap"
    bl_parent_id = "MMD_PT_main"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        s = context.scene.mmd
        obj = heatmap.active_heatmap(context)
        row = layout.row(align=True)
        row.operator("mmd.import_ground_truth", icon="IMPORT")
        row.operator("mmd.compare", text="", icon="FILE_REFRESH")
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
        box.operator("mmd.jump_worst_frame", icon="TIME")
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
        row.operator("mmd.export_errors", icon="EXPORT")
        row.operator("mmd.export_summary", icon="EXPORT")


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


CLASSES = (MMD_PT_main, MMD_PT_heatmap)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
