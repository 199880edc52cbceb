"""Retarget an MMD result onto the animator's own armature: thin bpy layer over model.mocap.target.

Reads the target's rest data (bone.matrix_local, parents, lengths, the object's matrix) into a
model.TargetRig, asks the model for the take on it, and keys one new Action on the target:

- plain rigs (no constraints on the keyed bones' parent chains): the model's basis rotations are keyed
  directly, on the mapped bones and on the carriers between them (identity: they keep their rest pose);
- constraint rigs (Rigify's controls, Auto-Rig Pro's): the bases are solved against Blender's *evaluated*
  parents, SMPL level by level (pelvis, then hips and spine1, ...), so whatever the constraints do, every
  mapped bone ends where the model asked; carriers and MCH bones get no keys. A preset's constant
  properties (Rigify's IK_FK = 1: the limbs follow the FK controls) are keyed first.

Keys go in each bone's own rotation mode; root motion is keyed as the pelvis bone's location. The
target's rest pose is never touched (no edit mode); its previously assigned action stays in the file (it
gets a fake user if nothing else uses it) and other actions are not modified.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np

from . import anim, deps, takes
from .model_api import model

Progress = Callable[[int, int], None]
ACTION_PROP = "mmd_retarget"  # on the new action: source, target, mapping, method


@dataclass
class Retargeted:
    """What a retarget wrote."""

    action: bpy.types.Action
    target: bpy.types.Object
    motion: object               # model.RigMotion
    solve: str                   # "plain" (model bases keyed) or "evaluated" (solved against the evaluated rig)
    frame_start: float
    keyed_bones: list[str]


def read_rig(obj: bpy.types.Object) -> "model.TargetRig":
    """An armature object's rest data as a model.TargetRig (nothing is changed)."""
    if obj is None or obj.type != "ARMATURE":
        raise model.OptionError(f"{getattr(obj, 'name', obj)!r} is not an armature object")
    bones = obj.data.bones
    names = [b.name for b in bones]
    index = {n: i for i, n in enumerate(names)}
    rest = np.empty((len(bones), 4, 4))
    for i, b in enumerate(bones):
        rest[i] = np.array(b.matrix_local)
    return model.TargetRig(
        obj.name, tuple(names), tuple(index[b.parent.name] if b.parent else -1 for b in bones), rest,
        np.array([b.length for b in bones]), np.array(obj.matrix_world), tuple(bool(b.use_connect) for b in bones))


def is_result(obj: bpy.types.Object | None) -> bool:
    """An MMD result armature (it keeps its SMPL motion)."""
    from . import rig

    return obj is not None and obj.type == "ARMATURE" and rig.MOTION_PROP in obj.keys()


def source_motion(source: bpy.types.Object, scene: bpy.types.Scene):
    """(motion at the scene's rate, scene frame it starts at, SMPL rest joints (22, 3), take name)."""
    from . import pipeline, rig

    if not is_result(source):
        raise model.OptionError(f"{getattr(source, 'name', source)!r} is not an MMD result armature "
                                "(run MMD or import a motion first)")
    motion, frame_start = rig.stored_motion(source)
    motion = pipeline.resample_result(motion, takes.scene_fps(scene))
    action = source.animation_data.action if source.animation_data else None
    name = action.name if action is not None else source.name
    return motion, frame_start, rig.rest_joints_of(source), name


def detect(obj: bpy.types.Object) -> "model.Detection":
    """The detected mapping of an armature (names, else topology); JointMapError if neither works."""
    return model.detect_target_map(read_rig(obj))


def needs_evaluation(obj: bpy.types.Object, bones: list[str]) -> bool:
    """True when constraints or drivers can move the given bones or their parents (the model's plain
    parenting would not be what Blender shows)."""
    pose = obj.pose
    check = set()
    for name in bones:
        b = obj.data.bones[name]
        while b is not None:
            check.add(b.name)
            b = b.parent
    for name in check:
        if any(c.enabled and c.influence > 0 for c in pose.bones[name].constraints):
            return True
    ad = obj.animation_data
    if ad is not None and any(d.data_path.startswith("pose.bones") for d in ad.drivers):
        return True
    return False


def _path(bone: str, prop: str) -> str:
    return f'pose.bones["{bpy.utils.escape_identifier(bone)}"].{prop}'


def _write_rotation(owner, obj, bone: str, frames: np.ndarray, quat: np.ndarray) -> None:
    pb = obj.pose.bones[bone]
    prop, values = model.rotation_channels(quat, pb.rotation_mode)
    anim.write_channels(owner, _path(bone, prop), frames, values, group=bone)


