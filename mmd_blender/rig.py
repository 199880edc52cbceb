"""The SMPL armature and its keyframes: thin bpy layer over model.convert's rig math."""
from __future__ import annotations

import bmesh
import bpy
import numpy as np
from mathutils import Matrix, Vector

from . import anim, deps, takes
from .pipeline import resample_result
from .model_api import model

# Radii (metres) of the proxy body's limb capsules, by SMPL joint index; the rest use _RADIUS_DEFAULT.
_RADIUS = {0: 0.11, 3: 0.11, 6: 0.12, 9: 0.12, 12: 0.05, 15: 0.09, 1: 0.075, 2: 0.075, 4: 0.055, 5: 0.055,
           7: 0.04, 8: 0.04, 10: 0.03, 11: 0.03, 13: 0.05, 14: 0.05, 16: 0.045, 17: 0.045, 18: 0.04, 19: 0.04,
           20: 0.035, 21: 0.035}
_RADIUS_DEFAULT = 0.04
SKIN_COLOR = (0.8, 0.55, 0.4, 1.0)


RIG_DEFAULTS = {"naming": "blender", "root": True, "lift": True}  # the game-ready rig (model.rig_layout)
SMPL_RIG = {"naming": "smpl", "root": False, "lift": False}       # the plain SMPL skeleton (benchmark comparisons)


def create_armature(scene: bpy.types.Scene, name: str, gender: str = "male",
                    collection: bpy.types.Collection | None = None, rest: np.ndarray | None = None, *,
                    naming: str = "blender", root: bool = True, lift: bool = True) -> bpy.types.Object:
    """A new armature object with the 22 SMPL bones in rest pose (Z-up), identity object transform.

    ``rest`` (22, 3) SMPL-axes joints replace the gender's table (a shaped or performer-scaled SMPL body);
    they are kept on the object (``mmd_rest_joints``) so the keys are written for that skeleton. The
    default is the game-ready rig: Blender-style mirrorable names (thigh.L ...), a ``root`` bone at the
    origin (XY translation and yaw), the rest feet on z = 0; ``naming="smpl", root=False, lift=False`` is
    the plain SMPL skeleton (left_hip ..., pelvis near the origin).
    """
    torch = deps.require_torch()
    if rest is None:
        rest_t = model.skeleton.rest_joints(gender, dtype=torch.float64)
    else:
        rest_t = torch.as_tensor(np.asarray(rest, dtype=np.float64).reshape(model.skeleton.NUM_JOINTS, 3))
    layout = model.rig_layout(rest_t, naming=naming, root=root, lift=lift)
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    (collection or scene.collection).objects.link(obj)
    obj["mmd_gender"] = gender
    obj["mmd_naming"] = naming
    obj["mmd_root_bone"] = bool(root)
    obj["mmd_lift"] = float(layout.lift)
    if rest is not None:
        obj["mmd_rest_joints"] = rest_t.numpy().ravel()
    _build_bones(obj, layout)
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    arm.display_type = "OCTAHEDRAL"
    obj.show_in_front = True
    return obj


def bone_names(obj: bpy.types.Object) -> tuple[str, ...]:
    """The armature's 22 SMPL bone names in SMPL joint order (armatures made before namings: SMPL's)."""
    return model.bone_names(str(obj.get("mmd_naming", "smpl")))


def layout_of(obj: bpy.types.Object) -> "RigLayout":  # noqa: F821 (model.convert.RigLayout)
    """The model.rig_layout an armature of ours was built from (its skeleton, naming, root, lift)."""
    torch = deps.require_torch()
    return model.rig_layout(torch.as_tensor(rest_joints_of(obj)), naming=str(obj.get("mmd_naming", "smpl")),
                            root=bool(obj.get("mmd_root_bone", False)), lift=float(obj.get("mmd_lift", 0.0)))


