"""Per-joint error heatmaps on a reconstruction: a colour attribute on its body, bone colours, and
``mmd_error_cm`` custom properties animated per pose bone (graphable, saved with the file).

The errors (N, 22) cm at the model rate, the take's metrics (model.eval.evaluate's) and a summary are kept
on the reconstruction armature (``mmd_heatmap``). A persistent frame-change handler recolours on
every frame change: the errors at the frame (linear between model frames, like the F-curves), blended
per vertex by the skinning weights, through the colour map, written with one foreach_set.
"""
from __future__ import annotations

import json
import math
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from bpy.app.handlers import persistent

from . import anim, ghost, rig, staging, takes
from .model_api import model

PROP = "mmd_heatmap"
ATTR = "mmd_error"
ERROR_PROP = "mmd_error_cm"
MATERIAL = "MMD heatmap"
DEFAULT_RANGE = (0.0, 15.0)


@dataclass
class _Entry:
    token: str
    errors: np.ndarray      # (N, 22) cm
    fps: float
    frame_start: float


_ERRORS: dict[int, _Entry] = {}
_WEIGHTS: dict[int, tuple[int, np.ndarray]] = {}


# --------------------------------------------------------------------------------------------------
# Attaching

def attach(scene: bpy.types.Scene, recon: bpy.types.Object, gt: bpy.types.Object | None, evaluation: Any,
           frame_start: float, *, source: str = "") -> None:
    """Store a pipeline.Evaluation on a reconstruction armature and show it (mesh, bones, F-curves)."""
    errors = np.ascontiguousarray(evaluation.errors, dtype=np.float64)
    summary = model.heatmap.summarise(errors, evaluation.fps)
    recon[PROP] = {
        "token": secrets.token_hex(8),
        "frames": int(errors.shape[0]),
        "fps": float(evaluation.fps),
        "frame_start": float(frame_start),
        "errors": errors.ravel(),
        "metrics": json.dumps(model.result_json(evaluation.metrics)),
        "summary": json.dumps(summary.to_dict()),
        "warnings": json.dumps(list(evaluation.warnings)),
        "source": source,
    }
    recon[ghost.ROLE] = "reconstruction"
    if gt is not None:
        recon[ghost.LINK] = gt
    _key_errors(scene, recon, errors, evaluation.fps, frame_start)
    body = rig.body_of(recon)
    if body is not None:
        ensure_colour_attribute(body)
    recon.data.show_bone_colors = True
    _ERRORS.pop(recon.as_pointer(), None)
    update_object(scene, recon)


def _key_errors(scene: bpy.types.Scene, recon: bpy.types.Object, errors: np.ndarray, fps: float,
                frame_start: float) -> None:
    """One F-curve per pose bone for its ``mmd_error_cm`` (keys at the model frames' scene times)."""
    for pb in recon.pose.bones:
        pb[ERROR_PROP] = 0.0
        ui = pb.id_properties_ui(ERROR_PROP)
        ui.update(min=0.0, soft_max=30.0, description="Position error against the ground truth, cm")
    owner = _fcurve_owner(recon)
    for fc in [fc for fc in anim.action_fcurves(recon) if fc.data_path.endswith(f'["{ERROR_PROP}"]')]:
        owner.fcurves.remove(fc)
    frames = frame_start + np.arange(errors.shape[0]) / fps * takes.scene_fps(scene)
    for j, name in enumerate(rig.bone_names(recon)):
        anim.write_channels(owner, f'pose.bones["{name}"]["{ERROR_PROP}"]', frames, errors[:, j:j + 1], group=name)


