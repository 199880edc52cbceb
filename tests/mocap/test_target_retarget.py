"""Retargeting SMPL onto other armatures (model/mocap/target.py, target_map.py), without Blender.

The test rigs (tests/rig_specs.py) have SMPL's proportions with the naming, hierarchy, extra bones, bone
rolls and object transforms of the rigs they imitate, so after leg-length scaling the retargeted rig must
reproduce the SMPL result; `pose_rig` evaluates the keyed bases with Blender's pose rule.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import rig_specs as RS
from model.body import skeleton
from model.errors import JointMapError
from model.geom.rotations_np import euler_to_matrix, quat_to_matrix
from model.mocap import target as T
from model.mocap import target_map as TM
from model.mocap.io import load_motion
from helpers import ROOT

SMPL = skeleton.JOINT_NAMES
END_JOINTS = (20, 21, 7, 8)            # wrists, ankles
LIMBS = (1, 2, 4, 5, 7, 8, 10, 11, 13, 14, 16, 17, 18, 19, 20, 21)


@pytest.fixture(scope="module")
def sample():
    """The bundled sample's SMPL result (the ground truth of assets/sample_take.bvh), 499 frames at 60 fps."""
    m = load_motion(ROOT / "assets" / "sample_take.bvh")
    rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()
    return m.local_rot.double().numpy(), m.trans.double().numpy(), rest, m.fps


def run(spec, sample, mapping=None, **kw):
    rig = RS.to_rig(spec)
    idx = TM.resolve_target_map(mapping or spec.expected, rig)
    lr, tr, rest, fps = sample
    rm = T.retarget_to_rig(lr, tr, rest, rig, idx, fps=fps, **kw)
    wp = T.pose_rig(rig, {b: rm.rotations[:, i] for i, b in enumerate(rm.keyed)}, {rm.root_bone: rm.root_location})
    return rig, idx, rm, wp


def figures(rig, idx, rm, wp, rest) -> dict:
    """Max over every frame: wrist/ankle position error (cm), mapped bone direction error (deg), how much a
    bone's per-frame turn differs from its SMPL joint's (deg), the largest per-frame basis turn (deg)."""
    heads = wp[..., :3, 3]
    pos = max(float(np.linalg.norm(heads[:, idx[j]] - rm.smpl_positions[:, j], axis=-1).max()) for j in END_JOINTS)
    axes = T.smpl_bone_axes(rest)
    frames = T.bone_frames(wp)
    dirs, turn = 0.0, 0.0
    for j, b in idx.items():
        if j in LIMBS:
            c = rm.chords[j]
            if c is not None:
                d_t, d_s = heads[:, idx[c]] - heads[:, b], rm.smpl_positions[:, c] - rm.smpl_positions[:, j]
            else:
                d_t, d_s = frames[:, b, :, 1], np.einsum("nab,b->na", rm.smpl_rotations[:, j] @ T.R0.T, axes[j])
            dirs = max(dirs, float(_angle(d_t, d_s).max()))
        f, g = frames[:, b], rm.smpl_rotations[:, j]
        dt = f[1:] @ np.swapaxes(f[:-1], -1, -2)
        dg = g[1:] @ np.swapaxes(g[:-1], -1, -2)
        turn = max(turn, float(_rot_angle(np.swapaxes(dt, -1, -2) @ dg).max()))
    q = rm.rotations
    step = float(np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], -1)), 0, 1))).max())
    flips = int(np.sum(np.sum(q[1:] * q[:-1], -1) < 0))
    return {"pos_cm": 100 * pos, "dir_deg": dirs, "turn_deg": turn, "max_step_deg": step, "sign_flips": flips}


def _angle(a, b):
    c = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def _rot_angle(r):
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("apose", [False, True], ids=["tpose", "apose"])
@pytest.mark.parametrize("name", RS.ALL_RIGS)
def test_detection_maps_all_22_joints(name, apose):
    spec = RS.build(name, apose=apose)
    det = TM.detect_target_map(RS.to_rig(spec))
    assert det.mapping == spec.expected and len(det.mapping) == 22
    assert det.method == ("topology" if name == "unfamiliar" else "names"), det.notes
    if name != "unfamiliar":
        assert det.preset == name


@pytest.mark.parametrize("name", RS.ALL_RIGS)
def test_topology_alone_finds_the_same_joints(name):
    """The fallback on its own maps every test rig (twist segments, carriers, end bones, fingers, heels)."""
    for apose in (False, True):
        spec = RS.build(name, apose=apose)
        rig = RS.to_rig(spec)
        assert TM.target_map_names(rig, TM.topology_map(rig)) == spec.expected, (name, apose)


