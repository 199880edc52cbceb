"""Retargeting onto the animator's own armature in Blender: the panel path, a real generated Rigify rig, the
mapping list (edit, save, load, a wrong entry), the CLI path. Bones are measured as Blender evaluates them."""
from __future__ import annotations

import json

import numpy as np
import pytest

import rig_specs as RS
from blender_rigs import build_armature, enable_rigify, rigify_rig
from blender_support import ROOT, synthetic_motion, write_recording

bpy = pytest.importorskip("bpy")

END_JOINTS = ("left_wrist", "right_wrist", "left_ankle", "right_ankle")


@pytest.fixture(scope="module")
def sample():
    from model.mocap.io import load_motion

    return load_motion(ROOT / "assets" / "sample_take.bvh")  # the sample's SMPL result, 499 frames at 60 fps


def add_source(scene, motion, frames: int | None = None):
    from mmd_blender import rig
    from model.body.motion import Motion

    if frames:
        motion = Motion(motion.local_rot[:frames], motion.trans[:frames], motion.fps, source="sample")
    obj, _ = rig.add_result(scene, motion, name="sample", proxy_mesh=False)
    return obj


def evaluated(scene, obj, frames) -> np.ndarray:
    """(F, M, 4, 4) world pose matrices of every bone of obj, as Blender evaluates them at each frame."""
    from mmd_blender import retarget

    w = np.array(obj.matrix_world)
    return np.stack([w @ retarget._evaluated_matrices(scene, obj, f) for f in frames])


def _angle(a, b):
    c = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def check(scene, obj, res, measure: dict[str, str] | None = None) -> dict:
    """Max over every frame: wrist/ankle error (cm) and mapped limb direction error (deg) against the scaled
    SMPL result, measured on Blender's evaluated bones (measure: SMPL joint -> the bone to measure instead,
    e.g. Rigify's DEF bones); quaternion sign flips in the keys."""
    from model.body import skeleton
    from model.mocap import target as T

    rm = res.motion
    frames = res.frame_start + np.arange(rm.num_frames)
    wp = evaluated(scene, obj, frames)
    order = {pb.name: i for i, pb in enumerate(obj.pose.bones)}
    names = {skeleton.JOINT_NAMES[j]: rm.rig.bones[b] for j, b in rm.mapping.items()}
    names.update(measure or {})
    J = {n: i for i, n in enumerate(skeleton.JOINT_NAMES)}
    heads = {n: wp[:, order[b], :3, 3] for n, b in names.items()}
    pos = max(float(np.linalg.norm(heads[n] - rm.smpl_positions[:, J[n]], axis=-1).max()) for n in END_JOINTS)
    axes = T.smpl_bone_axes(_rest(res))
    dirs = 0.0
    for n, b in names.items():
        j = J[n]
        if j == 0 or j in (3, 6, 9, 12, 15):
            continue
        c = rm.chords.get(j)
        if c is not None and skeleton.JOINT_NAMES[c] in names:
            d_t = heads[skeleton.JOINT_NAMES[c]] - heads[n]
            d_s = rm.smpl_positions[:, c] - rm.smpl_positions[:, j]
        else:
            d_t = wp[:, order[b], :3, 1]
            d_s = np.einsum("nab,b->na", rm.smpl_rotations[:, j] @ T.R0.T, axes[j])
        dirs = max(dirs, float(_angle(d_t, d_s).max()))
    from mmd_blender import anim

    curves = anim.action_fcurves(obj)
    flips = 0
    for path in {fc.data_path for fc in curves if fc.data_path.endswith("rotation_quaternion")}:
        q = anim.read_channels(curves, path, 4)[1]
        flips += int(np.sum(np.sum(q[1:] * q[:-1], -1) < 0))
    return {"pos_cm": 100 * pos, "dir_deg": dirs, "sign_flips": flips}


def _rest(res):
    import torch
    from model.body import skeleton

    return skeleton.rest_joints("male", dtype=torch.float64).numpy()


def rest_state(obj) -> np.ndarray:
    return np.array([np.array(b.matrix_local) for b in obj.data.bones])