def scale_of(obj: bpy.types.Object) -> float:
    """The skeleton scale of one of our armatures (its rest joints against the SMPL male's)."""
    torch = deps.require_torch()
    male = model.skeleton.rest_joints("male", dtype=torch.float64).numpy()
    rest = rest_joints_of(obj)
    return float(np.linalg.norm(rest[15] - rest[0]) / np.linalg.norm(male[15] - male[0]))


def is_ours(obj: bpy.types.Object | None) -> bool:
    """An armature this add-on made (Run can add a new action to it)."""
    if obj is None or obj.type != "ARMATURE":
        return False
    try:
        names = bone_names(obj)
    except ValueError:
        return False
    return all(n in obj.data.bones for n in names) and "mmd_gender" in obj.keys()


def _build_bones(obj: bpy.types.Object, layout: "RigLayout") -> None:  # noqa: F821 (model.convert.RigLayout)
    """Edit bones from the layout. Needs edit mode, entered through a temporary view-layer selection."""
    view_layer = bpy.context.view_layer
    prev_active = view_layer.objects.active
    prev_mode = bpy.context.mode
    if prev_mode != "OBJECT" and prev_active is not None:
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        ebs = obj.data.edit_bones
        bones = []
        for j, name in enumerate(layout.names):
            eb = ebs.new(name)
            eb.head = Vector(layout.heads[j])
            eb.tail = Vector(layout.tails[j])
            eb.align_roll(Vector(layout.roll_hints[j]))
            bones.append(eb)
        for j, p in enumerate(layout.parents):
            if p >= 0:
                bones[j].parent = bones[p]
                bones[j].use_connect = bool(layout.connected[j])
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        if prev_active is not None and prev_active.name in view_layer.objects:
            view_layer.objects.active = prev_active


def rest_joints_of(obj: bpy.types.Object) -> np.ndarray:
    """(22, 3) SMPL-axes rest joints the armature was built on (its own, else its gender's table)."""
    torch = deps.require_torch()
    if "mmd_rest_joints" in obj.keys():
        return np.array(obj["mmd_rest_joints"], dtype=np.float64, copy=True).reshape(model.skeleton.NUM_JOINTS, 3)
    gender = obj.get("mmd_gender", "male")
    return model.skeleton.rest_joints(gender if gender in model.skeleton.GENDERS else "male", dtype=torch.float64).numpy()


def bone_rest_rotations(obj: bpy.types.Object) -> np.ndarray:
    """(B, 3, 3) rest orientation of each bone in armature space, as Blender has it (matrix_local): the
    22 SMPL bones in SMPL order, then the root when the rig has one."""
    names = list(bone_names(obj)) + ([model.ROOT_NAME] if obj.get("mmd_root_bone", False) else [])
    out = np.empty((len(names), 3, 3))
    for j, name in enumerate(names):
        out[j] = np.array(obj.data.bones[name].matrix_local.to_3x3())
    return out


def write_motion(obj: bpy.types.Object, result: "Motion", action_name: str, frame_start: float, *,
                 in_place: bool = False, reduce_tol: float | None = None) -> bpy.types.Action:
    """Key the result (already at the scene rate) onto the armature as one new Action.

    One linear key per frame, or (``reduce_tol`` metres) few Bezier keys per bone that keep every bone
    head within the tolerance of the per-frame animation (model.reduce_rig_keys). ``in_place``: the root
    stays at the origin (rigs with a root bone)."""
    layout = layout_of(obj)
    b = bone_rest_rotations(obj)
    pose = model.rig_pose(result.local_rot, result.trans, layout, b, fps=float(result.fps), in_place=in_place)
    frames = frame_start + np.arange(pose.quat.shape[0], dtype=np.float64)
    names = bone_names(obj)
    channels = [(f'pose.bones["{names[j]}"].rotation_quaternion', names[j]) for j in range(model.skeleton.NUM_JOINTS)]
    channels.append((f'pose.bones["{names[0]}"].location', names[0]))
    if layout.root:
        channels += [(f'pose.bones["{model.ROOT_NAME}"].location', model.ROOT_NAME),
                     (f'pose.bones["{model.ROOT_NAME}"].rotation_quaternion', model.ROOT_NAME)]
    flat = pose.flat()
    groups = model.rig_groups(pose)
    keys = None
    if reduce_tol:
        keys, slope = model.reduce_rig_keys(pose, layout, b, tol=float(reduce_tol))
    action, owner = anim.new_action(obj, action_name)
    try:
        for g, ((path, group), (_, _, cols)) in enumerate(zip(channels, groups)):
            values = flat[:, cols]
            if keys is None:
                anim.write_channels(owner, path, frames, values, group=group)
            else:
                kk = keys[g]
                left, right = model.key_handles(kk, values[kk], slope[kk][:, cols], frames[kk])
                anim.write_bezier(owner, path, frames[kk], values[kk], left, right, group=group)
    except BaseException:
        obj.animation_data.action = None
        bpy.data.actions.remove(action)
        raise
    action["mmd_fps"] = float(result.fps)
    if keys is not None:
        action["mmd_key_fraction"] = float(model.key_fraction(pose, keys))
    action.use_fake_user = False
    return action


