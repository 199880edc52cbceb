"""Blender side of the retarget test rigs (not collected): armatures from tests/rig_specs.py bone lists, and a
real Rigify rig generated from Rigify's basic human metarig moved onto SMPL's proportions.

Imports bpy only inside the functions (the test modules importorskip it first).
"""
from __future__ import annotations

import numpy as np

from rig_specs import RigSpec, smpl_points


def build_armature(spec: RigSpec, scene, name: str | None = None):
    """An armature object with the spec's bones (edit bones + align_roll), object matrix = spec.world."""
    import bpy
    from mathutils import Matrix, Vector

    arm = bpy.data.armatures.new(name or spec.name)
    obj = bpy.data.objects.new(name or spec.name, arm)
    scene.collection.objects.link(obj)
    obj.matrix_world = Matrix([list(r) for r in spec.world])
    with _edit(obj):
        ebs = {}
        for bone, parent, head, tail, z in spec.bones:
            eb = arm.edit_bones.new(bone)
            eb.head, eb.tail = Vector(head), Vector(tail)
            eb.align_roll(Vector(z))
            ebs[bone] = eb
        for bone, parent, *_ in spec.bones:
            if parent:
                ebs[bone].parent = ebs[parent]
                ebs[bone].use_connect = False
    return obj


class _edit:
    """Edit mode on one object through a temporary active object."""

    def __init__(self, obj):
        self.obj = obj

    def __enter__(self):
        import bpy

        vl = bpy.context.view_layer
        self.prev = vl.objects.active
        if bpy.context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        vl.objects.active = self.obj
        bpy.ops.object.mode_set(mode="EDIT")
        return self.obj

    def __exit__(self, *exc):
        import bpy

        bpy.ops.object.mode_set(mode="OBJECT")
        bpy.context.view_layer.objects.active = self.prev
        return False


# metarig bone -> (SMPL joint at its head, SMPL joint at its tail, or a tail offset)
_METARIG = {
    "spine": (0, 3), "spine.001": (3, 6), "spine.002": (6, 9), "spine.003": (9, 12), "spine.004": (12, "n1"),
    "spine.005": ("n1", 15), "spine.006": (15, "top"),
    "shoulder.L": (13, 16), "upper_arm.L": (16, 18), "forearm.L": (18, 20), "hand.L": (20, "hl"),
    "shoulder.R": (14, 17), "upper_arm.R": (17, 19), "forearm.R": (19, 21), "hand.R": (21, "hr"),
    "thigh.L": (1, 4), "shin.L": (4, 7), "foot.L": (7, 10), "toe.L": (10, "tl"),
    "thigh.R": (2, 5), "shin.R": (5, 8), "foot.R": (8, 11), "toe.R": (11, "tr"),
}


def enable_rigify():
    """Rigify (bundled with Blender) enabled, or None when this Blender has none."""
    import addon_utils

    try:
        if not addon_utils.check("rigify")[1]:
            addon_utils.enable("rigify", default_set=True, handle_error=None)
        return addon_utils.check("rigify")[1]
    except Exception:  # noqa: BLE001 (no Rigify: the test skips)
        return None


def rigify_rig(scene, scale: float = 1.0):
    """A Rigify rig generated from the basic human metarig with its joints moved onto SMPL's rest joints."""
    import bpy
    from mathutils import Vector

    p = smpl_points(scale)
    pts = {j: p[j] for j in range(22)}
    up, fwd = np.array([0, 0, 1.0]), np.array([0, -1.0, 0])
    pts["n1"] = p[12] + 0.5 * (p[15] - p[12])
    pts["top"] = p[15] + up * 0.2 * scale
    for side, el, wr, toe in (("l", 18, 20, 10), ("r", 19, 21, 11)):
        d = (p[wr] - p[el]) / np.linalg.norm(p[wr] - p[el])
        pts["h" + side] = p[wr] + d * 0.08 * scale
        pts["t" + side] = p[toe] + fwd * 0.06 * scale
    bpy.ops.object.armature_basic_human_metarig_add()
    meta = bpy.context.active_object
    with _edit(meta):
        ebs = meta.data.edit_bones
        connected = {eb.name: eb.use_connect for eb in ebs}  # Rigify reads its chains from these
        for eb in ebs:
            eb.use_connect = False
        for name, (a, b) in _METARIG.items():
            eb = ebs[name]
            eb.head, eb.tail = Vector(pts[a]), Vector(pts[b])
            hint = fwd if abs((pts[b] - pts[a])[1]) < 0.7 * np.linalg.norm(pts[b] - pts[a]) else up
            eb.align_roll(Vector(hint if not name.startswith(("upper_arm", "forearm", "hand")) else -up))
        for side, s in (("L", 1), ("R", -1)):
            heel = ebs[f"heel.02.{side}"]
            ankle = pts[7 if side == "L" else 8]
            heel.head = Vector(ankle + np.array([0.03 * s, 0.05, -ankle[2] + 0.01]))
            heel.tail = Vector(ankle + np.array([0.09 * s, 0.05, -ankle[2] + 0.01]))
            pv = ebs[f"pelvis.{side}"]
            pv.head = Vector(p[0])
            pv.tail = Vector(p[0] + np.array([0.1 * s, -0.1, 0.12]) * scale)
            br = ebs[f"breast.{side}"]
            br.head = Vector(p[9] + np.array([0.1 * s, -0.05, 0.0]) * scale)
            br.tail = Vector(p[9] + np.array([0.1 * s, -0.15, 0.0]) * scale)
        for eb in ebs:
            eb.use_connect = connected[eb.name]
    bpy.ops.pose.rigify_generate()
    rig = bpy.context.active_object
    meta.hide_set(True)
    return rig, meta