def _fcurve_owner(obj: bpy.types.Object) -> Any:
    """What holds the F-curves of obj's action: its slot's channelbag (layered actions), else the action."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        _action, owner = anim.new_action(obj, obj.name)
        return owner
    action = ad.action
    if hasattr(action, "layers") and getattr(ad, "action_slot", None) is not None:
        from bpy_extras import anim_utils

        return anim_utils.action_ensure_channelbag_for_slot(action, ad.action_slot)
    return action


def ensure_colour_attribute(body: bpy.types.Object) -> bpy.types.Attribute:
    """The body's per-vertex ``mmd_error`` colour (active and render colour) and the heatmap material."""
    mesh = body.data
    attr = mesh.color_attributes.get(ATTR)
    if attr is None:
        attr = mesh.color_attributes.new(ATTR, "FLOAT_COLOR", "POINT")
    mesh.color_attributes.active_color = attr
    mesh.color_attributes.render_color_index = mesh.color_attributes.find(ATTR)
    mat = heatmap_material()
    if list(mesh.materials) != [mat]:
        mesh.materials.clear()
        mesh.materials.append(mat)
    return attr


def heatmap_material() -> bpy.types.Material:
    """A material showing the ``mmd_error`` attribute (EEVEE / Cycles; Workbench uses Attribute colour)."""
    mat = bpy.data.materials.get(MATERIAL)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(MATERIAL)
    mat.diffuse_color = (0.8, 0.8, 0.8, 1.0)
    if mat.node_tree is None:
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = next((n for n in nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is None:
        bsdf = nodes.new("ShaderNodeBsdfPrincipled")
        out = next(n for n in nodes if n.type == "OUTPUT_MATERIAL")
        links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    col = nodes.new("ShaderNodeVertexColor")
    col.layer_name = ATTR
    col.location = (bsdf.location.x - 300, bsdf.location.y)
    links.new(col.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.55
    if "Emission Color" in bsdf.inputs:  # a little self-light keeps the colours readable in dark scenes
        links.new(col.outputs["Color"], bsdf.inputs["Emission Color"])
        bsdf.inputs["Emission Strength"].default_value = 0.25
    return mat


def bodies(gt_motion: Any, smpl_folder: str = "") -> tuple[Any, Any, list[str]]:
    """(reconstruction body, ground-truth body, warnings): the user's SMPL meshes when a model folder is
    set (the protocol's male zero shape for the reconstruction, the file's gender and betas for the
    ground truth), else (None, None): the bundled body on each skeleton."""
    if not smpl_folder:
        return None, None, []
    betas = None if gt_motion.betas is None else gt_motion.betas.detach().cpu().double().numpy()
    gender = gt_motion.gender if gt_motion.gender in ("male", "female", "neutral") else "neutral"
    try:
        return (model.smpl_body(smpl_folder, "male", None), model.smpl_body(smpl_folder, gender, betas), [])
    except (ImportError, OSError, ValueError, KeyError) as ex:
        return None, None, [f"SMPL body not used ({model.one_line(ex)}); "
                            "showing the bundled body"]


def setup_comparison(scene: bpy.types.Scene, result: Any, gt_motion: Any, *, name: str, frame_start: float,
                     smpl_folder: str = "", proxy_mesh: bool = True, wire: bool = False, in_front: bool = True,
                     take_collection: bpy.types.Collection | None = None
                     ) -> tuple[bpy.types.Object, bpy.types.Object, Any]:
    """Reconstruction + ghost armatures from the same frame, scored, with the heatmap attached.

    Returns (reconstruction armature, ghost armature, pipeline.Evaluation); the evaluation's warnings
    include any about the bodies or the alignment.
    """
    from . import pipeline

    evaluation = pipeline.evaluate_result(result, gt_motion)
    recon_body, gt_body, notes = bodies(gt_motion, smpl_folder)
    evaluation.warnings += notes
    made = []
    try:
        recon, _action = rig.add_result(scene, result, name=name, frame_start=frame_start, proxy_mesh=proxy_mesh,
                                        body=recon_body, rig_options=rig.SMPL_RIG)  # the metrics' joint names
        made.append(recon.users_collection[0])
        gt = ghost.add_ghost(scene, gt_motion, name=f"{name} ground truth", frame_start=frame_start, body=gt_body,
                             proxy_mesh=proxy_mesh, wire=wire, in_front=in_front)
        made.append(gt.users_collection[0])
        if take_collection is not None:
            gt["mmd_take"] = take_collection
        attach(scene, recon, gt, evaluation, frame_start, source=str(getattr(gt_motion, "source", "")))
    except BaseException:
        for coll in made:
            takes.remove_collection(coll)
        raise
    return recon, gt, evaluation


# --------------------------------------------------------------------------------------------------
# Reading back

def has_heatmap(obj: bpy.types.Object | None) -> bool:
    return obj is not None and obj.type == "ARMATURE" and PROP in obj.keys()


def errors_of(obj: bpy.types.Object) -> tuple[np.ndarray, float, float]:
    """(errors (N, 22) cm, their fps, scene frame of index 0) of a heatmap armature."""
    e = _entry(obj)
    if e is None:
        raise model.InputError(f"{obj.name} has no heatmap")
    return e.errors, e.fps, e.frame_start


def metrics_of(obj: bpy.types.Object) -> dict:
    """The take's metrics as model.eval.evaluate --json writes them (NaN as None)."""
    return json.loads(obj[PROP]["metrics"])


def summary_of(obj: bpy.types.Object) -> dict:
    return json.loads(obj[PROP]["summary"])


def warnings_of(obj: bpy.types.Object) -> list[str]:
    return list(json.loads(obj[PROP].get("warnings", "[]")))


def scene_frame(obj: bpy.types.Object, scene: bpy.types.Scene, index: int) -> int:
    """The scene frame nearest to a model-rate frame index of the heatmap."""
    d = obj[PROP]
    return int(round(float(d["frame_start"]) + index / float(d["fps"]) * takes.scene_fps(scene)))


def _entry(obj: bpy.types.Object) -> _Entry | None:
    if PROP not in obj.keys():
        return None
    d = obj[PROP]
    token = str(d.get("token", ""))
    key = obj.as_pointer()
    e = _ERRORS.get(key)
    if e is None or e.token != token:
        n = int(d["frames"])
        errors = np.array(d["errors"], dtype=np.float64, copy=True).reshape(n, model.skeleton.NUM_JOINTS)
        e = _Entry(token, errors, float(d["fps"]), float(d["frame_start"]))
        _ERRORS[key] = e
    return e


def skin_weights(body: bpy.types.Object) -> np.ndarray:
    """(V, 22) weights read from the body's vertex groups (cached per mesh until its vertex count changes)."""
    mesh = body.data
    key = mesh.as_pointer()
    hit = _WEIGHTS.get(key)
    if hit is not None and hit[0] == len(mesh.vertices):
        return hit[1]
    names = list(rig.bone_names(body.parent)) if body.parent is not None else list(model.skeleton.JOINT_NAMES)
    col = {vg.index: names.index(vg.name) for vg in body.vertex_groups if vg.name in names}
    w = np.zeros((len(mesh.vertices), model.skeleton.NUM_JOINTS))
    for v in mesh.vertices:
        for g in v.groups:
            j = col.get(g.group)
            if j is not None:
                w[v.index, j] += g.weight
    _WEIGHTS[key] = (len(mesh.vertices), w)
    return w


# --------------------------------------------------------------------------------------------------
# Showing a frame

def settings(scene: bpy.types.Scene) -> tuple[float, float, str, bool]:
    """(min cm, max cm, colour map name, colour the bones) from Scene.vr_mocap, with defaults."""
    s = getattr(scene, "vr_mocap", None)
    if s is None:
        return DEFAULT_RANGE[0], DEFAULT_RANGE[1], "viridis", True
    lo, hi = float(s.heatmap_min), float(s.heatmap_max)
    if not hi > lo:
        hi = lo + 1e-3
    return lo, hi, s.heatmap_colormap.lower(), bool(s.heatmap_bones)


def frame_errors(obj: bpy.types.Object, scene: bpy.types.Scene, frame: float | None = None) -> np.ndarray | None:
    """(22,) errors at a scene frame (default: the current one, with its subframe)."""
    e = _entry(obj)
    if e is None:
        return None
    if frame is None:
        frame = scene.frame_current + scene.frame_subframe
    index = (frame - e.frame_start) / takes.scene_fps(scene) * e.fps
    return model.heatmap.errors_at(e.errors, index)


def update_object(scene: bpy.types.Scene, obj: bpy.types.Object, frame: float | None = None) -> None:
    """Recolour one heatmap armature's body and bones for a frame."""
    errors = frame_errors(obj, scene, frame)
    if errors is None:
        return
    lo, hi, name, bones = settings(scene)
    body = rig.body_of(obj)
    if body is not None and body.data.color_attributes.get(ATTR) is not None:
        cols = model.heatmap.vertex_colours(skin_weights(body), errors, lo, hi, name)
        mesh = body.data
        mesh.color_attributes[ATTR].data.foreach_set("color", cols.ravel())
        mesh.update_tag()
    srgb = model.colormap.apply(errors, lo, hi, name)
    for j, pb in enumerate(ordered_bones(obj)):
        if bones:
            c = tuple(float(v) for v in srgb[j])
            pb.color.palette = "CUSTOM"
            pb.color.custom.normal = c
            pb.color.custom.select = tuple(min(1.0, 0.3 + v) for v in c)
            pb.color.custom.active = tuple(min(1.0, 0.55 + v) for v in c)
        elif pb.color.palette == "CUSTOM":
            pb.color.palette = "DEFAULT"


def ordered_bones(obj: bpy.types.Object) -> list[bpy.types.PoseBone]:
    return [obj.pose.bones[n] for n in rig.bone_names(obj)]


def update_scene(scene: bpy.types.Scene) -> None:
    for obj in scene.objects:
        if obj.type == "ARMATURE" and PROP in obj.keys():
            update_object(scene, obj)


def heatmaps(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    return [o for o in scene.objects if has_heatmap(o)]


def active_heatmap(context: bpy.types.Context) -> bpy.types.Object | None:
    """The heatmap the panel shows: the active object's (or its armature's), else the scene's first."""
    obj = context.active_object
    for cand in (obj, getattr(obj, "parent", None)):
        if has_heatmap(cand):
            return cand
    if obj is not None and obj.get(ghost.ROLE) == "ground_truth":
        for o in heatmaps(context.scene):
            if ghost.ghost_of(o) == obj:
                return o
    found = heatmaps(context.scene)
    return found[0] if found else None


def show_in_viewports(context: bpy.types.Context) -> None:
    """Solid-mode 3D views of the current screen switch to Attribute colours, so the heatmap shows."""
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type == "VIEW_3D":
            for space in area.spaces:
                if space.type == "VIEW_3D" and space.shading.type == "SOLID":
                    space.shading.color_type = "VERTEX"


@persistent
def _on_frame_change(scene: bpy.types.Scene, _depsgraph: Any = None) -> None:
    try:
        update_scene(scene)
    except Exception as ex:  # a handler must never break playback
        print(f"MMD heatmap: {type(ex).__name__}: {ex}")


@persistent
def _on_load_post(*_args: Any) -> None:
    _ERRORS.clear()
    _WEIGHTS.clear()
    for scene in bpy.data.scenes:
        _on_frame_change(scene)


_HANDLERS = ((bpy.app.handlers.frame_change_pre, _on_frame_change), (bpy.app.handlers.load_post, _on_load_post))


# --------------------------------------------------------------------------------------------------
# Exports

def export_csv(obj: bpy.types.Object, scene: bpy.types.Scene, path: str | Path) -> Path:
    """Per-frame per-joint errors (model rate) with each frame's scene frame and time."""
    errors, fps, start = errors_of(obj)
    return model.heatmap.write_errors_csv(path, errors, fps, start, takes.scene_fps(scene))


def export_json(obj: bpy.types.Object, path: str | Path) -> Path:
    """The summary: the take's metrics (model.eval.evaluate's keys), worst joints and frames, provenance."""
    errors, fps, _start = errors_of(obj)
    metrics = {k: (math.nan if v is None else v) for k, v in metrics_of(obj).items()}
    gt = ghost.ghost_of(obj)
    return model.heatmap.write_summary_json(path, metrics, model.heatmap.summarise(errors, fps), reconstruction=obj.name,
                                 ground_truth=gt.get("mmd_source", gt.name) if gt is not None else "",
                                 source=str(obj[PROP].get("source", "")), warnings=warnings_of(obj))


# --------------------------------------------------------------------------------------------------
# A picture of it (headless)

def stage_render(scene: bpy.types.Scene, joints: np.ndarray, *, legend: bool = True) -> bpy.types.Object:
    """Workbench set-up showing the heatmap: Attribute colours, floor, a camera on the bodies, a legend.

    ``joints`` (M, 3) are the world points to frame (both bodies' joints at the frame rendered); the
    camera looks at the front of the body whose SMPL joints come first (rows 0..21).
    """
    staging.add_floor(scene, joints, below=0.06)
    cam = staging.add_camera(scene, joints, floor_z=float(joints[:, 2].min()) - 0.06, forward=staging.facing(joints))
    staging.studio_look(scene, color_type="VERTEX", world=(0.045, 0.05, 0.06))
    if legend:
        add_legend(scene, cam)
    return cam


def add_legend(scene: bpy.types.Scene, cam: bpy.types.Object, steps: int = 48) -> bpy.types.Object:
    """A colour bar with its values, fixed to the camera's lower left (rendered with the scene)."""
    lo, hi, name, _bones = settings(scene)
    coll = takes.new_collection(scene, "MMD legend")
    depth, w, h = 1.0, 0.34, 0.022
    x0, y0 = -0.31, -0.16  # in the camera's view plane at `depth` (50 mm lens: half width 0.36)
    verts, faces = [], []
    for k in range(steps + 1):
        x = x0 + w * k / steps
        verts += [(x, y0, -depth), (x, y0 + h, -depth)]
    for k in range(steps):
        a = 2 * k
        faces.append((a, a + 2, a + 3, a + 1))
    mesh = bpy.data.meshes.new("MMD legend bar")
    mesh.from_pydata(verts, [], faces)
    vals = np.repeat(np.linspace(lo, hi, steps + 1), 2)
    lin = np.ones((len(verts), 4), dtype=np.float32)
    lin[:, :3] = model.colormap.srgb_to_linear(model.colormap.apply(vals, lo, hi, name))
    attr = mesh.color_attributes.new("legend", "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", lin.ravel())
    mesh.color_attributes.active_color = attr
    bar = bpy.data.objects.new("MMD legend bar", mesh)
    coll.objects.link(bar)
    bar.parent = cam
    for value, _c in model.colormap.legend(lo, hi, 4, name):
        label = f"{value:g}" + (" cm" if value == hi else "")
        curve = bpy.data.curves.new(f"MMD legend {label}", "FONT")
        curve.body = label
        curve.size = 0.018
        curve.align_x = "CENTER"
        text = bpy.data.objects.new(f"MMD legend {label}", curve)
        text.location = (x0 + w * (value - lo) / (hi - lo), y0 - 0.024, -depth)
        text.parent = cam
        coll.objects.link(text)
    title = bpy.data.curves.new("MMD legend title", "FONT")
    title.body = "joint position error"
    title.size = 0.016
    tob = bpy.data.objects.new("MMD legend title", title)
    tob.location = (x0, y0 + h + 0.008, -depth)
    tob.parent = cam
    coll.objects.link(tob)
    return bar


def render_png(scene: bpy.types.Scene, path: str | Path, frame: int, width: int = 1280, height: int = 720) -> Path:
    """Render one frame (the handler recolours it first) to a PNG."""
    scene.frame_set(int(frame))
    update_scene(scene)
    return staging.render_png(scene, path, width, height)


# --------------------------------------------------------------------------------------------------

def register() -> None:
    for handlers, fn in _HANDLERS:
        for h in [h for h in handlers if getattr(h, "__name__", "") == fn.__name__]:
            handlers.remove(h)
        handlers.append(fn)


def unregister() -> None:
    for handlers, fn in _HANDLERS:
        for h in [h for h in handlers if getattr(h, "__name__", "") == fn.__name__]:
            handlers.remove(h)
    _ERRORS.clear()
    _WEIGHTS.clear()