def add_proxy_mesh(obj: bpy.types.Object, collection: bpy.types.Collection,
                   body: "BodyMesh | None" = None) -> bpy.types.Object:  # noqa: F821 (model.body.mesh)
    """The armature's skinned body mesh: ``body`` when given (e.g. the user's SMPL mesh), else the bundled
    CC0 human re-posed onto the armature's rest skeleton, else (no asset) capsules."""
    if body is None:
        body = default_body(rest_joints_of(obj))
        if body is None:
            return add_capsule_mesh(obj, collection)
    return add_body_mesh(obj, collection, body)


_BODY_CACHE: dict[bytes, object] = {}


def default_body(rest: np.ndarray) -> "BodyMesh | None":  # noqa: F821
    """The bundled human fitted to rest joints (cached per skeleton); None when the asset is missing."""
    key = np.round(np.asarray(rest, dtype=np.float64), 6).tobytes()
    if key not in _BODY_CACHE:
        path = deps.assets_dir() / "body_mesh.npz"
        if not path.is_file():
            return None
        _BODY_CACHE.clear()  # one skeleton at a time is what a scene usually needs
        _BODY_CACHE[key] = model.load_body_mesh(rest, path)
    return _BODY_CACHE[key]


def add_body_mesh(obj: bpy.types.Object, collection: bpy.types.Collection,
                  body: "BodyMesh") -> bpy.types.Object:  # noqa: F821 (model.body.mesh.BodyMesh)
    """A mesh object from a model.body.mesh.BodyMesh (SMPL axes), one vertex group per SMPL bone, skinned."""
    mesh = bpy.data.meshes.new(f"{obj.name} body")
    # the mesh is in SMPL's rest pose; the game-ready rig's rest joints are lifted (feet on z = 0): follow them
    verts = np.asarray(body.to_z_up(), dtype=np.float64) + np.array([0.0, 0.0, float(layout_of(obj).lift)])
    mesh.from_pydata(verts.tolist(), [], body.polygons())
    mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
    mesh.update()
    ob = _bind(obj, collection, mesh)
    w = np.asarray(body.weights, dtype=np.float64)
    for j, name in enumerate(bone_names(obj)):
        vg = ob.vertex_groups[name]
        col = w[:, j]
        full = np.flatnonzero(col >= 1.0 - 1e-6)
        if len(full):
            vg.add(full.tolist(), 1.0, "REPLACE")
        for v in np.flatnonzero((col > 0.0) & (col < 1.0 - 1e-6)).tolist():
            vg.add([v], float(col[v]), "REPLACE")
    ob["mmd_body"] = body.source
    if body.notice:
        ob["mmd_body_notice"] = body.notice
    return ob


