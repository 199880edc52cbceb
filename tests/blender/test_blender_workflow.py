"""The animator's workflow in Blender: detection reported, the game-ready rig (root, floor, mirrorable
names, in place), Run onto an existing rig, Bezier key reduction as Blender evaluates it."""
from __future__ import annotations

import numpy as np
import pytest

from blender_support import ROOT, synthetic_motion, write_recording

bpy = pytest.importorskip("bpy")

SAMPLE = ROOT / "assets" / "sample_vr_recording.csv"


def heads(obj, frame: int, names) -> np.ndarray:
    sc = bpy.context.scene
    sc.frame_set(frame)
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    return np.array([list(ev.matrix_world @ ev.pose.bones[n].head) for n in names])


def add_take(scene, motion, name="walk"):
    from mmd_blender import pipeline, takes

    take = pipeline.take_from_motion(motion, name, f"{name}.npz")
    coll = takes.add_take(scene, take, frame_start=1)
    scene.vr_mocap.take = coll
    return coll


def test_cli_reports_detection_and_every_loader_warning(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli

    rc = cli.main([str(SAMPLE), "-o", str(tmp_path / "out"), "--quiet", "--steps", "1"])
    err = capsys.readouterr().err
    assert rc == 0, err
    line = next(ln for ln in err.splitlines() if ln.startswith("detected: "))
    assert "sample_vr_recording.csv: convention unity (" in line and "offsets quest (" in line and "confidence" in line
    assert any(ln.startswith("cleanup: sample_vr_recording.csv: performer scale") for ln in err.splitlines())
    # a recording with a 0.5 s dropout: the loader's warning reaches stderr
    rec = tmp_path / "gap.csv"
    write_recording(rec, synthetic_motion(n=240), rate_hz=60.0)
    lines = rec.read_text().splitlines()
    rec.write_text("\n".join(lines[:100] + lines[130:]) + "\n")
    assert cli.main([str(rec), "-o", str(tmp_path / "out2"), "--quiet", "--steps", "1"]) == 0
    err = capsys.readouterr().err
    assert any(ln.startswith("warning: gap.csv:") and "no valid tracking" in ln for ln in err.splitlines()), err


def test_game_rig_root_floor_and_in_place(scene):
    from mmd_blender import rig
    from model.body.motion import Motion

    motion = synthetic_motion(n=90)
    obj, action = rig.add_result(scene, motion, name="walk", frame_start=1, proxy_mesh=False, in_place=True)
    names = rig.bone_names(obj)
    assert names[1] == "thigh.L" and names[17] == "upper_arm.R" and "root" in obj.data.bones
    root = obj.data.bones["root"]
    assert root.parent is None and obj.data.bones["pelvis"].parent == root
    assert np.allclose(root.head_local, 0.0)
    rest_feet = min(obj.data.bones[n].head_local.z for n in ("toe.L", "toe.R"))
    assert abs(rest_feet) < 0.03  # the rest pose stands on z = 0
    assert max(np.abs(heads(obj, f, [names[0]])[0, :2]).max() for f in range(1, 91, 7)) < 0.01  # in place
    # the same motion not in place: the body walks, the root under it
    obj2, _ = rig.add_result(scene, Motion(motion.local_rot, motion.trans, motion.fps), name="walk2", frame_start=1,
                             proxy_mesh=False)
    h = heads(obj2, 80, [names[0], "root"])
    assert np.linalg.norm(h[0, :2] - h[1, :2]) < 1e-4 and abs(h[1, 2]) < 1e-6 and np.linalg.norm(h[0, :2]) > 0.3


def test_paste_flipped_mirrors_a_left_elbow_onto_the_right(scene, tmp_path):
    from mathutils import Quaternion

    from mmd_blender import rig

    obj = rig.create_armature(scene, "mirror")
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.object.mode_set(mode="POSE")
    try:
        obj.pose.bones["upper_arm.L"].rotation_quaternion = Quaternion((0.0, 0.3, 1.0), 0.6)
        obj.pose.bones["forearm.L"].rotation_quaternion = Quaternion((0.3, 0.5, 0.2), 0.9)
        picked = [obj.pose.bones["upper_arm.L"], obj.pose.bones["forearm.L"]]
        for pb in obj.pose.bones:
            pb.select = pb in picked
        with bpy.context.temp_override(active_object=obj, object=obj, selected_pose_bones=picked):
            assert bpy.ops.pose.copy() == {"FINISHED"}
            assert bpy.ops.pose.paste(flipped=True) == {"FINISHED"}
        bpy.context.view_layer.update()
        left = np.array(obj.matrix_world @ obj.pose.bones["hand.L"].head)
        right = np.array(obj.matrix_world @ obj.pose.bones["hand.R"].head)
        elbow_l = np.array(obj.matrix_world @ obj.pose.bones["forearm.L"].head)
        assert np.linalg.norm(left - np.array(obj.data.bones["hand.L"].head_local)) > 0.1  # really posed
        assert np.abs(left * [-1, 1, 1] - right).max() < 0.01  # mirrored (the SMPL body is 1-3 mm asymmetric)
        assert np.abs(elbow_l * [-1, 1, 1] - np.array(obj.matrix_world @ obj.pose.bones["forearm.R"].head)).max() < 0.01
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def test_two_runs_on_one_rig_give_one_armature_with_two_actions(scene, tiny_model):
    add_take(scene, synthetic_motion(n=120))
    assert bpy.ops.vrmocap.run(steps=1, seed=0) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    first = obj.animation_data.action
    armatures = len(bpy.data.armatures)
    assert bpy.ops.vrmocap.run(steps=1, seed=1) == {"FINISHED"}  # the rig is still selected
    assert bpy.context.view_layer.objects.active == obj and len(bpy.data.armatures) == armatures
    second = obj.animation_data.action
    assert second != first and second.name == "walk.001"
    tracks = list(obj.animation_data.nla_tracks)
    assert len(tracks) == 1 and tracks[0].strips[0].action == first and tracks[0].mute
    on_rig = {second} | {s.action for t in tracks for s in t.strips}
    assert on_rig == {first, second}
    # switched off, or nothing of ours selected: a new armature, as before
    scene.vr_mocap.onto_selected = False
    assert bpy.ops.vrmocap.run(steps=1, seed=2) == {"FINISHED"}
    assert len(bpy.data.armatures) == armatures + 1


def test_reduced_bezier_keys_evaluate_within_tolerance_in_blender(scene):
    from mmd_blender import anim, rig
    from model.body.motion import Motion

    motion = synthetic_motion(n=150)
    dense, _ = rig.add_result(scene, motion, name="dense", frame_start=1, proxy_mesh=False)
    reduced, action = rig.add_result(scene, Motion(motion.local_rot, motion.trans, motion.fps), name="reduced", frame_start=1,
                                     proxy_mesh=False, reduce_tol=0.005, raw=motion, raw_action=True)
    keys = sum(len(c.keyframe_points) for c in anim.action_fcurves(reduced))
    assert keys <= 0.25 * 150 * len(anim.action_fcurves(reduced)) and action["mmd_key_fraction"] <= 0.25
    assert all(kp.interpolation == "BEZIER" and kp.handle_left_type == "FREE"
               for c in anim.action_fcurves(reduced) for kp in c.keyframe_points)
    names = list(rig.bone_names(reduced))
    worst = max(np.abs(heads(reduced, f, names) - heads(dense, f, names)).max() for f in range(1, 151))
    assert worst < 0.005 + 1e-4, worst  # float32 keys
    raw = bpy.data.actions[f"{action.name} raw"]
    assert raw.use_fake_user and raw["mmd_raw_of"] == action.name  # the unreduced result stays reachable
    assert reduced.animation_data.action == action


def test_body_mesh_follows_the_lifted_game_rig(scene):
    """The skinned body sits on the game rig's bones (its rest is lifted so the feet are on z = 0): the
    deformed mesh's feet are where the armature's feet are, not 1.2 m below (a regression seen in the demo)."""
    from mmd_blender import rig

    motion = synthetic_motion(n=30)
    obj, _ = rig.add_result(scene, motion, name="body", frame_start=1, proxy_mesh=True)
    body = rig.body_of(obj)
    assert body is not None and float(rig.layout_of(obj).lift) > 0.5
    scene.frame_set(10)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = body.evaluated_get(dg)
    m = ev.to_mesh()
    z = np.array([(ev.matrix_world @ v.co).z for v in m.vertices])
    ev.to_mesh_clear()
    names = rig.bone_names(obj)
    feet = [obj.matrix_world @ obj.pose.bones[names[j]].head for j in (7, 8, 10, 11)]  # ankles, toe bases
    lowest_joint = min(p.z for p in feet)
    assert abs(float(z.min()) - lowest_joint) < 0.15, (float(z.min()), lowest_joint)
    head = obj.matrix_world @ obj.pose.bones[names[15]].head
    assert abs(float(z.max()) - head.z) < 0.3, (float(z.max()), head.z)


def test_smoothing_smooths_the_pinned_head_and_hands(addon):
    """pipeline.postprocess with smoothing on: the pins follow the smoothed trackers, so the cleaned
    result keeps the cut in jitter (pinned to the raw trackers it came back, issue 10)."""
    import torch

    from mmd_blender import pipeline
    from mmd_blender.model_api import model

    motion = synthetic_motion(n=240)
    g = torch.Generator().manual_seed(2)
    noise = model.axis_angle_to_matrix(torch.randn(240, 22, 3, generator=g, dtype=torch.float64) * np.radians(1.5))
    noisy = model.Motion(motion.local_rot.double() @ noise, motion.trans.double(), motion.fps)
    take = pipeline.take_from_motion(noisy, "noisy", "noisy.npz")    # trackers as jittery as the body
    take.joints[..., :3, 3] += np.random.default_rng(0).normal(0, 0.003, take.joints[..., :3, 3].shape)
    jitter = {}
    for s in (0.0, 0.03):
        out, _ = pipeline.postprocess(take, noisy, pipeline.Finish(feet=False, smooth_s=s))
        jitter[s] = model.evaluate_motion(out, motion)["jitter"]
    assert jitter[0.03] <= 0.4 * jitter[0.0], jitter
