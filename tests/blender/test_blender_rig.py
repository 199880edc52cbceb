"""The SMPL armature reproduces model.body.skeleton.forward_kinematics in Blender (bones evaluated by bpy)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from blender_support import synthetic_motion

from model.geom import rotations as R
from model.body import skeleton
from model.body.motion import Motion
from model.convert import resample, rig_layout
from model.geom.frames import Y_UP_TO_Z_UP

bpy = pytest.importorskip("bpy")


def bone_heads(obj, frame: int) -> np.ndarray:
    """World positions of the 22 SMPL bone heads at a scene frame, through the evaluated depsgraph."""
    from mmd_blender import rig

    sc = bpy.context.scene
    sc.frame_set(frame)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    return np.array([list(ev.matrix_world @ ev.pose.bones[n].head) for n in rig.bone_names(obj)])


def test_rest_pose_is_smpl_turned_to_z_up(scene):
    from mmd_blender import rig

    obj = rig.create_armature(scene, "rest", **rig.SMPL_RIG)
    rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()
    heads = np.array([list(obj.data.bones[n].head_local) for n in skeleton.JOINT_NAMES])
    assert np.allclose(heads, rest @ Y_UP_TO_Z_UP.T, atol=1e-6)
    assert np.allclose(heads[:, 0], rest[:, 0]) and np.allclose(heads[:, 1], -rest[:, 2])  # (x,y,z)->(x,-z,y)
    assert heads[skeleton.HEAD, 2] > heads[0, 2] > heads[10, 2]  # head above pelvis above feet: Z-up
    assert [b.parent.name if b.parent else None for b in (obj.data.bones[n] for n in skeleton.JOINT_NAMES)] == \
        [skeleton.JOINT_NAMES[p] if p >= 0 else None for p in skeleton.PARENTS]
    assert np.allclose(np.array(obj.matrix_world), np.eye(4))  # armature object transform = identity


@pytest.mark.parametrize("scene_fps", [60, 30])
def test_armature_matches_forward_kinematics(scene, scene_fps):
    """Every bone head equals SMPL FK within 1 mm, at several frames; the take starts at the current frame."""
    from mmd_blender import pipeline, rig

    scene.render.fps = scene_fps
    scene.frame_current = 5
    motion = synthetic_motion(n=121)
    res = Motion(motion.local_rot, motion.trans, motion.fps, source="synthetic")
    obj, action = rig.add_result(scene, res, name="synthetic", proxy_mesh=True)
    assert all(pb.rotation_mode == "QUATERNION" for pb in obj.pose.bones)
    assert action.name == "synthetic"
    # by time: output frame k is the motion at k / scene_fps seconds
    rot, trans = resample(motion.local_rot, motion.trans, motion.fps, float(scene_fps))
    pos, _ = skeleton.forward_kinematics(rot, trans, skeleton.rest_joints(dtype=torch.float64))
    assert rot.shape[0] == 2 * 60 * scene_fps // 60 + 1
    worst = 0.0
    for k in (0, 1, 17, rot.shape[0] // 2, rot.shape[0] - 1):
        err = np.abs(bone_heads(obj, 5 + k) - pos[k].numpy()).max()
        worst = max(worst, err)
    assert worst < 1e-3, f"bone heads differ from FK by {worst * 1000:.3f} mm"
    assert scene.frame_end >= 5 + rot.shape[0] - 1


def test_keys_written_in_bulk_as_quaternions(scene):
    from mmd_blender import anim, pipeline, rig

    motion = synthetic_motion(n=30)
    obj, action = rig.add_result(scene, Motion(motion.local_rot, motion.trans, 60.0, source="m"), name="m",
                                 proxy_mesh=False)
    curves = anim.action_fcurves(obj)
    paths = {(c.data_path, c.array_index) for c in curves}
    assert len(curves) == 22 * 4 + 3 + 3 + 4  # the SMPL bones, the pelvis location, the root's location and turn
    assert ('pose.bones["pelvis"].location', 2) in paths and ('pose.bones["root"].location', 1) in paths
    assert all(len(c.keyframe_points) == 30 for c in curves)
    frames, q = anim.read_channels(curves, 'pose.bones["shin.L"].rotation_quaternion', 4)
    assert np.allclose(frames, np.arange(1, 31))
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    assert (np.sum(q[1:] * q[:-1], axis=1) > 0).all()  # sign-continuous for interpolation
    assert {kp.interpolation for c in curves for kp in c.keyframe_points} == {"LINEAR"}


def test_resample_by_time_is_exact_for_uniform_rotation():
    n, fps = 61, 60.0
    t = torch.arange(n, dtype=torch.float64) / fps
    aa = torch.zeros(n, 22, 3, dtype=torch.float64)
    aa[..., 2] = 1.3 * t[:, None]  # constant angular speed about Z
    rot = R.axis_angle_to_matrix(aa)
    trans = torch.stack([t, 2 * t, -t], -1)
    out_rot, out_trans = resample(rot, trans, fps, 24.0)
    assert out_rot.shape[0] == 25  # 1 s at 24 fps, both ends included
    t_out = torch.arange(25, dtype=torch.float64) / 24.0
    expect = torch.zeros(25, 22, 3, dtype=torch.float64)
    expect[..., 2] = 1.3 * t_out[:, None]
    assert torch.allclose(out_rot, R.axis_angle_to_matrix(expect), atol=1e-9)
    assert torch.allclose(out_trans[:, 0], t_out, atol=1e-12)


def test_layout_bones_point_at_children():
    lay = rig_layout()
    for j, c in ((4, 7), (18, 20), (9, 12)):
        assert np.allclose(lay.tails[j], lay.heads[c])
    assert lay.connected[4] and not lay.connected[1]  # knee is connected to the hip bone's tail; hip is not
    assert all(np.linalg.norm(lay.tails - lay.heads, axis=1) > 0.02)
    assert math.isclose(float(np.linalg.norm(lay.tails[15] - lay.heads[15])), 0.2)


@pytest.mark.parametrize("units", ["m", "cm"])
def test_motion_to_bvh_round_trips_through_the_file(tmp_path, units):
    """BVH export (Y-up): read back with model.mocap.bvh, its FK turned to Z-up is the SMPL FK."""
    from model.mocap import bvh
    from model.convert import motion_to_bvh

    motion = synthetic_motion(n=40)
    path = tmp_path / "m.bvh"
    bvh.write_bvh(path, motion_to_bvh(motion.local_rot, motion.trans, motion.fps, units=units))
    back = bvh.read_bvh(path)
    assert abs(back.fps - 60.0) < 1e-6 and sorted(back.names) == sorted(skeleton.JOINT_NAMES)
    pos, _ = bvh.forward_kinematics(back)
    pos = pos[:, [back.names.index(n) for n in skeleton.JOINT_NAMES]] / (100.0 if units == "cm" else 1.0)
    fk, _ = skeleton.forward_kinematics(motion.local_rot, motion.trans, skeleton.rest_joints(dtype=torch.float64))
    assert np.abs(pos @ Y_UP_TO_Z_UP.T - fk.numpy()).max() < 1e-4