def _bind(obj: bpy.types.Object, collection: bpy.types.Collection, mesh: bpy.types.Mesh) -> bpy.types.Object:
    """Mesh object parented to the armature with its 22 vertex groups and an Armature modifier."""
    body = bpy.data.objects.new(f"{obj.name} body", mesh)
    collection.objects.link(body)
    for name in bone_names(obj):
        body.vertex_groups.new(name=name)
    body.parent = obj
    mod = body.modifiers.new("Armature", "ARMATURE")
    mod.object = obj
    body.color = SKIN_COLOR
    return body


def body_of(obj: bpy.types.Object) -> bpy.types.Object | None:
    """The skinned body mesh of an armature (None if it has none)."""
    for child in obj.children:
        if child.type == "MESH" and "mmd_body" in child.keys():
            return child
    return None


def add_capsule_mesh(obj: bpy.types.Object, collection: bpy.types.Collection) -> bpy.types.Object:
    """The fallback body (no mesh asset): one capsule per bone plus a sphere per joint, rigidly skinned."""
    bm = bmesh.new()
    deform = bm.verts.layers.deform.verify()
    for j, name in enumerate(bone_names(obj)):
        bone = obj.data.bones[name]
        radius = _RADIUS.get(j, _RADIUS_DEFAULT)
        length = bone.length
        head = bone.head_local.copy()
        mid = bone.matrix_local @ Matrix.Translation((0, length / 2, 0))
        if j == model.skeleton.HEAD:  # a skull rather than a limb
            made = bmesh.ops.create_uvsphere(bm, u_segments=16, v_segments=10, radius=length * 0.55, matrix=mid)
        else:
            tip = radius * 0.8 if j in (0, 3, 6, 9) else radius * 0.6
            made = bmesh.ops.create_cone(bm, cap_ends=True, segments=12, radius1=radius, radius2=tip, depth=length,
                                         matrix=mid @ Matrix.Rotation(-np.pi / 2, 4, "X"))
        sphere = bmesh.ops.create_uvsphere(bm, u_segments=12, v_segments=8, radius=radius * 1.05,
                                           matrix=Matrix.Translation(head))
        for v in made["verts"] + sphere["verts"]:
            v[deform][j] = 1.0
    mesh = bpy.data.meshes.new(f"{obj.name} body")
    bm.to_mesh(mesh)
    bm.free()
    for poly in mesh.polygons:
        poly.use_smooth = True
    body = _bind(obj, collection, mesh)
    body["mmd_body"] = "capsules"
    return body


def add_result(scene: bpy.types.Scene, result: "Motion", *, name: str, frame_start: float | None = None,
               gender: str = "male", proxy_mesh: bool = True, body: "BodyMesh | None" = None,  # noqa: F821
               rest: np.ndarray | None = None, raw: "Motion | None" = None, rig_options: dict | None = None,
               in_place: bool = False, reduce_tol: float | None = None,
               raw_action: bool = False) -> tuple[bpy.types.Object, bpy.types.Action]:
    """A new collection with a new armature keyed by the result; nothing is left behind if it fails.

    The result is resampled by time to the scene's frame rate and starts at frame_start (default: the
    current frame); the scene's end frame grows to show all of it. ``body`` (a model.body.mesh.BodyMesh)
    replaces the default body mesh and its rest joints build the armature; ``rest`` alone sets the skeleton
    (default: the result's, i.e. SMPL times Motion.scale). The result itself (at its own rate) is kept on the
    armature (see :func:`stored_motion`); ``raw`` (the result before cleanup) is kept beside it, and with
    ``raw_action`` also keyed as a second action "NAME raw" (fake user, per frame) so it stays one click away
    (what smoothing and key reduction do). ``rig_options``: create_armature's naming / root / lift (default:
    the game-ready rig).
    """
    if frame_start is None:
        frame_start = scene.frame_current
    if body is not None:
        rest = body.rest_joints
    elif rest is None and float(getattr(result, "scale", 1.0)) != 1.0:
        rest = result.rest_joints().double().numpy()
    coll = takes.new_collection(scene, f"MMD {name}")
    try:
        obj = create_armature(scene, f"MMD {name}", gender, coll, rest=rest, **{**RIG_DEFAULTS, **(rig_options or {})})
        action = key_result(scene, obj, result, name=name, frame_start=frame_start, raw=raw, in_place=in_place,
                            reduce_tol=reduce_tol, keep_previous=False, raw_action=raw_action)
        if proxy_mesh:
            if body is None:
                add_proxy_mesh(obj, coll)
            else:
                add_proxy_mesh(obj, coll, body)
    except BaseException:
        takes.remove_collection(coll)
        raise
    return obj, action