def _protect_previous(obj: bpy.types.Object) -> tuple[bpy.types.Action | None, bool]:
    """(the action assigned before, whether it was given a fake user: it would be lost on save once the new
    action replaces it and nothing else uses it)."""
    ad = obj.animation_data
    prev = ad.action if ad is not None else None
    if prev is not None and not prev.use_fake_user and prev.users <= 1:
        prev.use_fake_user = True
        return prev, True
    return prev, False


def retarget(scene: bpy.types.Scene, source: bpy.types.Object, target: bpy.types.Object,
             mapping: dict[str, str] | str | Path | None = None, *, properties: dict | None = None,
             name: str | None = None, scale_root: bool = True, progress: Progress | None = None,
             solve: str = "auto") -> Retargeted:
    """Key the MMD result ``source`` onto the armature ``target`` as one new Action (see the module docstring).

    mapping: {smpl_joint: bone} / a JSON file / None (detect). properties: {bone: {prop: value}} keyed as
    constants (None: those of the preset the mapping follows). solve: "auto", "plain" or "evaluated".
    Nothing is left behind if it fails.
    """
    deps.require_torch()
    if solve not in ("auto", "plain", "evaluated"):
        raise model.OptionError(f"solve must be auto, plain or evaluated, got {solve!r}")
    motion, frame_start, rest, take = source_motion(source, scene)
    rig_data = read_rig(target)
    if mapping is None:
        det = model.detect_target_map(rig_data)
        mapping = det.mapping
        if properties is None:
            properties = det.properties
    elif not isinstance(mapping, dict):
        mapping = model.read_target_map(mapping)
    idx = model.resolve_target_map(dict(mapping), rig_data)
    if properties is None:
        properties = model.target_map_properties(dict(mapping), rig_data)
    properties = {b: {k: float(v) for k, v in props.items() if k in target.pose.bones[b].keys()}
                  for b, props in (properties or {}).items() if b in target.pose.bones}
    rm = model.retarget_to_rig(motion.local_rot.detach().cpu().numpy(), motion.trans.detach().cpu().numpy(), rest,
                               rig_data, idx, fps=float(motion.fps), scale_root=scale_root)
    bones = rig_data.bones
    mapped = [bones[b] for b in rm.keyed if b in set(idx.values())]
    if solve == "auto":
        solve = "evaluated" if needs_evaluation(target, mapped) else "plain"
    frames = frame_start + np.arange(rm.num_frames, dtype=np.float64)
    if solve == "plain":
        channels = {b: rm.rotations[:, slot] for slot, b in enumerate(rm.keyed)}
        root_loc = rm.root_location
        if progress:
            progress(1, 1)
    else:
        channels, root_loc = _solve_evaluated(target, rm, idx, properties, progress)
    prev, protected = _protect_previous(target)
    action, owner = anim.new_action(target, name or f"{take} {target.name}")
    try:
        for bone, props in properties.items():
            for prop, value in props.items():
                anim.write_channels(owner, f'pose.bones["{bpy.utils.escape_identifier(bone)}"]'
                                    f'["{bpy.utils.escape_identifier(prop)}"]', frames[[0, -1]],
                                    np.full((2, 1), value), group=bone)
        for b, quat in channels.items():
            _write_rotation(owner, target, bones[b], frames, quat)
        anim.write_channels(owner, _path(bones[rm.root_bone], "location"), frames, root_loc,
                            group=bones[rm.root_bone])
    except BaseException:
        target.animation_data.action = prev
        bpy.data.actions.remove(action)
        if protected:
            prev.use_fake_user = False
        raise
    action[ACTION_PROP] = json.dumps({"source": source.name, "target": target.name, "solve": solve,
                                      "scale": rm.scale, "mapping": model.target_map_names(rig_data, idx),
                                      "properties": properties})
    action.use_fake_user = False
    last = int(np.ceil(frames[-1]))
    if scene.frame_end < last:
        scene.frame_end = last
    scene.frame_set(scene.frame_current)
    return Retargeted(action, target, rm, solve, float(frame_start), [bones[b] for b in channels])


# constraint types that never change a bone's rotation (a plain parent stays plain through them)
_ROTATION_NEUTRAL = {"COPY_SCALE", "LIMIT_SCALE", "MAINTAIN_VOLUME", "COPY_LOCATION", "LIMIT_LOCATION",
                     "LIMIT_DISTANCE"}


def _turns(obj: bpy.types.Object, bone: str) -> bool:
    """Whether constraints can turn this bone away from what its parent and basis say."""
    return any(c.enabled and c.influence > 0 and c.type not in _ROTATION_NEUTRAL
               for c in obj.pose.bones[bone].constraints)


