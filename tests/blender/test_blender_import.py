"""Import operators with real files: tracking (options of load_tracking), scene objects, T-pose
calibration, AMASS ground truth; bad files give one clear error line each."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from blender_support import ROOT, joint_transforms, synthetic_motion, write_recording
from model.tracking import recording as tracking

bpy = pytest.importorskip("bpy")


def test_enum_values_are_load_tracking_values(addon):
    from mmd_blender import ops_import

    assert {i[0].lower() for i in ops_import.CONVENTION_ITEMS} - {"auto"} <= set(tracking.CONVENTIONS)
    assert {i[0].lower() for i in ops_import.UNIT_ITEMS} - {"auto"} <= set(tracking.UNITS)
    assert {i[0].lower() for i in ops_import.TIME_UNIT_ITEMS} - {"auto", "frames"} <= set(tracking.TIME_UNITS)
    assert {i[0].lower() for i in ops_import.OFFSET_ITEMS} <= set(tracking.OFFSET_PRESETS)


@pytest.mark.parametrize("convention", ["UNITY", "AUTO"])
def test_import_tracking_file(scene, tmp_path, convention):
    from mmd_blender import takes

    motion = synthetic_motion(n=180)
    path = tmp_path / "quest_take.csv"
    joints = write_recording(path, motion)
    scene.frame_current = 3
    assert bpy.ops.vrmocap.import_tracking(filepath=str(path), convention=convention, offsets="QUEST") == {"FINISHED"}
    coll = scene.vr_mocap.take
    assert coll.name == "MMD input quest_take" and takes.frame_start_of(coll) == 3
    take = takes.load(coll)
    assert take.fps == 60.0 and abs(take.num_frames - 180) <= 1 and take.offsets["name"] == "quest"
    n = min(take.num_frames, 180)
    assert np.abs(take.joints[:n, :, :3, 3] - joints[:n, :, :3, 3]).max() < 2e-3  # 72 Hz -> 60 Hz, back to joints
    # the empties show the joints, keyed from the current frame
    head = takes.empty_for(coll, "head")
    scene.frame_set(3 + 60)
    dg = bpy.context.evaluated_depsgraph_get()
    assert np.allclose(np.array(head.evaluated_get(dg).matrix_world.translation), take.joints[60, 0, :3, 3],
                       atol=1e-4)


def test_import_tracking_options_reach_the_loader(scene, tmp_path):
    from mmd_blender import takes

    motion = synthetic_motion(n=90)
    path = tmp_path / "cm.tsv"
    joints = write_recording(path, motion, fmt="tsv", convention="openxr", units="cm", offsets="none",
                             time_units="ms", metadata=False)
    assert bpy.ops.vrmocap.import_tracking(filepath=str(path), convention="OPENXR", units="CM", time_units="MS",
                                       offsets="NONE") == {"FINISHED"}
    take = takes.load(scene.vr_mocap.take)
    n = min(take.num_frames, 90)
    assert np.abs(take.joints[:n, :, :3, 3] - joints[:n, :, :3, 3]).max() < 2e-3


@pytest.mark.parametrize("content, expect", [
    ("", "empty"),
    ("time,head_pos_x,head_pos_y\n0,1,2\n", "head"),
    ("this is not a tracking file\n\x00\x01", ""),
])
def test_bad_tracking_file_is_one_line(scene, tmp_path, content, expect):
    path = tmp_path / "broken.csv"
    path.write_text(content)
    before = len(bpy.data.collections)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.vrmocap.import_tracking(filepath=str(path))
    msg = str(err.value).strip()
    assert msg.startswith("Error:") and "broken.csv" in msg and "\n" not in msg and "Traceback" not in msg
    assert expect.lower() in msg.lower()
    assert len(bpy.data.collections) == before


def test_missing_file_is_one_line(scene, tmp_path):
    with pytest.raises(RuntimeError) as err:
        bpy.ops.vrmocap.import_tracking(filepath=str(tmp_path / "nope.csv"))
    msg = str(err.value).strip()
    assert "nope.csv" in msg and "\n" not in msg


def animated_empties(scene, joints: np.ndarray, fps: float) -> list:
    """Three empties keyed with device poses (Blender axes), one key per scene frame."""
    from mathutils import Matrix

    objs = []
    n = joints.shape[0]
    for k, name in enumerate(("hmd", "left ctrl", "right ctrl")):
        obj = bpy.data.objects.new(name, None)
        scene.collection.objects.link(obj)
        obj.rotation_mode = "QUATERNION"
        for i in range(n):
            obj.matrix_world = Matrix(joints[i, k].tolist())
            obj.keyframe_insert("location", frame=1 + i)
            obj.keyframe_insert("rotation_quaternion", frame=1 + i)
        objs.append(obj)
    scene.frame_start, scene.frame_end = 1, n
    return objs


def test_import_from_scene_objects(scene):
    from mmd_blender import takes

    scene.render.fps = 30
    motion = synthetic_motion(n=31, fps=30.0)
    joints = joint_transforms(motion)
    objs = animated_empties(scene, joints, 30.0)
    assert bpy.ops.vrmocap.import_objects(head=objs[0].name, left=objs[1].name, right=objs[2].name) == {"FINISHED"}
    take = takes.load(scene.vr_mocap.take)
    assert take.fps == 60.0 and take.num_frames == 61  # 1 s sampled at the model rate with sub-frames
    assert np.allclose(take.joints[::2, :, :3, 3], joints[:, :, :3, 3], atol=1e-4)
    assert scene.frame_current == 1  # sampling restored the frame


def test_import_from_objects_needs_three_objects(scene):
    with pytest.raises(RuntimeError, match="pick the head object"):
        bpy.ops.vrmocap.import_objects(head="Nothing", left="", right="")
    bpy.data.objects.new("Head", None)
    bpy.context.scene.collection.objects.link(bpy.data.objects["Head"])
    with pytest.raises(RuntimeError, match="pick the left object"):
        bpy.ops.vrmocap.import_objects(head="Head", left="", right="")


def test_calibrate_from_tpose(scene, tmp_path):
    from mmd_blender import takes
    from model.geom.frames import Y_UP_TO_Z_UP

    motion = synthetic_motion(n=120)
    # first half second: standing in the SMPL rest pose (a T-pose) facing -Y
    motion.local_rot[:30] = torch.eye(3, dtype=torch.float64)
    motion.local_rot[:30, 0] = torch.as_tensor(Y_UP_TO_Z_UP)
    motion.trans[:30] = motion.trans[30]
    # a person holding still still jitters (exactly repeated poses read as frozen tracking)
    g = torch.Generator().manual_seed(1)
    motion.trans[:30] += 0.0005 * torch.randn(30, 3, generator=g, dtype=torch.float64)
    path = tmp_path / "tpose.csv"
    joints = write_recording(path, motion)
    # imported without offsets: the empties sit on the devices, not the joints
    assert bpy.ops.vrmocap.import_tracking(filepath=str(path), convention="UNITY", offsets="NONE") == {"FINISHED"}
    before = takes.load(scene.vr_mocap.take)
    assert np.abs(before.joints[10, :, :3, 3] - joints[10, :, :3, 3]).max() > 0.03
    scene.frame_current = 1 + 10
    assert bpy.ops.vrmocap.calibrate_tpose() == {"FINISHED"}
    after = takes.load(scene.vr_mocap.take)
    assert after.offsets["name"] == "tpose@10"
    assert np.abs(after.joints[10, :, :3, 3] - joints[10, :, :3, 3]).max() < 0.01
    assert np.abs(after.joints[100, :, :3, 3] - joints[100, :, :3, 3]).max() < 0.02


def test_calibrate_ground_truth_take_is_refused(scene):
    from mmd_blender import pipeline, takes

    take = pipeline.take_from_motion(synthetic_motion(n=30), "gt", "gt.npz")
    scene.vr_mocap.take = takes.add_take(scene, take)
    with pytest.raises(RuntimeError, match="no device poses"):
        bpy.ops.vrmocap.calibrate_tpose(frame=1)


def test_import_amass_ground_truth(scene, tmp_path):
    from model.mocap import amass
    from mmd_blender import takes
    from model.body.motion import Motion

    motion = synthetic_motion(n=120, fps=120.0)
    path = tmp_path / "gt_take.npz"
    amass.write_amass(path, Motion(motion.local_rot.float(), motion.trans.float(), 120.0))
    assert bpy.ops.vrmocap.import_amass(filepath=str(path), show_ground_truth=True) == {"FINISHED"}
    take = takes.load(scene.vr_mocap.take)
    assert take.kind == "ground_truth" and take.fps == 60.0 and take.num_frames == 60
    gt = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert len(gt) == 1 and gt[0].animation_data.action.name == "gt_take ground truth"


def test_bad_amass_file_is_one_line(scene, tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, something=np.zeros(3))
    with pytest.raises(RuntimeError) as err:
        bpy.ops.vrmocap.import_amass(filepath=str(path))
    msg = str(err.value).strip()
    assert "bad.npz" in msg and "\n" not in msg


def test_bundled_sample_imports_onto_its_ground_truth(scene):
    """assets/sample_vr_recording.csv (Unity, 72 Hz, Quest poses) was made from assets/sample_take.bvh:
    imported with those options, its joints land on the take's FK."""
    from mmd_blender import pipeline, takes

    sample, gt_file = ROOT / "assets" / "sample_vr_recording.csv", ROOT / "assets" / "sample_take.bvh"
    if not (sample.is_file() and gt_file.is_file()):
        pytest.skip("bundled sample not present")
    assert bpy.ops.vrmocap.import_tracking(filepath=str(sample), convention="UNITY", offsets="QUEST") == {"FINISHED"}
    take = takes.load(scene.vr_mocap.take)
    gt = pipeline.load_motion_take(gt_file)
    n = min(take.num_frames, gt.num_frames)
    assert n > 400
    assert np.abs(take.joints[:n, :, :3, 3] - gt.joints[:n, :, :3, 3]).max() < 0.01
