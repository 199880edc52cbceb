"""Takes in the scene: a collection with three keyframed empties (so the input is visible) that also
stores the take's arrays as ID properties (so Run MMD, Calibrate and saved .blend files have them exactly).
"""
from __future__ import annotations

import json

import bpy
import numpy as np

from . import anim, deps
from .pipeline import Take
from .model_api import model

PROP = "mmd_take"
DEVICES = ("head", "left", "right")
_DISPLAY = {"head": ("CUBE", 0.08), "left": ("ARROWS", 0.1), "right": ("ARROWS", 0.1)}
_FORMAT = 1


def _matrix_to_loc_quat(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) -> locations (N, 3) and sign-continuous quaternions wxyz (N, 4)."""
    torch = deps.require_torch()
    q = model.matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(m[:, :3, :3], dtype=np.float64)))
    q = model.make_quaternions_continuous(q)
    return m[:, :3, 3].copy(), q.numpy()


def new_collection(scene: bpy.types.Scene, name: str) -> bpy.types.Collection:
    """A new collection (unique name) linked under the scene's root collection."""
    coll = bpy.data.collections.new(name)
    scene.collection.children.link(coll)
    return coll


def _key_empties(coll: bpy.types.Collection, take: Take, frame_start: float, scene_fps: float) -> None:
    """(Re)write the three empties' animation from the take's joint transforms (what the model sees)."""
    frames = frame_start + np.arange(take.num_frames) / take.fps * scene_fps
    for k, dev in enumerate(DEVICES):
        obj = empty_for(coll, dev)
        if obj is None:
            shape, size = _DISPLAY[dev]
            obj = bpy.data.objects.new(f"{take.name} {dev}", None)
            obj.empty_display_type = shape
            obj.empty_display_size = size
            obj["mmd_device"] = dev
            coll.objects.link(obj)
        obj.rotation_mode = "QUATERNION"
        if obj.animation_data and obj.animation_data.action:
            old = obj.animation_data.action
            obj.animation_data.action = None
            if old.users == 0:
                bpy.data.actions.remove(old)
        loc, quat = _matrix_to_loc_quat(take.joints[:, k])
        action, owner = anim.new_action(obj, f"{take.name} {dev}")
        anim.write_channels(owner, "location", frames, loc, group="Object Transforms")
        anim.write_channels(owner, "rotation_quaternion", frames, quat, group="Object Transforms")
        obj.location = loc[0]
        obj.rotation_quaternion = quat[0]


def empty_for(coll: bpy.types.Collection, device: str) -> bpy.types.Object | None:
    for obj in coll.objects:
        if obj.get("mmd_device") == device:
            return obj
    return None


def store(coll: bpy.types.Collection, take: Take, frame_start: float) -> None:
    """Keep the take's arrays on its collection (saved with the .blend)."""
    data = {
        "format": _FORMAT,
        "name": take.name,
        "source": take.source,
        "kind": take.kind,
        "fps": float(take.fps),
        "frame_start": float(frame_start),
        "frames": take.num_frames,
        "joints": np.ascontiguousarray(take.joints, dtype=np.float64).ravel(),
    }
    if take.devices is not None:
        data["devices"] = np.ascontiguousarray(take.devices, dtype=np.float64).ravel()
    if take.offsets is not None:
        data["offsets"] = json.dumps(take.offsets)
    if take.info:  # what the loader detected (a calibration T-pose frame is used by Run's performer scale)
        data["info"] = json.dumps(take.info, default=str)
    coll[PROP] = data


def is_take(coll: bpy.types.Collection | None) -> bool:
    return coll is not None and PROP in coll.keys()


def load(coll: bpy.types.Collection) -> Take:
    """The take stored on a collection (ValueError if it holds none)."""
    if not is_take(coll):
        raise model.InputError(f"collection {coll.name!r} holds no MMD tracking take")
    d = coll[PROP]
    n = int(d["frames"])
    joints = np.asarray(d["joints"], dtype=np.float64).reshape(n, 3, 4, 4)
    devices = np.asarray(d["devices"], dtype=np.float64).reshape(n, 3, 4, 4) if "devices" in d else None
    offsets = json.loads(d["offsets"]) if "offsets" in d else None
    info = json.loads(d["info"]) if "info" in d else {}
    return Take(name=str(d["name"]), source=str(d["source"]), fps=float(d["fps"]), joints=joints, devices=devices,
                offsets=offsets, kind=str(d["kind"]), info=info)


def frame_start_of(coll: bpy.types.Collection) -> float:
    return float(coll[PROP]["frame_start"])


def scene_fps(scene: bpy.types.Scene) -> float:
    return scene.render.fps / scene.render.fps_base


def add_take(scene: bpy.types.Scene, take: Take, frame_start: float | None = None) -> bpy.types.Collection:
    """Show a take as three keyframed empties in a new collection and store it there; returns the collection."""
    if frame_start is None:
        frame_start = scene.frame_current
    coll = new_collection(scene, f"MMD input {take.name}")
    try:
        _key_empties(coll, take, frame_start, scene_fps(scene))
        store(coll, take, frame_start)
    except BaseException:
        remove_collection(coll)
        raise
    return coll


def replace_take(coll: bpy.types.Collection, take: Take, scene: bpy.types.Scene) -> None:
    """Overwrite a stored take (calibration) and re-key its empties."""
    start = frame_start_of(coll)
    _key_empties(coll, take, start, scene_fps(scene))
    store(coll, take, start)


def remove_collection(coll: bpy.types.Collection) -> None:
    """Delete a collection with its objects, their data and actions (undo a half-made result)."""
    for obj in list(coll.all_objects):
        data = obj.data
        action = obj.animation_data.action if obj.animation_data else None
        bpy.data.objects.remove(obj)
        if action is not None and action.users == 0:
            bpy.data.actions.remove(action)
        if data is not None and data.users == 0:
            if isinstance(data, bpy.types.Armature):
                bpy.data.armatures.remove(data)
            elif isinstance(data, bpy.types.Mesh):
                bpy.data.meshes.remove(data)
    for child in list(coll.children):
        remove_collection(child)
    bpy.data.collections.remove(coll)