def _evaluated_matrices(scene: bpy.types.Scene, obj: bpy.types.Object, frame: float | None = None) -> np.ndarray:
    """(M, 4, 4) armature-space pose matrices of every bone as Blender evaluates them (at a frame, or now)."""
    if frame is not None:
        scene.frame_set(int(round(frame)), subframe=float(frame - round(frame)))
    else:
        bpy.context.view_layer.update()
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    buf = np.empty(len(ev.pose.bones) * 16, dtype=np.float32)
    ev.pose.bones.foreach_get("matrix", buf)
    return buf.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # Blender stores columns


def _solve_evaluated(obj, rm, idx, properties, progress):
    """Bases of the mapped bones solved against Blender's evaluated parents, frame by frame, SMPL depth by
    depth. A bone whose parents up to its nearest mapped ancestor turn only by parenting takes the model's
    plain basis (no evaluation needed); the others read their parent from the evaluated rig. The rig's
    own pose and action are put back afterwards. Returns ({bone index: (N, 4) quaternions}, root location)."""
    from mathutils import Matrix, Quaternion

    rig_data = rm.rig
    bones = rig_data.bones
    mapped = set(idx.values())
    order = {pb.name: i for i, pb in enumerate(obj.pose.bones)}
    plain, solved = {}, []
    for b in mapped:
        chain = [b]
        for a in rig_data.ancestors(b):
            chain.append(a)
            if a in mapped:
                break
        anchor = chain[-1] if chain[-1] in mapped and chain[-1] != b else None
        if anchor is not None and b != rm.root_bone and not any(_turns(obj, bones[c]) for c in chain[:-1]):
            plain[b] = rm.rotations[:, rm.slot(b)]
        else:
            solved.append(b)
    levels = sorted({rm.levels[b] for b in solved})
    n = rm.num_frames
    quats = {b: np.empty((n, 4)) for b in solved}
    root_loc = rm.root_location.copy()
    pbs = obj.pose.bones
    touched = sorted(mapped | {rm.root_bone})
    saved = {b: pbs[bones[b]].matrix_basis.copy() for b in touched}
    saved_props = {(b, k): pbs[b][k] for b, props in properties.items() for k in props}
    ad = obj.animation_data
    saved_action = ad.action if ad is not None else None
    saved_nla = ad.use_nla if ad is not None else None
    try:
        if ad is not None:
            ad.action = None      # nothing may override the values set below
            ad.use_nla = False
        for (b, k), _ in saved_props.items():
            pbs[b][k] = properties[b][k]
        rel = {b: Matrix(np.linalg.inv(rig_data.rest[rig_data.parents[b]]) @ rig_data.rest[b])
               if rig_data.parents[b] >= 0 else Matrix(rig_data.rest[b]) for b in solved}
        by_level = [[b for b in solved if rm.levels[b] == level] for level in levels]
        for t in range(n):
            for b, q in plain.items():
                pbs[bones[b]].matrix_basis = Quaternion(q[t]).to_matrix().to_4x4()
            for group in by_level:
                mats = _evaluated_matrices(None, obj)
                for b in group:
                    p = rig_data.parents[b]
                    base = Matrix(mats[order[bones[p]]]) @ rel[b] if p >= 0 else rel[b]
                    basis = base.inverted() @ Matrix(rm.pose[t, rm.slot(b)])
                    loc, rot, _scale = basis.decompose()   # a parent's scale is not the bone's
                    quats[b][t] = tuple(rot)
                    if b == rm.root_bone:
                        root_loc[t] = tuple(loc)
                        pbs[bones[b]].matrix_basis = Matrix.LocRotScale(loc, rot, None)
                    else:
                        pbs[bones[b]].matrix_basis = rot.to_matrix().to_4x4()
            if progress and (t % 8 == 0 or t == n - 1):
                progress(t + 1, n)
    finally:
        for b, m in saved.items():
            pbs[bones[b]].matrix_basis = m
        for (b, k), v in saved_props.items():
            pbs[b][k] = v
        if ad is not None:
            ad.action = saved_action
            ad.use_nla = saved_nla
    out = dict(plain)
    for b in solved:
        out[b] = model.continuous_quaternions(quats[b])
    return out, root_loc


