import math

import torch

from model.geom import rotations as R

from helpers import random_rot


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


def test_slerp_end_points():
    a, b = random_rot(20, 4), random_rot(20, 5)
    qa, qb = R.matrix_to_quaternion(a), R.matrix_to_quaternion(b)
    assert torch.allclose(R.quaternion_to_matrix(R.quaternion_slerp(qa, qb, torch.zeros(20, dtype=torch.float64))), a, atol=1e-9)
    assert torch.allclose(R.quaternion_to_matrix(R.quaternion_slerp(qa, qb, torch.ones(20, dtype=torch.float64))), b, atol=1e-9)


def test_yaw_matrix_turns_about_world_z_batched():
    a = torch.linspace(-7.0, 7.0, 12, dtype=torch.float64).reshape(3, 4)
    y = R.yaw_matrix(a)
    assert y.shape == (3, 4, 3, 3)
    assert torch.allclose(y, R.axis_angle_to_matrix(a[..., None] * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)),
                          atol=1e-12)
    assert torch.allclose(R.yaw_matrix(torch.tensor(math.pi / 2, dtype=torch.float64)) @ torch.tensor(
        [1.0, 0.0, 0.0], dtype=torch.float64), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-15)
