import math

import numpy as np
import pytest

from model.mocap import bvh as B
from model.mocap.io import MotionFormatError

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")

SMALL = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT child
  {
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 2 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 0
"""


def test_euler_round_trip_all_orders_and_gimbal_lock():
    rng = np.random.default_rng(0)
    for order in ORDERS:
        a = rng.uniform(-180, 180, (500, 3))
        a[:, 1] = rng.uniform(-89.9, 89.9, 500)
        r = B.euler_to_matrix(a, order)
        np.testing.assert_allclose(B.matrix_to_euler(r, order), a, atol=1e-9)
        for b in (90.0, -90.0):
            a[:, 1] = b
            r = B.euler_to_matrix(a, order)
            np.testing.assert_allclose(B.euler_to_matrix(B.matrix_to_euler(r, order), order), r, atol=1e-9)


def test_euler_matches_bvh_intrinsic_convention():
    r = B.euler_to_matrix(np.array([90.0, 90.0, 0.0]), "ZX")
    # Rz(90) @ Rx(90): x stays -> y; z -> (Rz @ -y) = x
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_small_file_structure_and_fk():
    b = B.parse_bvh(SMALL, "small.bvh")
    assert b.names == ["root", "child"] and b.parents == [-1, 0]
    assert b.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    assert b.num_frames == 2 and b.frame_time == 0.5 and b.fps == 2.0
    np.testing.assert_allclose(b.end_sites[1], [0, 2, 0])
    pos, rot = B.forward_kinematics(b)
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [1, 0, 0]], atol=1e-12)
    # frame 1: root at (1,2,3) turned 90 deg about Z, the child offset (1,0,0) becomes (0,1,0)
    np.testing.assert_allclose(pos[1], [[1, 2, 3], [1, 3, 3]], atol=1e-12)
    np.testing.assert_allclose(rot[1, 1] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_position_channels_replace_offset():
    text = SMALL.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Yposition Zrotation").replace(
        "0 0 0 0 0 0 0 0 0\n1 2 3 90 0 0 0 0 0", "0 0 0 0 0 0 5 0 0 0\n0 0 0 0 0 0 7 0 0 0")
    b = B.parse_bvh(text)
    np.testing.assert_allclose(b.local_trans[:, 1], [[1, 5, 0], [1, 7, 0]])


def test_sample_file(samples_dir):
    b = B.read_bvh(samples_dir / "dataset-2_walk_normal_001.bvh")
    assert b.num_joints == 22 and b.num_frames == 273 and b.fps == 30.0
    assert b.names[:3] == ["joint_Root", "Hips", "Spine"]
    assert all(len(c) == 6 for c in b.channels)
    pos, _ = B.forward_kinematics(b)
    head, hips, toes = b.index("Head"), b.index("Hips"), b.index("Toes_L")
    assert (pos[:, head, 1] > pos[:, hips, 1] + 30).all()        # Y-up, centimetres
    assert pos[:, toes, 1].min() < 8 and pos[:, toes, 1].max() < 40
    np.testing.assert_allclose(pos[0, hips], [1.12056, 93.1488, -543.347])


def test_round_trip_sample(samples_dir, tmp_path):
    b = B.read_bvh(samples_dir / "dataset-2_wave-left-hand_normal_001.bvh")
    out = tmp_path / "rt.bvh"
    B.write_bvh(out, b)
    c = B.read_bvh(out)
    assert c.names == b.names and c.parents == b.parents and c.channels == b.channels
    assert c.num_frames == b.num_frames and math.isclose(c.frame_time, b.frame_time)
    np.testing.assert_allclose(c.offsets, b.offsets, atol=1e-6)
    np.testing.assert_allclose(c.local_rot, b.local_rot, atol=1e-6)
    np.testing.assert_allclose(c.local_trans, b.local_trans, atol=1e-6)
    assert c.end_sites.keys() == b.end_sites.keys()


def test_round_trip_mixed_orders_three_channels_and_two_roots(tmp_path):
    rng = np.random.default_rng(3)
    names = ["hips", "spine", "head", "arm", "hand", "prop"]
    parents = [-1, 0, 1, 1, 3, -1]
    channels = [("Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation"),
                ("Xrotation", "Yrotation", "Zrotation"), ("Zrotation", "Yrotation", "Xrotation"),
                ("Yrotation", "Zrotation", "Xrotation"), ("Xrotation", "Zrotation", "Yrotation"),
                ("Zposition", "Xposition", "Yposition", "Zrotation", "Xrotation", "Yrotation")]
    n = 7
    eul = rng.uniform(-170, 170, (n, 6, 3))
    eul[..., 1] = rng.uniform(-80, 80, (n, 6))
    local = np.stack([B.euler_to_matrix(eul[:, j], B.rotation_order(channels[j])) for j in range(6)], 1)
    offsets = rng.normal(size=(6, 3))
    trans = np.broadcast_to(offsets, (n, 6, 3)).copy()
    trans[:, 0] = rng.normal(size=(n, 3)) * 10
    trans[:, 5] = rng.normal(size=(n, 3))
    b = B.BVH(names, parents, offsets, channels, local, trans, 1 / 24, end_sites={2: np.array([0, 0.1, 0])})
    B.write_bvh(tmp_path / "x.bvh", b)
    c = B.read_bvh(tmp_path / "x.bvh")
    assert c.names == names and c.parents == parents and c.channels == channels
    np.testing.assert_allclose(c.local_rot, local, atol=1e-6)
    np.testing.assert_allclose(c.local_trans, trans, atol=1e-6)
    p1, r1 = B.forward_kinematics(b)
    p2, r2 = B.forward_kinematics(c)
    np.testing.assert_allclose(p2, p1, atol=1e-5)
    assert c.fps == 24.0


def _err(text: str) -> str:
    with pytest.raises(MotionFormatError) as e:
        B.parse_bvh(text, "bad.bvh")
    assert isinstance(e.value, ValueError) and isinstance(e.value, B.BVHError)
    msg = str(e.value)
    assert msg.startswith("bad.bvh: ") and "\n" not in msg
    return msg


def test_truncated_motion_names_line():
    lines = SMALL.splitlines()
    msg = _err("\n".join(lines[:-1]) + "\n")
    assert "line 19" in msg and "1 of the 2 frames" in msg


def test_frame_count_mismatch_more_lines():
    assert "more frame lines" in _err(SMALL + "0 0 0 0 0 0 0 0 0\n")
    assert "line 21" in _err(SMALL + "0 0 0 0 0 0 0 0 0\n")


def test_wrong_value_count_and_bad_values():
    assert "line 20: expected 9 channel values, got 8" in _err(SMALL.replace("1 2 3 90 0 0 0 0 0", "1 2 3 90 0 0 0 0"))
    assert "line 20: 'abc' is not a number" in _err(SMALL.replace("1 2 3 90", "1 2 abc 90"))
    assert "line 20: non-finite" in _err(SMALL.replace("1 2 3 90", "1 2 nan 90"))


def test_hierarchy_errors():
    assert "line 9: unknown channel 'Wrotation'" in _err(SMALL.replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation"))
    assert "unexpected end of hierarchy" in _err(SMALL.split("MOTION")[0].rsplit("}", 1)[0] + "MOTION\n")
    assert "no MOTION section" in _err(SMALL.split("MOTION")[0])
    assert "does not start with HIERARCHY" in _err(SMALL.replace("HIERARCHY", "HIERARCH"))
    assert "line 4: expected a number for OFFSET" in _err(SMALL.replace("OFFSET 0 0 0", "OFFSET 0 x 0", 1))
    assert "repeats a channel" in _err(SMALL.replace("Zrotation Xrotation Yrotation\n    End",
                                                     "Zrotation Zrotation Yrotation\n    End"))
    assert "Frame Time must be positive" in _err(SMALL.replace("Frame Time: 0.5", "Frame Time: 0"))
    assert "expected 'Frames: <value>'" in _err(SMALL.replace("Frames: 2", "Frame 2"))
    assert "Frames must be an integer" in _err(SMALL.replace("Frames: 2", "Frames: two"))


def test_writer_uses_depth_first_order_for_hierarchy_and_columns(tmp_path):
    # parents listed breadth-first (like SMPL): the file must still pair each column with its joint
    rng = np.random.default_rng(5)
    names, parents = ["r", "a", "b", "a1", "b1"], [-1, 0, 0, 1, 2]
    n = 4
    local = B.euler_to_matrix(rng.uniform(-80, 80, (n, 5, 3)), "ZXY")
    offsets = rng.normal(size=(5, 3))
    trans = np.broadcast_to(offsets, (n, 5, 3)).copy()
    b = B.BVH(names, parents, offsets, B.default_channels(parents), local, trans, 0.1)
    assert B.file_order(b) == [0, 1, 3, 2, 4]
    B.write_bvh(tmp_path / "o.bvh", b)
    c = B.read_bvh(tmp_path / "o.bvh")
    perm = [c.index(x) for x in names]
    np.testing.assert_allclose(c.local_rot[:, perm], local, atol=1e-6)
    np.testing.assert_allclose(B.forward_kinematics(c)[0][:, perm], B.forward_kinematics(b)[0], atol=1e-5)