@pytest.mark.parametrize("name", RS.ALL_RIGS)
def test_retarget_reproduces_the_smpl_result_on_every_frame(name, sample):
    rig, idx, rm, wp = run(RS.build(name), sample)
    fig = figures(rig, idx, rm, wp, sample[2])
    assert fig["pos_cm"] < 2.0 and fig["dir_deg"] < 3.0, fig
    assert fig["turn_deg"] < 0.5 and fig["sign_flips"] == 0 and fig["max_step_deg"] < 30.0, fig
    # root motion scaled by the leg-length ratio, the target placed at its object's location
    assert rm.scale == pytest.approx(T.leg_length(rig, idx) / T.smpl_leg_length(sample[2]))
    assert np.allclose(rm.smpl_positions[0, 0] - rig.world[:3, 3],
                       rm.scale * T.smpl_fk(sample[0][:1], sample[1][:1], sample[2])[0][0, 0])


def test_apose_target_gets_the_tpose_result(sample):
    """Every bone head and tail (fingers, toes, twist bones included) lands where the T-pose rig's does."""
    for name in ("mixamo", "rigify_def", "cc_base", "unfamiliar"):
        rig_t, _, _, wt = run(RS.build(name), sample)
        rig_a, _, _, wa = run(RS.build(name, apose=True), sample)
        tails = lambda w, r: w[..., :3, 3] + T.bone_frames(w)[..., :, 1] * (r.lengths * np.cbrt(np.linalg.det(r.world[:3, :3])))[:, None]  # noqa: E731
        assert np.abs(wt[..., :3, 3] - wa[..., :3, 3]).max() < 1e-4, name
        assert np.abs(tails(wt, rig_t) - tails(wa, rig_a)).max() < 1e-4, name


def test_bone_rolls_do_not_change_the_result(sample):
    *_, w1 = run(RS.build("unity", roll_seed=1), sample)
    *_, w2 = run(RS.build("unity", roll_seed=2), sample)
    *_, w0 = run(RS.build("unity", roll_seed=None), sample)
    assert np.abs(w1[..., :3, 3] - w2[..., :3, 3]).max() < 1e-6 and np.abs(w1[..., :3, 3] - w0[..., :3, 3]).max() < 1e-6


def test_other_proportions_keep_directions(sample):
    """A character shaped unlike SMPL still points every bone like SMPL (positions then differ, by design)."""
    spec = RS.build("mixamo", proportions={"arms": 1.15, "legs": 0.9, "spine": 1.1})
    rig, idx, rm, wp = run(spec, sample)
    fig = figures(rig, idx, rm, wp, sample[2])
    assert fig["dir_deg"] < 3.0 and fig["sign_flips"] == 0
    heads = wp[..., :3, 3]
    for j in (7, 8):  # the legs set the scale: ankles stay close, the hands (longer arms) cannot
        assert np.linalg.norm(heads[:, idx[j]] - rm.smpl_positions[:, j], axis=-1).max() < 0.02


def test_scale_root_off_keeps_metric_root_motion(sample):
    rig, idx, rm, _ = run(RS.build("cc_base"), sample, scale_root=False)
    assert rm.scale == 1.0


@pytest.mark.parametrize("entry, message", [
    ({"left_elbo": "mixamorig:LeftForeArm"}, "unknown SMPL joint name(s) left_elbo"),
    ({"left_elbow": "mixamorig:LeftForArm"}, "left_elbow -> 'mixamorig:LeftForArm': no bone of that name in the armature "
                                             "(did you mean 'mixamorig:LeftForeArm'?)"),
    ({"left_elbow": "mixamorig:HeadTop_End"}, "left_elbow -> 'mixamorig:HeadTop_End' is not below left_shoulder -> "
                                              "'mixamorig:LeftArm' in the armature"),
    ({"left_elbow": "mixamorig:RightForeArm"}, "left_elbow and right_elbow both map to 'mixamorig:RightForeArm'"),
    ({"right_elbow": "mixamorig:LeftForeArm"}, "left_elbow and right_elbow both map to 'mixamorig:LeftForeArm'"),
    ({"left_hip": "mixamorig:RightUpLeg", "right_hip": "mixamorig:LeftUpLeg", "left_knee": "mixamorig:RightLeg",
      "right_knee": "mixamorig:LeftLeg", "left_ankle": "mixamorig:RightFoot", "right_ankle": "mixamorig:LeftFoot",
      "left_foot": "mixamorig:RightToeBase", "right_foot": "mixamorig:LeftToeBase"}, "left/right look swapped"),
    ({"pelvis": "mixamorig:HeadTop_End"}, "left_hip -> 'mixamorig:LeftUpLeg' is not below pelvis -> "
                                          "'mixamorig:HeadTop_End'; map the pelvis to the bone that carries the whole body"),
    ({"left_wrist": None}, "required SMPL joints unmapped: left_wrist"),
])
def test_a_wrong_manual_entry_gives_one_clear_line(entry, message):
    spec = RS.build("mixamo")
    mapping = dict(spec.expected)
    for k, v in entry.items():
        if v is None:
            mapping.pop(k)
        else:
            mapping[k] = v
    with pytest.raises(JointMapError) as ei:
        TM.resolve_target_map(mapping, RS.to_rig(spec))
    text = str(ei.value)
    assert message in text and "\n" not in text and text.startswith("mixamo: ")


