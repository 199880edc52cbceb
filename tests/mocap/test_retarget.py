import json

import numpy as np
import pytest
import torch

from model.mocap import bvh as B
from model.mocap import retarget as RT
from model.body import skeleton
from model.geom.frames import Y_UP_TO_Z_UP
from model.geom.rotations_np import rotation_between
from model.mocap.io import MotionFormatError, load_motion

WALK = "dataset-2_walk_normal_001.bvh"


@pytest.fixture(scope="module")
def reports(samples_dir):
    return {f.stem: RT.retarget_report(f) for f in sorted(samples_dir.glob("*.bvh"))}


def test_acceptance_bone_directions(reports):
    assert len(reports) == 6
    for name, rep in reports.items():
        assert rep["joint_map"] == "bandai" and rep["units"] == "cm"
        for bones in (rep["bones"], rep["bones_without_swing_fix"]):
            for k in RT.ACCEPTANCE_SETS:
                assert bones[k]["mean_deg"] < 5.0, (name, k, bones[k])
                assert bones[k]["max_deg"] < 10.0, (name, k, bones[k])
        # pelvis -> spine1 keeps SMPL's own lumbar offset (documented), the whole torso stays close
        assert rep["bones"]["torso"]["mean_deg"] < 8.0


def test_acceptance_trajectory_shape(reports):
    for name, rep in reports.items():
        for joint in ("head", "left_wrist", "right_wrist"):
            t = rep["trajectories"][joint]
            assert t["residual_cm"] < 6.0, (name, joint, t)
            assert t["relative"] < 0.25 or t["residual_cm"] < 1.0, (name, joint, t)
            assert 0.8 < t["scale"] < 1.6


def test_upright_floor_facing_and_hinges(reports):
    for name, rep in reports.items():
        u, f = rep["upright"], rep["floor"]
        assert u["min_head_above_pelvis_m"] > 0.4, name
        assert u["mean_torso_tilt_deg"] < 20, name
        assert abs(u["mean_head_pitch_deg"]) < 25, name
        assert -0.03 < f["lowest_foot_joint_min_m"] and 0.0 < f["lowest_foot_joint_median_m"] < 0.1, name
        if rep["facing_vs_motion_deg"] is not None:
            assert rep["facing_vs_motion_deg"] < 25, name
        h = rep["hinge"]
        assert min(h.values()) > 0.6, (name, h)


def test_calibration_is_a_skeleton_constant(samples_dir):
    calibs = [RT._retarget_arrays(B.read_bvh(f), None, "auto", True)["calib"] for f in sorted(samples_dir.glob("*.bvh"))]
    for j in calibs[0]:
        worst = max(RT._rot_angle_deg(c[j].T @ calibs[0][j]) for c in calibs)
        assert worst < 3.0, (RT.SMPL[j], worst)


