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


def create_armature(scene: bpy.types.Scene, name: str, gender: str = "male",
                    collection: bpy.types.Collection | None = None, rest: np.ndarray | None = None) -> bpy.types.Object:
    """A new armature object with the 22 SMPL bones in rest pose (Z-up), identity object transform.

    ``rest`` (22, 3) SMPL-axes joints replace the gender's table (a shaped SMPL body); they are kept on
    the object (``mmd_rest_joints``) so the keys are written for that skeleton.
    """
    torch = deps.require_torch()
    if rest is None:
        rest_t = model.skeleton.rest_joints(gender, dtype=torch.float64)
    else:
        rest_t = torch.as_tensor(np.asarray(rest, dtype=np.float64).reshape(model.skeleton.NUM_JOINTS, 3))
    layout = model.rig_layout(rest_t)
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    (collection or scene.collection).objects.link(obj)
    obj["mmd_gender"] = gender
    if rest is not None:
        obj["mmd_rest_joints"] = rest_t.numpy().ravel()
    _build_bones(obj, layout)
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    arm.display_type = "OCTAHEDRAL"
    obj.show_in_front = True
    return obj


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
    """(22, 3, 3) rest orientation of each SMPL bone in armature space, as Blender has it (matrix_local)."""
    out = np.empty((model.skeleton.NUM_JOINTS, 3, 3))
    for j, name in enumerate(model.skeleton.JOINT_NAMES):
        out[j] = np.array(obj.data.bones[name].matrix_local.to_3x3())
    return out


def write_motion(obj: bpy.types.Object, result: "Motion", action_name: str, frame_start: float) -> bpy.types.Action:
    """Key the result (already at the scene rate) onto the armature as one new Action; one key per frame."""
    quat, loc = model.rig_channels(result.local_rot, result.trans, bone_rest_rotations(obj), rest_joints_of(obj))
    frames = frame_start + np.arange(quat.shape[0], dtype=np.float64)
    action, owner = anim.new_action(obj, action_name)
    try:
        for j, name in enumerate(model.skeleton.JOINT_NAMES):
            base = f'pose.bones["{name}"]'
            if j == 0:
                anim.write_channels(owner, f"{base}.location", frames, loc, group=name)
            anim.write_channels(owner, f"{base}.rotation_quaternion", frames, quat[:, j], group=name)
    except BaseException:
        obj.animation_data.action = None
        bpy.data.actions.remove(action)
        raise
    action["mmd_fps"] = float(result.fps)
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
    mesh.from_pydata(body.to_z_up().tolist(), [], body.polygons())
    mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
    mesh.update()
    ob = _bind(obj, collection, mesh)
    w = np.asarray(body.weights, dtype=np.float64)
    for j, name in enumerate(model.skeleton.JOINT_NAMES):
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
    for name in model.skeleton.JOINT_NAMES:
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
    for j, name in enumerate(model.skeleton.JOINT_NAMES):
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
               rest: np.ndarray | None = None) -> tuple[bpy.types.Object, bpy.types.Action]:
    """A new collection with a new armature keyed by the result; nothing is left behind if it fails.

    The result is resampled by time to the scene's frame rate and starts at frame_start (default: the
    current frame); the scene's end frame grows to show all of it. ``body`` (a model.body.mesh.BodyMesh)
    replaces the default body mesh and its rest joints build the armature; ``rest`` alone sets the skeleton.
    The result itself (at its own rate) is kept on the armature (see :func:`stored_motion`).
    """
    if frame_start is None:
        frame_start = scene.frame_current
    fps = takes.scene_fps(scene)
    original = result
    result = resample_result(result, fps)
    if body is not None:
        rest = body.rest_joints
    coll = takes.new_collection(scene, f"MMD {name}")
    try:
        obj = create_armature(scene, f"MMD {name}", gender, coll, rest=rest)
        action = write_motion(obj, result, name, frame_start)
        store_motion(obj, original, frame_start)
        if proxy_mesh:
            if body is None:
                add_proxy_mesh(obj, coll)
            else:
                add_proxy_mesh(obj, coll, body)
    except BaseException:
        takes.remove_collection(coll)
        raise
    last = int(np.ceil(frame_start + result.local_rot.shape[0] - 1))
    if scene.frame_end < last:
        scene.frame_end = last
    return obj, action


MOTION_PROP = "mmd_motion"


def store_motion(obj: bpy.types.Object, result: "Motion", frame_start: float) -> None:
    """Keep a motion exactly (its own dtype and rate) on the armature, so metrics can be recomputed later."""
    def arr(t):
        a = t.detach().cpu().numpy()
        return np.ascontiguousarray(a.astype(np.float32 if a.dtype == np.float32 else np.float64)).ravel()

    obj[MOTION_PROP] = {"fps": float(result.fps), "frames": int(result.local_rot.shape[0]),
                        "frame_start": float(frame_start), "local_rot": arr(result.local_rot),
                        "trans": arr(result.trans)}


def stored_motion(obj: bpy.types.Object) -> tuple["Motion", float] | None:
    """(the motion, scene frame it starts at) kept by :func:`store_motion`, or None."""
    if MOTION_PROP not in obj.keys():
        return None
    torch = deps.require_torch()
    d = obj[MOTION_PROP]
    n = int(d["frames"])

    def tensor(key: str, shape: tuple[int, ...]):
        prop = d[key]
        dtype = np.float32 if getattr(prop, "typecode", "d") == "f" else np.float64
        return torch.from_numpy(np.array(prop, dtype=dtype, copy=True).reshape(shape))

    res = model.Motion(tensor("local_rot", (n, 22, 3, 3)), tensor("trans", (n, 3)), float(d["fps"]), source=obj.name)
    return res, float(d["frame_start"])