def evaluated_heads(scene: bpy.types.Scene, obj: bpy.types.Object, frames, bones: list[str]) -> np.ndarray:
    """(len(frames), len(bones), 3) world positions of bone heads as Blender evaluates them."""
    order = {pb.name: i for i, pb in enumerate(obj.pose.bones)}
    out = np.empty((len(frames), len(bones), 3))
    world = np.array(obj.matrix_world)
    for t, f in enumerate(frames):
        mats = _evaluated_matrices(scene, obj, f)
        sel = mats[[order[b] for b in bones]]
        out[t] = sel[:, :3, 3] @ world[:3, :3].T + world[:3, 3]
    return out


# ----------------------------------------------------------------------------------------------
# the CLI's target: an armature appended from a .blend, exported after the retarget

def load_target(path: str | Path, object_name: str | None, scene: bpy.types.Scene) -> bpy.types.Object:
    """Append an armature (and the objects parented to or deformed by it) from a .blend into the scene."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "No such file", str(path))
    if path.suffix.lower() != ".blend":
        raise model.InputError(f"{path}: --target-rig must be a .blend file")
    with bpy.data.libraries.load(str(path), link=False) as (src, dst):
        names = list(src.objects)
        dst.objects = names
    loaded = [o for o in dst.objects if o is not None]
    arms = [o for o in loaded if o.type == "ARMATURE"]
    if object_name:
        target = next((o for o in arms if o.name == object_name or o.name.split(".")[0] == object_name), None)
    else:
        target = arms[0] if len(arms) == 1 else None
    if target is None:
        for o in loaded:
            bpy.data.objects.remove(o)
        what = f"no armature object named {object_name!r}" if object_name else \
            f"{len(arms)} armature objects; name one with --target-object"
        raise model.InputError(f"{path}: {what} (armatures: {', '.join(o.name for o in arms) or 'none'})")

    def belongs(o: bpy.types.Object) -> bool:
        p = o
        while p is not None:
            if p == target:
                return True
            p = p.parent
        return any(m.type == "ARMATURE" and m.object == target for m in getattr(o, "modifiers", ()))

    keep = [o for o in loaded if belongs(o)]
    for o in loaded:
        if o not in keep:
            bpy.data.objects.remove(o)
    coll = takes.new_collection(scene, f"Target {target.name}")
    for o in keep:
        coll.objects.link(o)
    return target


def export_fbx(path: Path, target: bpy.types.Object) -> None:
    """The target armature and its meshes, with the retargeted animation."""
    _enable("io_scene_fbx")
    objs = [target] + [o for o in bpy.context.scene.objects if o.parent == target and o.type == "MESH"]
    _select(objs, target)
    bpy.ops.export_scene.fbx(filepath=str(path), use_selection=True, object_types={"ARMATURE", "MESH"},
                             bake_anim=True, add_leaf_bones=False, bake_anim_use_all_actions=False,
                             bake_anim_use_nla_strips=False, axis_forward="-Z", axis_up="Y")


def export_bvh(path: Path, target: bpy.types.Object, scene: bpy.types.Scene, frame_start: int, frame_end: int) -> None:
    """The target armature's animation as BVH (Blender's exporter)."""
    _enable("io_anim_bvh")
    _select([target], target)
    bpy.ops.export_anim.bvh(filepath=str(path), frame_start=int(frame_start), frame_end=int(frame_end),
                            rotate_mode="NATIVE", root_transform_only=False)


def _select(objs, active) -> None:
    vl = bpy.context.view_layer
    for o in vl.objects:
        o.select_set(False)
    for o in objs:
        o.select_set(True)
    vl.objects.active = active


def _enable(module: str) -> None:
    import addon_utils

    if not addon_utils.check(module)[1]:
        addon_utils.enable(module, default_set=False, handle_error=None)


def cli_options(target_rig: str | None, target_object: str | None, map_file: str | None) -> dict | None:
    """The CLI's --target-rig / --target-object / --map as options (None without --target-rig); bad
    combinations and unreadable maps raise InputError before any file is converted."""
    if target_rig is None:
        if target_object or map_file:
            raise model.InputError("--target-object and --map need --target-rig FILE.blend")
        return None
    path = Path(target_rig)
    if not path.is_file():
        raise model.InputError(f"{path}: --target-rig: file not found")
    if path.suffix.lower() != ".blend":
        raise model.InputError(f"{path}: --target-rig must be a .blend file")
    mapping = model.read_target_map(map_file) if map_file else None
    return {"path": path, "object": target_object, "mapping": mapping}


def cli_retarget(scene: bpy.types.Scene, source: bpy.types.Object, opts: dict, name: str) -> Retargeted:
    """The CLI path: append the target, retarget the result onto it (the same call as the panel's)."""
    target = load_target(opts["path"], opts["object"], scene)
    return retarget(scene, source, target, opts["mapping"], name=name)