def action_keys(action, obj=None) -> dict:
    """{(data_path, index): (frames, values)} of an action's F-curves (its first slot)."""
    from bpy_extras import anim_utils

    if hasattr(action, "layers") and action.slots:
        bag = anim_utils.action_get_channelbag_for_slot(action, action.slots[0])
        curves = list(bag.fcurves) if bag else []
    else:
        curves = list(action.fcurves)
    out = {}
    for fc in curves:
        co = np.empty(len(fc.keyframe_points) * 2, dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = co.reshape(-1, 2)
    return out


def idle_action(obj):
    """An action the animator already had on the rig: a few keys on two bones."""
    from mmd_blender import anim

    action, owner = anim.new_action(obj, "Idle")
    bone = obj.pose.bones[0].name
    anim.write_channels(owner, f'pose.bones["{bone}"].location', np.array([1.0, 10.0]),
                        np.array([[0, 0, 0], [0, 0.1, 0]]))
    return action


@pytest.mark.parametrize("name", RS.ALL_RIGS)
def test_panel_retarget_reproduces_the_result_on_every_frame(scene, sample, name):
    src = add_source(scene, sample)
    obj = build_armature(RS.build(name), scene)
    if name == "unity":  # Euler bones get Euler keys
        for pb in obj.pose.bones:
            pb.rotation_mode = "YXZ"
    rest_before = rest_state(obj)
    idle = idle_action(obj)
    idle_keys = action_keys(idle)
    s = scene.vr_mocap.retarget
    s.source = src
    s.target = obj  # picking the target detects its mapping
    assert {r.joint: r.bone for r in s.joints if r.bone} == RS.build(name).expected
    assert bpy.ops.vrmocap.retarget() == {"FINISHED"}
    action = obj.animation_data.action
    assert action is not idle and action.name == f"sample {obj.name}"
    fig = check(scene, obj, _last_result(obj, scene))
    assert fig["pos_cm"] < 2.0 and fig["dir_deg"] < 3.0 and fig["sign_flips"] == 0, fig
    # the rig's rest pose and its other action are untouched; the old action stays in the file
    assert np.array_equal(rest_state(obj), rest_before)
    assert idle.name in bpy.data.actions and idle.use_fake_user and action_keys(idle).keys() == idle_keys.keys()
    assert all(np.array_equal(action_keys(idle)[k], v) for k, v in idle_keys.items())
    keyed = {k[0].split('"')[1] for k in action_keys(action)}
    mapped = set(RS.build(name).expected.values())
    assert mapped <= keyed
    for extra in keyed - mapped:  # only carriers (bones between mapped ones) get keys, no fingers or twist bones
        assert mapped & {c.name for c in obj.data.bones[extra].children_recursive}, extra
    rot = "rotation_euler" if name == "unity" else "rotation_quaternion"
    assert all(p.endswith((rot, "location")) for p, _ in action_keys(action))


def _last_result(obj, scene):
    """Recompute the model's take for the checks (the same call the operator made)."""
    from mmd_blender import retarget

    src = next(o for o in scene.objects if retarget.is_result(o))
    mapping = json.loads(obj.animation_data.action[retarget.ACTION_PROP])["mapping"]
    motion, frame_start, rest, _ = retarget.source_motion(src, scene)
    rig_data = retarget.read_rig(obj)
    from model.mocap import target as T, target_map as TM

    idx = TM.resolve_target_map(mapping, rig_data)
    rm = T.retarget_to_rig(motion.local_rot.double().numpy(), motion.trans.double().numpy(), rest, rig_data, idx,
                           fps=motion.fps)
    return retarget.Retargeted(obj.animation_data.action, obj, rm, "", frame_start, [])


def test_apose_target_matches_the_tpose_target(scene, sample):
    from mmd_blender import retarget

    src = add_source(scene, sample, frames=200)
    t = build_armature(RS.build("cc_base"), scene, "T")
    a = build_armature(RS.build("cc_base", apose=True), scene, "A")
    rt, ra = retarget.retarget(scene, src, t), retarget.retarget(scene, src, a)
    frames = rt.frame_start + np.arange(rt.motion.num_frames)
    wt, wa = evaluated(scene, t, frames), evaluated(scene, a, frames)
    assert np.abs(wt[..., :3, 3] - wa[..., :3, 3]).max() < 1e-4  # every bone head, fingers and twist bones too
    assert check(scene, a, ra)["pos_cm"] < 2.0


@pytest.mark.slow
def test_rigify_generated_rig_is_keyed_on_its_fk_controls(scene, sample):
    if not enable_rigify():
        pytest.skip("this Blender has no Rigify")
    from mmd_blender import anim, retarget

    src = add_source(scene, sample, frames=120)
    rig, _meta = rigify_rig(scene)
    rest_before = rest_state(rig)
    det = retarget.detect(rig)
    assert det.preset == "rigify" and len(det.mapping) == 22
    assert det.mapping["pelvis"] == "torso" and det.mapping["left_shoulder"] == "upper_arm_fk.L"
    calls = []
    res = retarget.retarget(scene, src, rig, progress=lambda done, total: calls.append((done, total)))
    assert res.solve == "evaluated" and calls[-1] == (120, 120) and len(calls) > 5
    deform = {"left_wrist": "DEF-hand.L", "right_wrist": "DEF-hand.R", "left_ankle": "DEF-foot.L",
              "right_ankle": "DEF-foot.R", "left_elbow": "DEF-forearm.L", "right_elbow": "DEF-forearm.R",
              "left_shoulder": "DEF-upper_arm.L", "right_shoulder": "DEF-upper_arm.R", "left_hip": "DEF-thigh.L",
              "right_hip": "DEF-thigh.R", "left_knee": "DEF-shin.L", "right_knee": "DEF-shin.R",
              "left_foot": "DEF-toe.L", "right_foot": "DEF-toe.R"}
    fig = check(scene, rig, res, measure=deform)  # what the mesh follows
    assert fig["pos_cm"] < 2.0 and fig["dir_deg"] < 3.0 and fig["sign_flips"] == 0, fig
    paths = {fc.data_path for fc in anim.action_fcurves(rig)}
    assert not any(p.split('"')[1].startswith(("DEF-", "ORG-", "MCH-")) for p in paths)
    for side in ("L", "R"):
        for parent in ("upper_arm_parent", "thigh_parent"):
            frames, v = anim.read_channels(anim.action_fcurves(rig), f'pose.bones["{parent}.{side}"]["IK_FK"]', 1)
            assert np.all(v == 1.0)
    assert np.array_equal(rest_state(rig), rest_before)


def test_mapping_list_edit_save_load_and_a_wrong_entry(scene, sample, tmp_path):
    src = add_source(scene, sample, frames=30)
    obj = build_armature(RS.build("mixamo"), scene)
    s = scene.vr_mocap.retarget
    s.source, s.target = src, obj
    assert len(s.joints) == 22 and s.detected.startswith("Mixamo")
    path = tmp_path / "mixamo_map.json"
    assert bpy.ops.vrmocap.retarget_save_map(filepath=str(path)) == {"FINISHED"}
    saved = json.loads(path.read_text())
    assert saved == RS.build("mixamo").expected and list(saved)[0] == "pelvis"
    before = [(r.joint, r.bone) for r in s.joints]
    next(r for r in s.joints if r.joint == "left_elbow").bone = "mixamorig:RightForeArm"   # a wrong pick
    with pytest.raises(RuntimeError) as ei:
        bpy.ops.vrmocap.retarget()
    msg = str(ei.value).strip()
    assert "left_elbow and right_elbow both map to 'mixamorig:RightForeArm'" in msg and msg.count("\n") == 0
    assert obj.animation_data is None or obj.animation_data.action is None  # nothing was written
    assert bpy.ops.vrmocap.retarget_load_map(filepath=str(path)) == {"FINISHED"}
    assert [(r.joint, r.bone) for r in s.joints] == before  # reloads identically
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**saved, "head": "mixamorig:Skull"}))
    with pytest.raises(RuntimeError) as ei:
        bpy.ops.vrmocap.retarget_load_map(filepath=str(bad))
    assert "head -> 'mixamorig:Skull': no bone of that name" in str(ei.value)
    assert [(r.joint, r.bone) for r in s.joints] == before