def key_result(scene: bpy.types.Scene, obj: bpy.types.Object, result: "Motion", *, name: str,
               frame_start: float | None = None, raw: "Motion | None" = None, in_place: bool = False,
               reduce_tol: float | None = None, keep_previous: bool = True, raw_action: bool = False) -> bpy.types.Action:
    """Key a result as a new action on an existing armature of ours (a second Run on the rig the animator
    works on): the previous action is kept as a muted NLA track (``keep_previous``), the new one is
    assigned. The result is resampled to the scene rate and keyed for the armature's own skeleton."""
    if frame_start is None:
        frame_start = scene.frame_current
    fps = takes.scene_fps(scene)
    keyed = resample_result(result, fps)
    if keep_previous:
        anim.push_to_nla(obj)
    action = write_motion(obj, keyed, name, frame_start, in_place=in_place, reduce_tol=reduce_tol)
    store_motion(obj, result, frame_start)
    if raw is not None:
        store_motion(obj, raw, frame_start, prop=RAW_MOTION_PROP)
    if raw is not None and raw_action:
        keep = obj.animation_data.action
        raw_action = write_motion(obj, resample_result(raw, fps), f"{action.name} raw", frame_start, in_place=in_place)
        raw_action.use_fake_user = True
        raw_action["mmd_raw_of"] = action.name
        obj.animation_data.action = keep
        if getattr(obj.animation_data, "action_slot", None) is None and hasattr(keep, "slots") and len(keep.slots):
            obj.animation_data.action_slot = keep.slots[0]
    last = int(np.ceil(frame_start + keyed.local_rot.shape[0] - 1))
    if scene.frame_end < last:
        scene.frame_end = last
    return action


MOTION_PROP = "mmd_motion"
RAW_MOTION_PROP = "mmd_motion_raw"


def store_motion(obj: bpy.types.Object, result: "Motion", frame_start: float, prop: str = MOTION_PROP) -> None:
    """Keep a motion exactly (its own dtype, rate and skeleton scale) on the armature, so metrics can be
    recomputed later (``prop``: MOTION_PROP for the keyed result, RAW_MOTION_PROP for the one before cleanup)."""
    def arr(t):
        a = t.detach().cpu().numpy()
        return np.ascontiguousarray(a.astype(np.float32 if a.dtype == np.float32 else np.float64)).ravel()

    obj[prop] = {"fps": float(result.fps), "frames": int(result.local_rot.shape[0]),
                 "frame_start": float(frame_start), "local_rot": arr(result.local_rot),
                 "trans": arr(result.trans), "scale": float(getattr(result, "scale", 1.0))}


def stored_motion(obj: bpy.types.Object, prop: str = MOTION_PROP) -> tuple["Motion", float] | None:
    """(the motion, scene frame it starts at) kept by :func:`store_motion`, or None."""
    if prop not in obj.keys():
        return None
    torch = deps.require_torch()
    d = obj[prop]
    n = int(d["frames"])

    def tensor(key: str, shape: tuple[int, ...]):
        p = d[key]
        dtype = np.float32 if getattr(p, "typecode", "d") == "f" else np.float64
        return torch.from_numpy(np.array(p, dtype=dtype, copy=True).reshape(shape))

    scale = float(d["scale"]) if "scale" in d else 1.0
    res = model.Motion(tensor("local_rot", (n, 22, 3, 3)), tensor("trans", (n, 3)), float(d["fps"]), source=obj.name,
                       scale=scale)
    return res, float(d["frame_start"])
