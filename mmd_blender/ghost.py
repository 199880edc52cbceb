"""The ground truth as a second SMPL armature (the "ghost"): its own colour, optional wire / in-front
display, keyed on the same frames as the reconstruction it is compared with.
"""
from __future__ import annotations

from typing import Any

import bpy
import numpy as np

from . import rig
from .model_api import model

ROLE = "mmd_role"                 # "ground_truth" on a ghost, "reconstruction" on a compared result
LINK = "mmd_ground_truth"         # on a reconstruction: its ghost armature (an ID pointer)
GHOST_COLOR = (0.30, 0.62, 1.0)   # sRGB
GHOST_ALPHA = 0.35
MATERIAL = "MMD ghost"
ATTR = "mmd_ghost"
WIRE_MODIFIER = "MMD ghost wire"


def add_ghost(scene: bpy.types.Scene, motion: Any, *, name: str, frame_start: float | None = None,
              body: Any = None, proxy_mesh: bool = True, wire: bool = False, in_front: bool = True,
              protocol_skeleton: bool = True) -> bpy.types.Object:
    """Key a ground-truth model.body.motion.Motion onto a new ghost armature (its collection is made too).

    ``body``: a model.body.mesh.BodyMesh (e.g. the user's SMPL mesh with the file's betas) whose rest
    joints build the skeleton; else the skeleton is the protocol's (male zero shape, what the metrics
    compare against) when ``protocol_skeleton``, or the file's gender table.
    """
    gender = motion.gender if motion.gender in ("male", "female", "neutral") else "male"
    res = model.Motion(motion.local_rot, motion.trans, float(motion.fps), source=name)
    obj, _action = rig.add_result(scene, res, name=name, frame_start=frame_start, proxy_mesh=proxy_mesh,
                                  gender="male" if protocol_skeleton and body is None else gender, body=body,
                                  rig_options=rig.SMPL_RIG)
    obj[ROLE] = "ground_truth"
    obj["mmd_source"] = str(getattr(motion, "source", "") or "")
    obj["mmd_file_gender"] = gender
    if getattr(motion, "betas", None) is not None:
        obj["mmd_betas"] = motion.betas.detach().cpu().double().numpy().ravel()
    style(obj, wire=wire, in_front=in_front)
    return obj


def style(obj: bpy.types.Object, *, wire: bool = False, in_front: bool = True) -> None:
    """Ghost look: wire bones in the ghost colour, a translucent body (or a wireframe one)."""
    arm = obj.data
    arm.display_type = "WIRE" if wire else "OCTAHEDRAL"
    arm.show_bone_colors = True
    obj.show_in_front = in_front
    for pb in obj.pose.bones:
        _bone_colour(pb, GHOST_COLOR)
    body = rig.body_of(obj)
    if body is None:
        return
    body.color = (*GHOST_COLOR, GHOST_ALPHA)
    mod = body.modifiers.get(WIRE_MODIFIER) or body.modifiers.new(WIRE_MODIFIER, "WIREFRAME")
    mod.thickness = 0.005
    mod.use_replace = True
    mod.use_even_offset = False
    mod.show_viewport = False  # the viewport draws wire itself (display type); renders need real geometry
    _set_wire(body, wire)
    mesh = body.data
    attr = mesh.color_attributes.get(ATTR) or mesh.color_attributes.new(ATTR, "FLOAT_COLOR", "POINT")
    lin = np.asarray([*_linear(GHOST_COLOR), 1.0], dtype=np.float32)
    attr.data.foreach_set("color", np.tile(lin, len(mesh.vertices)))
    mesh.color_attributes.active_color = attr
    mesh.color_attributes.render_color_index = mesh.color_attributes.find(ATTR)
    mat = ghost_material()
    mesh.materials.clear()
    mesh.materials.append(mat)


def set_display(obj: bpy.types.Object, *, wire: bool | None = None, in_front: bool | None = None) -> None:
    """Change a ghost's wire / in-front display."""
    body = rig.body_of(obj)
    if wire is not None:
        obj.data.display_type = "WIRE" if wire else "OCTAHEDRAL"
        if body is not None:
            _set_wire(body, wire)
    if in_front is not None:
        obj.show_in_front = in_front


def _set_wire(body: bpy.types.Object, wire: bool) -> None:
    """Wire body: wire display in the viewport, a thin Wireframe modifier in renders."""
    body.display_type = "WIRE" if wire else "SOLID"
    mod = body.modifiers.get(WIRE_MODIFIER)
    if mod is not None:
        mod.show_render = wire


def ghost_material() -> bpy.types.Material:
    """The translucent ghost material (made once per file)."""
    mat = bpy.data.materials.get(MATERIAL)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(MATERIAL)
    mat.diffuse_color = (*GHOST_COLOR, GHOST_ALPHA)  # Workbench "Material" colour
    if mat.node_tree is None:
        mat.use_nodes = True
    bsdf = next((n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = (*_linear(GHOST_COLOR), 1.0)
        bsdf.inputs["Alpha"].default_value = GHOST_ALPHA
        bsdf.inputs["Roughness"].default_value = 0.4
    if hasattr(mat, "surface_render_method"):
        mat.surface_render_method = "DITHERED"
    elif hasattr(mat, "blend_method"):
        mat.blend_method = "BLEND"
    return mat


def ghosts(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    return [o for o in scene.objects if o.type == "ARMATURE" and o.get(ROLE) == "ground_truth"]


def ghost_of(obj: bpy.types.Object) -> bpy.types.Object | None:
    """The ghost a reconstruction is compared with (None if it has none)."""
    g = obj.get(LINK)
    return g if isinstance(g, bpy.types.Object) else None


def _bone_colour(pb: bpy.types.PoseBone, srgb: tuple[float, float, float]) -> None:
    pb.color.palette = "CUSTOM"
    c = pb.color.custom
    c.normal = srgb
    c.select = tuple(min(1.0, 0.35 + v) for v in srgb)
    c.active = tuple(min(1.0, 0.6 + v) for v in srgb)


def _linear(srgb: tuple[float, float, float]) -> tuple[float, ...]:
    return tuple(float(v) for v in model.colormap.srgb_to_linear(np.asarray(srgb)))