def test_cli_target_rig_writes_the_same_keys_as_the_panel(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli, retarget

    # the character, saved in its own .blend
    bpy.ops.wm.read_homefile(use_empty=True)
    build_armature(RS.build("cc_base"), bpy.context.scene, "Character")
    rig_file = tmp_path / "character.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(rig_file))
    rec = tmp_path / "take.csv"
    write_recording(rec, synthetic_motion(n=61))
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps(RS.build("cc_base").expected))
    out = tmp_path / "out"
    rc = cli.main([str(rec), "-o", str(out), "--steps", "1", "--quiet", "--export", "blend,fbx,bvh",
                   "--target-rig", str(rig_file), "--target-object", "Character", "--map", str(mapping)])
    text = capsys.readouterr()
    assert rc == 0, text.out + text.err
    assert (out / "take.fbx").stat().st_size > 0 and "CC_Base_L_Hand" in (out / "take.bvh").read_text()
    bpy.ops.wm.open_mainfile(filepath=str(out / "take.blend"))
    scene = bpy.context.scene
    cli_target = bpy.data.objects["Character"]
    cli_keys = action_keys(cli_target.animation_data.action)
    src = next(o for o in scene.objects if retarget.is_result(o))
    # the panel path on the same result, onto a fresh copy of the character
    fresh = retarget.load_target(rig_file, "Character", scene)
    s = scene.vr_mocap.retarget
    s.source, s.target = src, fresh
    assert bpy.ops.vrmocap.retarget_load_map(filepath=str(mapping)) == {"FINISHED"}
    assert bpy.ops.vrmocap.retarget() == {"FINISHED"}
    panel_keys = action_keys(fresh.animation_data.action)
    assert cli_keys.keys() == panel_keys.keys() and len(cli_keys) > 22 * 4
    assert all(np.array_equal(cli_keys[k], panel_keys[k]) for k in cli_keys)