def test_saved_mapping_reloads_identically(tmp_path):
    spec = RS.build("cc_base")
    rig = RS.to_rig(spec)
    det = TM.detect_target_map(rig)
    path = TM.write_target_map(tmp_path / "cc.json", det.mapping)
    assert TM.read_target_map(path) == det.mapping
    assert list(json.loads(path.read_text())) == [n for n in SMPL if n in det.mapping]  # SMPL order
    assert TM.resolve_target_map(path, rig) == TM.resolve_target_map(det.mapping, rig)
    partial = {k: v for k, v in det.mapping.items() if k not in ("left_foot", "neck")}
    TM.write_target_map(tmp_path / "partial.json", partial)
    assert TM.read_target_map(tmp_path / "partial.json") == partial
    # the importers' built-in map format is the same: the Mixamo BVH map drives a Mixamo armature
    mix = RS.to_rig(RS.build("mixamo"))
    assert TM.target_map_names(mix, TM.resolve_target_map("mixamo", mix)) == RS.build("mixamo").expected


def test_unmapped_optional_joints_fold_into_their_parents(sample):
    """No toes, collars or neck mapped: still within the tolerances on the wrists and ankles (the chords
    skip the missing joints and the per-frame swing folds their motion into the bone above)."""
    spec = RS.build("unreal")
    mapping = {k: v for k, v in spec.expected.items() if k not in ("left_foot", "right_foot", "neck", "spine2")}
    rig, idx, rm, wp = run(spec, sample, mapping=mapping)
    heads = wp[..., :3, 3]
    for j in (7, 8, 15):
        assert np.linalg.norm(heads[:, idx[j]] - rm.smpl_positions[:, j], axis=-1).max() < 0.02
    assert rm.chords[9] == 15 and rm.chords[3] == 9


@pytest.mark.parametrize("mode", T.ROTATION_MODES)
def test_rotation_channels_rebuild_the_rotation(mode):
    rng = np.random.default_rng(3)
    q = np.cumsum(rng.normal(size=(300, 4)) * 0.04, 0) + [1.0, 0, 0, 0]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    prop, v = T.rotation_channels(q, mode)
    if prop == "rotation_quaternion":
        m = quat_to_matrix(v)
    elif prop == "rotation_axis_angle":
        m = quat_to_matrix(np.concatenate([np.cos(v[:, :1] / 2), np.sin(v[:, :1] / 2) * v[:, 1:]], -1))
    else:  # Blender's order XYZ applies X first: R = Rz Ry Rx; rotation_euler holds (x, y, z)
        m = euler_to_matrix(np.degrees(v[:, ["XYZ".index(a) for a in mode[::-1]]]), mode[::-1])
    assert np.abs(m - quat_to_matrix(q)).max() < 1e-9
    if prop == "rotation_euler":  # continuous: no 2 pi jumps
        assert np.abs(np.diff(v, axis=0)).max() < np.pi


def test_a_connected_pelvis_moves_through_its_unconnected_parent(sample):
    """Blender ignores location keys on a connected bone: the root motion goes on the bone above it."""
    spec = RS.build("unreal")
    rig = RS.to_rig(spec)
    pelvis = rig.index("pelvis")
    connected = tuple(i == pelvis for i in range(len(rig.bones)))
    rig = T.TargetRig(rig.name, rig.bones, rig.parents, rig.rest, rig.lengths, rig.world, connected)
    idx = TM.resolve_target_map(spec.expected, rig)
    lr, tr, rest, fps = sample
    rm = T.retarget_to_rig(lr, tr, rest, rig, idx, fps=fps)
    assert rig.bones[rm.root_bone] == "root"
    wp = T.pose_rig(rig, {b: rm.rotations[:, i] for i, b in enumerate(rm.keyed)}, {rm.root_bone: rm.root_location})
    assert figures(rig, idx, rm, wp, rest)["pos_cm"] < 2.0


def test_a_side_bone_does_not_carry_the_chain(sample):
    """Rigify-like: the spine1 bone is a side bone (the chest hangs from the pelvis bone directly). Its bend
    is folded into the pelvis (aimed at the chest), so the hands and feet stay within the tolerance."""
    spec = RS.build("mixamo")
    spec.bones = [(n, "mixamorig:Hips" if n == "mixamorig:Spine1" else p, h, t, z) for n, p, h, t, z in spec.bones]
    rig, idx, rm, wp = run(spec, sample)
    assert rm.chords[0] == 6 and rm.chords[3] is None  # pelvis aims at spine2, spine1 uses its own axis
    fig = figures(rig, idx, rm, wp, sample[2])
    assert fig["pos_cm"] < 2.0 and fig["dir_deg"] < 3.0, fig