def test_motion_frame_and_load_motion(samples_dir):
    src = B.read_bvh(samples_dir / WALK)
    m = RT.retarget(src)
    assert m.local_rot.shape == (273, 22, 3, 3) and m.local_rot.dtype == torch.float32
    assert m.fps == 30.0 and m.gender == "male" and m.meta["joint_map"] == "bandai"
    det = torch.linalg.det(m.local_rot.double())
    assert torch.allclose(det, torch.ones_like(det), atol=1e-5)
    pos, _ = m.global_joints()
    # walking along the source's +Z is walking along AMASS -Y (Y-up -> Z-up about +X)
    fk, _ = B.forward_kinematics(src)
    d_src = fk[-1, 1] - fk[0, 1]
    d = (pos[-1, 0] - pos[0, 0]).numpy()
    assert np.sign(d[1]) == -np.sign(d_src[2]) and abs(d[1]) > 1.0
    m60 = load_motion(samples_dir / WALK, fps=60.0)
    assert m60.num_frames == 2 * 273 - 1 and m60.fps == 60.0
    assert torch.allclose(m60.local_rot[::2], m.local_rot, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# a synthetic source: SMPL motion written as a BVH with other names, rig frames and channel orders

def _random_rot(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return _quat(q / np.linalg.norm(q))


def _quat(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _synthetic_bvh(motion, names, rng, units=100.0, identity_rig=False):
    """BVH whose joint j has global frame B^T G_smpl_j D_j: D random for cue joints, rig-consistent
    (= the nearest cue ancestor's) elsewhere; offsets in `units` per metre; mixed Euler orders."""
    rest = skeleton.rest_joints("male", dtype=torch.float64)
    pos, glob = skeleton.forward_kinematics(motion.local_rot.double(), motion.trans.double(), rest)
    pos, glob, rest = pos.numpy(), glob.numpy(), rest.numpy()
    d = {}
    for j in range(22):
        d[j] = _random_rot(rng) if j == 0 or j in RT.CUE_JOINTS else d[skeleton.PARENTS[j]]
        if identity_rig:
            d[j] = np.eye(3)
    g_src = np.stack([Y_UP_TO_Z_UP.T @ glob[:, j] @ d[j] for j in range(22)], 1)
    local = g_src.copy()
    for j in range(1, 22):
        local[:, j] = np.swapaxes(g_src[:, skeleton.PARENTS[j]], -1, -2) @ g_src[:, j]
    offsets = np.zeros((22, 3))
    for j in range(1, 22):
        p = skeleton.PARENTS[j]
        offsets[j] = d[p].T @ (rest[j] - rest[p]) * units
    trans = np.broadcast_to(offsets, (motion.num_frames, 22, 3)).copy()
    trans[:, 0] = (pos[:, 0] @ Y_UP_TO_Z_UP) * units   # B^T p, row-vector form
    orders = ["ZXY", "XYZ", "YZX", "ZYX", "XZY", "YXZ"]
    channels = [("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")]
    channels += [tuple(f"{a}rotation" for a in orders[j % 6]) for j in range(1, 22)]
    return B.BVH(list(names), list(skeleton.PARENTS), offsets, channels, local, trans, 1 / 30.0,
                 end_sites={15: np.array([0.0, 10.0, 0.0])}), glob, pos


def _names(map_name):
    data = json.loads((RT.MAPS_DIR / f"{map_name}.json").read_text())
    return [data[n] for n in skeleton.JOINT_NAMES]


@pytest.fixture(scope="module")
def smpl_walk(samples_dir):
    m = RT.retarget_file(samples_dir / WALK)
    m.local_rot, m.trans = m.local_rot[:150], m.trans[:150]
    return m


@pytest.mark.parametrize("map_name", ["cmu", "mixamo"])
def test_synthetic_round_trip(smpl_walk, map_name, tmp_path):
    rng = np.random.default_rng(7)
    src, glob, pos = _synthetic_bvh(smpl_walk, _names(map_name), rng)
    B.write_bvh(tmp_path / "syn.bvh", src)
    m = RT.retarget_file(tmp_path / "syn.bvh")
    assert m.meta["joint_map"] == map_name and m.meta["units"] == "cm"
    assert abs(m.meta["root_scale"] - 1.0) < 1e-3
    p2, g2 = m.global_joints()
    p2, g2 = p2.double().numpy(), g2.double().numpy()
    # legs are placed exactly; above the pelvis SMPL's lumbar offset moves joints a few cm
    legs = [1, 2, 4, 5, 7, 8, 10, 11]
    assert np.abs(p2[:, legs] - pos[:, legs]).max() < 2e-3
    assert np.linalg.norm(p2 - pos, axis=-1).max() < 0.08
    # joint orientations come back, except the documented rules: pelvis (vertical instead of the
    # lumbar segment), head (level when the source's head continues its neck), hands (straight)
    def err(a, b):
        return RT._rot_angle_deg(np.swapaxes(a, -1, -2) @ b)
    for j in (1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 13, 14, 16, 17, 18, 19):
        e = err(g2[:, j], glob[:, j])
        assert e.mean() < 3.0 and e.max() < 8.0, (skeleton.JOINT_NAMES[j], e.mean(), e.max())
    rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()
    head_fix = rotation_between(np.array([0, 1.0, 0]), rest[15] - rest[12])
    assert err(g2[:, 15], glob[:, 15] @ head_fix).mean() < 3.0
    for w, e_, axis in ((20, 18, [1.0, 0, 0]), (21, 19, [-1.0, 0, 0])):
        fix = rotation_between(np.array(axis), rest[w] - rest[e_])
        assert err(g2[:, w], glob[:, w] @ fix).mean() < 3.0


def test_smpl_named_bvh_with_smpl_rest_comes_back_unchanged(smpl_walk, tmp_path):
    src, _, _ = _synthetic_bvh(smpl_walk, skeleton.JOINT_NAMES, np.random.default_rng(0), identity_rig=True)
    B.write_bvh(tmp_path / "smpl.bvh", src)
    m = RT.retarget_file(tmp_path / "smpl.bvh")
    assert m.meta["joint_map"] == "smpl" and m.meta["calibration"] == "rest" and m.meta["units"] == "cm"
    assert torch.allclose(m.local_rot, smpl_walk.local_rot, atol=2e-4)
    assert torch.allclose(m.trans, smpl_walk.trans, atol=1e-4)
    # forcing the motion calibration keeps bone directions but applies the documented rules
    rep = RT.retarget_report(tmp_path / "smpl.bvh", calibration="motion")
    assert rep["calibration"] == "motion" and rep["bones"]["forearms"]["mean_deg"] < 0.1


def test_unmapped_joints_follow_their_parent(smpl_walk, tmp_path):
    rng = np.random.default_rng(1)
    src, _, _ = _synthetic_bvh(smpl_walk, _names("cmu"), rng, units=1.0)
    jmap = json.loads((RT.MAPS_DIR / "cmu.json").read_text())
    for k in ("spine2", "left_collar", "right_collar", "left_foot"):
        jmap.pop(k)
    path = tmp_path / "map.json"
    path.write_text(json.dumps(jmap))
    m = RT.retarget(src, joint_map=path)
    assert m.meta["units"] == "m"
    eye = torch.eye(3).expand(m.num_frames, 3, 3)
    for j in (6, 13, 14, 10):
        assert torch.allclose(m.local_rot[:, j], eye, atol=1e-5), skeleton.JOINT_NAMES[j]
    rep = RT.retarget_report(src, joint_map=path)
    for k in ("thighs", "shins", "upper_arms", "forearms", "neck"):
        assert rep["bones"][k]["mean_deg"] < 0.5


def test_joint_map_errors(samples_dir, tmp_path):
    src = B.read_bvh(samples_dir / WALK)
    jmap = json.loads((RT.MAPS_DIR / "bandai.json").read_text())
    assert RT.retarget(src, joint_map=dict(jmap)).meta["joint_map"] == "user"
    bad = dict(jmap)
    del bad["left_knee"], bad["head"]
    with pytest.raises(RT.JointMapError, match="required SMPL joints unmapped: left_knee, head"):
        RT.retarget(src, joint_map=bad)
    with pytest.raises(RT.JointMapError, match="source joints not in the file: left_wrist->HandL"):
        RT.retarget(src, joint_map={**jmap, "left_wrist": "HandL"})
    with pytest.raises(RT.JointMapError, match="unknown SMPL joint name"):
        RT.retarget(src, joint_map={**jmap, "left_toe": "Toes_L"})
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(MotionFormatError, match="broken.json"):
        RT.retarget(src, joint_map=p)
    with pytest.raises(RT.JointMapError, match="not a file and not a built-in map"):
        RT.retarget(src, joint_map="nosuchmap")
    renamed = B.BVH([f"j{i}" for i in range(src.num_joints)], src.parents, src.offsets, src.channels,
                    src.local_rot, src.local_trans, src.frame_time, src.end_sites, "renamed.bvh")
    with pytest.raises(RT.JointMapError, match="renamed.bvh: no built-in joint map"):
        RT.retarget(renamed)


def test_cli(samples_dir, capsys):
    assert RT.main([str(samples_dir / WALK)]) == 0
    out = capsys.readouterr().out
    assert "bone directions" in out and "thighs" in out and "head" in out