def test_cli_rejects_bad_target_options(addon, tmp_path, capsys):
    from mmd_blender import cli

    rc = cli.main(["x.csv", "-o", str(tmp_path), "--target-object", "Rig"])
    assert rc == 2 and "--target-object and --map need --target-rig" in capsys.readouterr().err
    rc = cli.main(["x.csv", "-o", str(tmp_path), "--target-rig", str(tmp_path / "none.blend")])
    assert rc == 2 and "none.blend: --target-rig: file not found" in capsys.readouterr().err


class _Layout:
    """Records what the panel draws: labels, properties, bone pickers (with their alert state), operators."""

    def __init__(self, log: list) -> None:
        object.__setattr__(self, "log", log)
        object.__setattr__(self, "alert", False)

    def __getattr__(self, name):
        if name in ("row", "column", "box", "split"):
            return lambda *a, **k: _Layout(self.log)
        if name == "label":
            return lambda text="", **k: self.log.append(("label", text))
        if name == "prop":
            return lambda data, prop, **k: self.log.append(("prop", prop))
        if name == "prop_search":
            return lambda data, prop, *a, text="", **k: self.log.append(("bone", text, getattr(data, prop), self.alert))
        if name == "operator":
            return lambda idname, **k: self.log.append(("operator", idname))
        return lambda *a, **k: None


def test_panel_shows_the_mapping_and_the_unmapped_joints(scene, sample):
    from types import SimpleNamespace

    from mmd_blender import panels

    src = add_source(scene, sample, frames=10)
    obj = build_armature(RS.build("unreal"), scene)
    s = scene.vr_mocap.retarget
    s.source, s.target = src, obj
    next(r for r in s.joints if r.joint == "left_foot").bone = ""
    log: list = []
    panels.VRMOCAP_PT_retarget.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    rows = [e for e in log if e[0] == "bone"]
    from model.body import skeleton

    assert [r[1] for r in rows] == list(skeleton.JOINT_NAMES)
    assert ("bone", "left_foot", "", True) in rows and ("bone", "left_wrist", "hand_l", False) in rows
    assert ("label", "Unmapped: left_foot") in log
    assert ("operator", "vrmocap.retarget") in log and ("prop", "target") in log
    from mmd_blender import ops_retarget

    assert {"REGISTER", "UNDO"} <= ops_retarget.VRMOCAP_OT_retarget.bl_options  # one undo step per Retarget
    assert any(e[0] == "label" and e[1].startswith("Unreal Engine mannequin (UE4 / UE5) (names), 22/22") for e in log)
