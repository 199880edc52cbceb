"""Actions and F-curves written in bulk, for Blender 4.2 LTS (legacy actions) up to 5.0 (layered only).

Keys go in with keyframe_points.add + foreach_set, never per-frame keyframe_insert: a minute of a 22-bone
take is ~500k values, which foreach_set writes in milliseconds.
"""
from __future__ import annotations

from collections.abc import Sequence

import bpy
import numpy as np


def new_action(id_block: bpy.types.ID, name: str) -> tuple[bpy.types.Action, object]:
    """A new Action (Blender makes the name unique) assigned to id_block; returns (action, fcurve owner).

    The owner is what has ``fcurves.new``: the slot's channelbag on layered actions (4.4+), else the action.
    """
    action = bpy.data.actions.new(name)
    anim = id_block.animation_data or id_block.animation_data_create()
    anim.action = action
    if hasattr(action, "slots") and hasattr(action, "layers"):
        from bpy_extras import anim_utils

        slot = anim.action_slot
        if slot is None:
            slot = action.slots.new(id_block.id_type, id_block.name)
            anim.action_slot = slot
        owner = anim_utils.action_ensure_channelbag_for_slot(action, slot)
    else:  # Blender < 4.4
        owner = action
    return action, owner


def action_fcurves(id_block: bpy.types.ID) -> Sequence[bpy.types.FCurve]:
    """The F-curves animating id_block through its assigned action (empty if none)."""
    anim = id_block.animation_data
    if anim is None or anim.action is None:
        return []
    action = anim.action
    if hasattr(action, "layers") and getattr(anim, "action_slot", None) is not None:
        from bpy_extras import anim_utils

        bag = anim_utils.action_get_channelbag_for_slot(action, anim.action_slot)
        if bag is not None:
            return list(bag.fcurves)
    return list(getattr(action, "fcurves", ()))


def _new_fcurve(owner: object, data_path: str, index: int, group: str | None) -> bpy.types.FCurve:
    if isinstance(owner, bpy.types.Action):  # legacy API
        return owner.fcurves.new(data_path, index=index, action_group=group or "")
    fc = owner.fcurves.new(data_path, index=index)
    if group:
        grp = owner.groups.get(group) or owner.groups.new(group)
        fc.group = grp
    return fc


def write_channels(owner: object, data_path: str, frames: np.ndarray, values: np.ndarray,
                   group: str | None = None, interpolation: str = "LINEAR") -> list[bpy.types.FCurve]:
    """One F-curve per column of values (N, K) keyed at frames (N,), in bulk."""
    frames = np.asarray(frames, dtype=np.float32).reshape(-1)
    values = np.asarray(values, dtype=np.float32).reshape(len(frames), -1)
    n = len(frames)
    co = np.empty((n, 2), dtype=np.float32)
    co[:, 0] = frames
    interp_enum = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items[interpolation].value
    interp = np.full(n, interp_enum, dtype=np.int32)
    curves = []
    for k in range(values.shape[1]):
        fc = _new_fcurve(owner, data_path, k, group)
        fc.keyframe_points.add(n)
        co[:, 1] = values[:, k]
        fc.keyframe_points.foreach_set("co", co.ravel())
        fc.keyframe_points.foreach_set("interpolation", interp)
        fc.update()
        curves.append(fc)
    return curves


def write_bezier(owner: object, data_path: str, frames: np.ndarray, values: np.ndarray, left: np.ndarray,
                 right: np.ndarray, group: str | None = None) -> list[bpy.types.FCurve]:
    """Bezier keys with explicit (FREE) handles: frames (M,), values (M, K), handles (M, K, 2) as (frame,
    value) per key (model.key_handles): Blender evaluates exactly the curve they describe."""
    frames = np.asarray(frames, dtype=np.float32).reshape(-1)
    values = np.asarray(values, dtype=np.float32).reshape(len(frames), -1)
    n = len(frames)
    enums = bpy.types.Keyframe.bl_rna.properties
    bezier = np.full(n, enums["interpolation"].enum_items["BEZIER"].value, dtype=np.int32)
    free = np.full(n, enums["handle_left_type"].enum_items["FREE"].value, dtype=np.int32)
    curves = []
    for k in range(values.shape[1]):
        fc = _new_fcurve(owner, data_path, k, group)
        kp = fc.keyframe_points
        kp.add(n)
        kp.foreach_set("co", np.stack([frames, values[:, k]], axis=1).astype(np.float32).ravel())
        kp.foreach_set("interpolation", bezier)
        kp.foreach_set("handle_left_type", free)
        kp.foreach_set("handle_right_type", free)
        kp.foreach_set("handle_left", np.asarray(left[:, k], dtype=np.float32).ravel())
        kp.foreach_set("handle_right", np.asarray(right[:, k], dtype=np.float32).ravel())
        fc.update()
        curves.append(fc)
    return curves


def push_to_nla(id_block: bpy.types.ID) -> bpy.types.NlaTrack | None:
    """Keep the assigned action as a (muted) NLA track of its own and unassign it; returns the track.

    What a second Run on the same armature does before it assigns its new action: the previous take
    stays one click away in the NLA editor (unmute / solo it to play it) and in the action list."""
    anim = id_block.animation_data
    if anim is None or anim.action is None:
        return None
    action = anim.action
    slot = getattr(anim, "action_slot", None)
    track = anim.nla_tracks.new()
    track.name = action.name
    start = float(action.frame_range[0])
    strip = track.strips.new(action.name, int(start), action)
    if slot is not None and hasattr(strip, "action_slot"):
        strip.action_slot = slot
    track.mute = True
    anim.action = None
    return track


def read_channels(fcurves: Sequence[bpy.types.FCurve], data_path: str, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Keys of data_path[0..count) back as (frames (N,), values (N, count)); all channels must share frames."""
    by_index = {fc.array_index: fc for fc in fcurves if fc.data_path == data_path}
    if sorted(by_index) != list(range(count)):
        raise ValueError(f"missing F-curves for {data_path}")
    frames = None
    cols = []
    for k in range(count):
        kp = by_index[k].keyframe_points
        co = np.empty(len(kp) * 2, dtype=np.float32)
        kp.foreach_get("co", co)
        co = co.reshape(-1, 2)
        if frames is None:
            frames = co[:, 0]
        cols.append(co[:, 1])
    return frames, np.stack(cols, axis=1)
