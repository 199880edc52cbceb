import json
import math

import pytest
import torch

from model.geom import rotations as R
from model.body import skeleton
from tests.conftest import SHARED


def random_rot(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return R.axis_angle_to_matrix(torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.5)


def test_6d_round_trip():
    m = random_rot(1000)
    assert torch.allclose(R.sixd_to_matrix(R.matrix_to_6d(m)), m, atol=1e-10)
    # 6D from a noisy network output is still a rotation
    d = R.matrix_to_6d(m) + 0.1 * torch.randn(1000, 6, dtype=torch.float64)
    r = R.sixd_to_matrix(d)
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(1000, 3, 3), atol=1e-10)
    assert torch.allclose(torch.linalg.det(r), torch.ones(1000, dtype=torch.float64), atol=1e-10)


def test_quaternion_axis_angle_round_trips():
    m = random_rot(1000, seed=1)
    q = R.matrix_to_quaternion(m)
    assert torch.allclose(R.quaternion_to_matrix(q), m, atol=1e-10)
    aa = R.matrix_to_axis_angle(m)
    assert torch.allclose(R.axis_angle_to_matrix(aa), m, atol=1e-9)
    # near-identity and near-pi
    tiny = torch.tensor([[1e-9, 0, 0], [0, math.pi - 1e-7, 0]], dtype=torch.float64)
    assert torch.allclose(R.axis_angle_to_matrix(R.matrix_to_axis_angle(R.axis_angle_to_matrix(tiny))),
                          R.axis_angle_to_matrix(tiny), atol=1e-6)


def test_known_rotation_and_composition():
    rz = R.axis_angle_to_matrix(torch.tensor([0, 0, math.pi / 2], dtype=torch.float64))
    assert torch.allclose(rz @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0, 1.0, 0], dtype=torch.float64), atol=1e-12)
    a, b = random_rot(50, 2), random_rot(50, 3)
    qa, qb = R.matrix_to_quaternion(a), R.matrix_to_quaternion(b)
    assert torch.allclose(R.quaternion_to_matrix(R.quaternion_multiply(qa, qb)), a @ b, atol=1e-10)
    e = R.euler_to_matrix(torch.tensor([30.0, 40.0, 50.0], dtype=torch.float64), "ZXY")
    ref = R._axis_matrix(torch.tensor(math.radians(30), dtype=torch.float64), "Z") @ \
        R._axis_matrix(torch.tensor(math.radians(40), dtype=torch.float64), "X") @ \
        R._axis_matrix(torch.tensor(math.radians(50), dtype=torch.float64), "Y")
    assert torch.allclose(e, ref)


def test_slerp_and_rotation_between():
    a, b = random_rot(20, 4), random_rot(20, 5)
    qa, qb = R.matrix_to_quaternion(a), R.matrix_to_quaternion(b)
    assert torch.allclose(R.quaternion_to_matrix(R.quaternion_slerp(qa, qb, torch.zeros(20, dtype=torch.float64))), a, atol=1e-9)
    assert torch.allclose(R.quaternion_to_matrix(R.quaternion_slerp(qa, qb, torch.ones(20, dtype=torch.float64))), b, atol=1e-9)
    u = torch.randn(100, 3, dtype=torch.float64)
    v = torch.randn(100, 3, dtype=torch.float64)
    v[0] = -u[0]
    r = R.rotation_between(u, v)
    got = (r @ u.unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(torch.nn.functional.normalize(got, dim=-1), torch.nn.functional.normalize(v, dim=-1), atol=1e-9)


@pytest.mark.parametrize("gender", skeleton.GENDERS)
def test_rest_pose_fk_matches_json(gender):
    data = json.loads((SHARED / "data" / "smpl_rest_joints.json").read_text())
    assert list(skeleton.JOINT_NAMES) == data["joint_names"]
    assert list(skeleton.PARENTS) == data["parents"]
    rest = skeleton.rest_joints(gender, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 22, 3, 3)
    pos, rot = skeleton.forward_kinematics(eye, torch.zeros(2, 3, dtype=torch.float64), rest)
    assert torch.allclose(pos[0], torch.tensor(data[gender]["joints"], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rot, eye)


def test_fk_root_rotation_and_inverse():
    rest = skeleton.rest_joints(dtype=torch.float64)
    local = random_rot(22 * 4, 6).reshape(4, 22, 3, 3)
    trans = torch.randn(4, 3, dtype=torch.float64)
    pos, glob = skeleton.forward_kinematics(local, trans, rest)
    assert torch.allclose(pos[:, 0], rest[0] + trans)
    # bone lengths are preserved
    for j in range(1, 22):
        p = skeleton.PARENTS[j]
        assert torch.allclose((pos[:, j] - pos[:, p]).norm(dim=-1), (rest[j] - rest[p]).norm().expand(4))
    assert torch.allclose(skeleton.global_to_local(glob), local, atol=1e-10)
