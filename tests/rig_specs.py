"""Test armatures for retargeting, built in code from bone lists (no downloads, nothing to license).

Each preset rig has the SMPL male rest proportions (times a scale) and the naming, hierarchy and extras of
the rig it imitates: Mixamo (with an FBX-style object transform: Y-up centimetres, rotated and scaled by
the object), Rigify's deform bones (twist segments inside the limb chains), the Rigify metarig, Unreal
(UE5: five spine bones, two neck bones, twist bones, root), Unity humanoid, Auto-Rig Pro (export bones,
twist bones), Character Creator (CC_Base_Hip carrying a CC_Base_Pelvis carrier and the waist), Blender
.L/.R names; plus a rig with unfamiliar names (only the topology fallback can map it) and an A-pose
variant of any of them. Bone rolls are random (seeded): the retarget must not depend on them.

``build(name)`` -> RigSpec (bones as (name, parent, head, tail, z_axis) in armature space, the object
matrix, the mapping the test expects); ``to_rig(spec)`` -> model.mocap.target.TargetRig. The Blender tests
create the same bones with edit bones and ``align_roll(z_axis)`` (tests/blender/test_retarget_blender.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

PRESET_RIGS = ("mixamo", "rigify_def", "rigify_metarig", "unreal", "unity", "auto_rig_pro", "cc_base", "blender_lr")
ALL_RIGS = PRESET_RIGS + ("unfamiliar",)

# role -> name per rig; {s} = side letter as the rig writes it, missing roles are absent from that rig
_L = {"L": ("L", "l", "Left", "left"), "R": ("R", "r", "Right", "right")}

NAMES = {
    "mixamo": dict(pelvis="mixamorig:Hips", spine1="mixamorig:Spine", spine2="mixamorig:Spine1",
                   spine3="mixamorig:Spine2", neck="mixamorig:Neck", head="mixamorig:Head",
                   head_end="mixamorig:HeadTop_End", collar="mixamorig:{Side}Shoulder", upper="mixamorig:{Side}Arm",
                   fore="mixamorig:{Side}ForeArm", hand="mixamorig:{Side}Hand", finger="mixamorig:{Side}Hand{F}{k}",
                   thigh="mixamorig:{Side}UpLeg", shin="mixamorig:{Side}Leg", foot="mixamorig:{Side}Foot",
                   toe="mixamorig:{Side}ToeBase", toe_end="mixamorig:{Side}Toe_End"),
    "rigify_def": dict(root="root", pelvis="DEF-spine", spine1="DEF-spine.001", spine2="DEF-spine.002",
                       spine3="DEF-spine.003", neck="DEF-spine.004", neck2="DEF-spine.005", head="DEF-spine.006",
                       collar="DEF-shoulder.{S}", upper="DEF-upper_arm.{S}", upper_seg="DEF-upper_arm.{S}.001",
                       fore="DEF-forearm.{S}", fore_seg="DEF-forearm.{S}.001", hand="DEF-hand.{S}",
                       finger="DEF-f_{f}.0{k}.{S}", thigh="DEF-thigh.{S}", thigh_seg="DEF-thigh.{S}.001",
                       shin="DEF-shin.{S}", shin_seg="DEF-shin.{S}.001", foot="DEF-foot.{S}", toe="DEF-toe.{S}",
                       pelvis_side="DEF-pelvis.{S}", breast="DEF-breast.{S}"),
    "rigify_metarig": dict(pelvis="spine", spine1="spine.001", spine2="spine.002", spine3="spine.003",
                           neck="spine.004", neck2="spine.005", head="spine.006", collar="shoulder.{S}",
                           upper="upper_arm.{S}", fore="forearm.{S}", hand="hand.{S}", finger="f_{f}.0{k}.{S}",
                           thigh="thigh.{S}", shin="shin.{S}", foot="foot.{S}", toe="toe.{S}", heel="heel.02.{S}",
                           pelvis_side="pelvis.{S}", breast="breast.{S}"),
    "unreal": dict(root="root", pelvis="pelvis", spine1="spine_01", spine1b="spine_02", spine2="spine_03",
                   spine2b="spine_04", spine3="spine_05", neck="neck_01", neck2="neck_02", head="head",
                   collar="clavicle_{s}", upper="upperarm_{s}", upper_twist="upperarm_twist_01_{s}",
                   fore="lowerarm_{s}", fore_twist="lowerarm_twist_01_{s}", hand="hand_{s}", finger="{f}_0{k}_{s}",
                   thigh="thigh_{s}", thigh_twist="thigh_twist_01_{s}", shin="calf_{s}", shin_twist="calf_twist_01_{s}",
                   foot="foot_{s}", toe="ball_{s}"),
    "unity": dict(pelvis="Hips", spine1="Spine", spine2="Chest", spine3="UpperChest", neck="Neck", head="Head",
                  collar="{Side}Shoulder", upper="{Side}UpperArm", fore="{Side}LowerArm", hand="{Side}Hand",
                  finger="{Side}{F}{Prox}", thigh="{Side}UpperLeg", shin="{Side}LowerLeg", foot="{Side}Foot",
                  toe="{Side}Toes"),
    "auto_rig_pro": dict(root="root.x", spine1="spine_01.x", spine2="spine_02.x", spine3="spine_03.x", neck="neck.x",
                         head="head.x", collar="shoulder.{s}", upper="arm_stretch.{s}", upper_twist="arm_twist.{s}",
                         fore="forearm_stretch.{s}", fore_twist="forearm_twist.{s}", hand="hand.{s}",
                         finger="c_{f}{k}.{s}", thigh="thigh_stretch.{s}", thigh_twist="thigh_twist.{s}",
                         shin="leg_stretch.{s}", shin_twist="leg_twist.{s}", foot="foot.{s}", toe="toes_01.{s}"),
    "cc_base": dict(root="CC_Base_BoneRoot", pelvis="CC_Base_Hip", pelvis_carrier="CC_Base_Pelvis",
                    spine1="CC_Base_Waist", spine2="CC_Base_Spine01", spine3="CC_Base_Spine02",
                    neck="CC_Base_NeckTwist01", neck2="CC_Base_NeckTwist02", head="CC_Base_Head",
                    collar="CC_Base_{S}_Clavicle", upper="CC_Base_{S}_Upperarm", upper_twist="CC_Base_{S}_UpperarmTwist01",
                    fore="CC_Base_{S}_Forearm", fore_twist="CC_Base_{S}_ForearmTwist01", hand="CC_Base_{S}_Hand",
                    finger="CC_Base_{S}_{F}{k}", thigh="CC_Base_{S}_Thigh", thigh_twist="CC_Base_{S}_ThighTwist01",
                    shin="CC_Base_{S}_Calf", shin_twist="CC_Base_{S}_CalfTwist01", foot="CC_Base_{S}_Foot",
                    toe="CC_Base_{S}_ToeBase"),
    "blender_lr": dict(pelvis="Hips", spine1="Spine", spine2="Chest", spine3="UpperChest", neck="Neck", head="Head",
                       collar="Shoulder.{S}", upper="UpperArm.{S}", fore="Forearm.{S}", hand="Hand.{S}",
                       finger="{F}{k}.{S}", thigh="Thigh.{S}", shin="Shin.{S}", foot="Foot.{S}", toe="Toe.{S}"),
}
# unfamiliar: every bone gets an opaque name (assigned in build), with twist segments and end bones
NAMES["unfamiliar"] = dict(root="r", pelvis="p", spine1="s1", spine1b="s1b", spine2="s2", spine3="s3", neck="n",
                           head="h", head_end="he", collar="c{S}", upper="u{S}", upper_seg="us{S}", fore="f{S}",
                           hand="w{S}", finger="d{f}{k}{S}", thigh="t{S}", shin="k{S}", shin_seg="ks{S}",
                           foot="a{S}", toe="o{S}", toe_end="oe{S}")

# the SMPL joint each role maps to ({side} resolved per side)
ROLE_JOINT = {"pelvis": "pelvis", "spine1": "spine1", "spine2": "spine2", "spine3": "spine3", "neck": "neck",
              "head": "head", "collar": "{side}_collar", "upper": "{side}_shoulder", "fore": "{side}_elbow",
              "hand": "{side}_wrist", "thigh": "{side}_hip", "shin": "{side}_knee", "foot": "{side}_ankle",
              "toe": "{side}_foot"}
# Auto-Rig Pro's export rig has no separate pelvis bone: root.x is the hips
PELVIS_ROLE = {"auto_rig_pro": "root"}
FINGERS = (("index", "Index", "Index"), ("middle", "Middle", "Middle"), ("ring", "Ring", "Ring"))


@dataclass
class RigSpec:
    name: str
    bones: list = field(default_factory=list)          # (name, parent name | None, head, tail, z_axis) armature space
    world: np.ndarray = field(default_factory=lambda: np.eye(4))
    expected: dict = field(default_factory=dict)       # smpl joint -> bone name

    def names(self) -> list[str]:
        return [b[0] for b in self.bones]


def smpl_points(scale: float = 1.0) -> np.ndarray:
    """(22, 3) SMPL male rest joints in the Z-up world (facing -Y, toes on the floor z = 0), times scale."""
    from model.body import skeleton
    from model.geom.frames import Y_UP_TO_Z_UP

    p = skeleton.rest_joints("male").double().numpy() @ Y_UP_TO_Z_UP.T
    p[:, 2] -= p[[10, 11], 2].min() - 0.02
    return p * scale


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = math.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k


def _fmt(pattern: str, side: str, **kw) -> str:
    s, l, word, _ = _L[side]
    return pattern.format(S=s, s=l, Side=word, **kw)


def build(name: str, *, apose: bool = False, scale: float | None = None, roll_seed: int | None = 0,
          proportions: dict | None = None) -> RigSpec:
    """A test rig (see the module docstring). apose: arms 40 deg down, legs 4 deg apart (rigid turns about
    the forward axis at the shoulder / hip joints, as an artist poses an A-pose). proportions: stretch
    factors for 'arms' / 'legs' / 'spine' (a character that is not shaped like SMPL)."""
    names = NAMES[name]
    if scale is None:
        scale = {"mixamo": 1.05, "unreal": 0.93, "cc_base": 1.1, "unity": 0.97}.get(name, 1.0)
    p = smpl_points(scale)
    if proportions:
        p = _stretch(p, proportions)
    rng = np.random.default_rng(roll_seed) if roll_seed is not None else None
    spec = RigSpec(name)
    up, fwd = np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0])

    def add(role: str, parent: str | None, head, tail, side: str | None = None, z=None, **kw) -> str | None:
        pattern = names.get(role)
        if pattern is None:
            return None
        bone = _fmt(pattern, side, **kw) if side else pattern
        head, tail = np.asarray(head, float), np.asarray(tail, float)
        d = (tail - head) / np.linalg.norm(tail - head)
        if z is None:
            z = fwd if abs(d[1]) < 0.7 else up
        z = np.asarray(z, float) - np.dot(z, d) * d
        if rng is not None:
            z = _rot(d, float(rng.uniform(-180, 180))) @ z
        spec.bones.append((bone, parent, head, tail, z))
        joint = ROLE_JOINT.get(role)
        if PELVIS_ROLE.get(name) == role:
            joint = "pelvis"
        if joint:
            spec.expected[joint.format(side="left" if side == "L" else "right")] = bone
        return bone

    def mid(a, b, t=0.5):
        return np.asarray(a) + t * (np.asarray(b) - np.asarray(a))

    root = add("root", None, [0, 0, 0], [0, 0.2 * scale, 0]) if name != "auto_rig_pro" else None
    if name == "auto_rig_pro":  # root.x is the hips bone itself
        pelvis = add("root", None, p[0], mid(p[0], p[3]))
    else:
        pelvis = add("pelvis", root, p[0], p[0] + (p[3] - p[0]) * 0.9 if name != "rigify_def" else mid(p[0], p[3]))
    leg_parent = add("pelvis_carrier", pelvis, p[0], p[0] - up * 0.1 * scale) or pelvis
    # spine chain (carriers split the segments)
    s1 = add("spine1", pelvis, p[3], p[6] if "spine1b" not in names else mid(p[3], p[6]))
    s1b = add("spine1b", s1, mid(p[3], p[6]), p[6])
    s2 = add("spine2", s1b or s1, p[6], p[9] if "spine2b" not in names else mid(p[6], p[9]))
    s2b = add("spine2b", s2, mid(p[6], p[9]), p[9])
    s3 = add("spine3", s2b or s2, p[9], p[12])
    nk = add("neck", s3, p[12], p[15] if "neck2" not in names else mid(p[12], p[15], 0.6))
    nk2 = add("neck2", nk, mid(p[12], p[15], 0.6), p[15])
    hd = add("head", nk2 or nk, p[15], p[15] + up * 0.2 * scale)
    add("head_end", hd, p[15] + up * 0.2 * scale, p[15] + up * 0.3 * scale)
    for side, (c, sh, el, wr, hip, kn, an, toe) in (("L", (13, 16, 18, 20, 1, 4, 7, 10)), ("R", (14, 17, 19, 21, 2, 5, 8, 11))):
        add("breast", s3, mid(p[9], p[c]) + fwd * 0.1 * scale, mid(p[9], p[c]) + fwd * 0.2 * scale, side)
        cl = add("collar", s3, p[c], p[sh], side)
        up_end = mid(p[sh], p[el]) if "upper_seg" in names else p[el]
        ua = add("upper", cl, p[sh], up_end, side)
        us = add("upper_seg", ua, up_end, p[el], side)
        add("upper_twist", ua, mid(p[sh], p[el], 0.3), mid(p[sh], p[el], 0.6), side)
        fore_end = mid(p[el], p[wr]) if "fore_seg" in names else p[wr]
        fa = add("fore", us or ua, p[el], fore_end, side)
        fs = add("fore_seg", fa, fore_end, p[wr], side)
        add("fore_twist", fa, mid(p[el], p[wr], 0.4), mid(p[el], p[wr], 0.8), side)
        hand_dir = (p[wr] - p[el]) / np.linalg.norm(p[wr] - p[el])
        hn = add("hand", fs or fa, p[wr], p[wr] + hand_dir * 0.08 * scale, side)
        for fi, (f, F, Prox) in enumerate(FINGERS):
            side_off = np.cross(hand_dir, up) * (fi - 1) * 0.02 * scale
            base = p[wr] + hand_dir * 0.09 * scale + side_off
            prev = hn
            for k in (1, 2, 3):
                h0 = base + hand_dir * 0.03 * (k - 1) * scale
                prev = add("finger", prev, h0, h0 + hand_dir * 0.028 * scale, side, f=f, F=F, k=k,
                           Prox=("Proximal", "Intermediate", "Distal")[k - 1]) or prev
        add("pelvis_side", pelvis, p[0], mid(p[0], p[hip]) + up * 0.05 * scale, side)
        th_end = mid(p[hip], p[kn]) if "thigh_seg" in names else p[kn]
        th = add("thigh", leg_parent, p[hip], th_end, side)
        ts = add("thigh_seg", th, th_end, p[kn], side)
        add("thigh_twist", th, mid(p[hip], p[kn], 0.3), mid(p[hip], p[kn], 0.7), side)
        sh_end = mid(p[kn], p[an]) if "shin_seg" in names else p[an]
        sn = add("shin", ts or th, p[kn], sh_end, side)
        ss = add("shin_seg", sn, sh_end, p[an], side)
        add("shin_twist", sn, mid(p[kn], p[an], 0.3), mid(p[kn], p[an], 0.7), side)
        ft = add("foot", ss or sn, p[an], p[toe], side)
        tb = add("toe", ft, p[toe], p[toe] + fwd * 0.06 * scale, side)
        add("toe_end", tb, p[toe] + fwd * 0.06 * scale, p[toe] + fwd * 0.08 * scale, side)
        add("heel", ft, p[an] - up * 0.07 * scale + np.array([0.03, 0.05, 0]) * scale,
            p[an] - up * 0.07 * scale + np.array([-0.03, 0.05, 0]) * scale, side)
    if apose:
        _apose(spec)
    if name == "unfamiliar":  # opaque names, shuffled order
        order = np.random.default_rng(7).permutation(len(spec.bones))
        rename = {b[0]: f"bone_{int(i):03d}" for b, i in zip(spec.bones, order)}
        spec.bones = [(rename[n], rename.get(par) if par else None, h, t, z) for n, par, h, t, z in spec.bones]
        spec.expected = {j: rename[b] for j, b in spec.expected.items()}
    if name == "mixamo":  # FBX import: armature data Y-up centimetres, the object turns it up and scales it
        to_data = np.diag([100.0, 100.0, 100.0]) @ _rot([1, 0, 0], -90)
        spec.bones = [(n, par, to_data @ h, to_data @ t, to_data @ z) for n, par, h, t, z in spec.bones]
        spec.world = np.eye(4)
        spec.world[:3, :3] = _rot([1, 0, 0], 90) * 0.01
    if name == "unreal":  # a character placed away from the origin
        spec.world = np.eye(4)
        spec.world[:3, 3] = (1.5, 0.5, 0.0)
    return spec


def _stretch(p: np.ndarray, f: dict) -> np.ndarray:
    """Lengthen limb chains about their roots (factors per 'arms', 'legs', 'spine')."""
    p = p.copy()
    from model.body import skeleton
    parents = skeleton.PARENTS
    groups = {"legs": (4, 5, 7, 8, 10, 11), "arms": (18, 19, 20, 21), "spine": (3, 6, 9, 12, 15)}
    rest = p.copy()
    for j in range(1, 22):
        off = rest[j] - rest[parents[j]]
        k = next((f.get(g, 1.0) for g, js in groups.items() if j in js), 1.0)
        p[j] = p[parents[j]] + off * k
    return p


def _apose(spec: RigSpec) -> None:
    """Turn the T-pose rig into an A-pose: each arm (upper arm and everything below) 40 deg down, each leg
    4 deg out, rigidly about the shoulder / hip joint and the forward axis, as an artist poses one."""
    fwd = np.array([0.0, -1.0, 0.0])
    names = spec.names()
    parents = {b[0]: b[1] for b in spec.bones}

    def below(bone: str, top: str) -> bool:
        while bone is not None:
            if bone == top:
                return True
            bone = parents[bone]
        return False

    for joint, deg in (("left_shoulder", -40.0), ("right_shoulder", 40.0), ("left_hip", 4.0), ("right_hip", -4.0)):
        top = spec.expected[joint]
        pivot = spec.bones[names.index(top)][2]
        r = _rot(fwd, deg)
        spec.bones = [(n, par, pivot + r @ (h - pivot), pivot + r @ (t - pivot), r @ z) if below(n, top)
                      else (n, par, h, t, z) for n, par, h, t, z in spec.bones]


def to_rig(spec: RigSpec):
    """The spec as a model.mocap.target.TargetRig (the rest matrices Blender would build)."""
    from model.mocap.target import TargetRig

    names = spec.names()
    parents = [names.index(b[1]) if b[1] else -1 for b in spec.bones]
    return TargetRig.from_bones(spec.name, names, parents, [b[2] for b in spec.bones], [b[3] for b in spec.bones],
                                [b[4] for b in spec.bones], world=spec.world)
