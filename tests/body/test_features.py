"""features: the input's velocity convention, shared by the tracking features and the mirror augmentation."""
import torch

from model.body import features


def test_position_velocity_is_the_frame_difference_with_frame_0_repeating_frame_1():
    pos = torch.randn(5, 3, 3, dtype=torch.float64)
    vel = features.position_velocity(pos)
    assert torch.equal(vel[1:], pos[1:] - pos[:-1])
    assert torch.equal(vel[0], vel[1])


def test_position_velocity_along_another_axis_matches_frames_first():
    pos = torch.randn(2, 7, 9, dtype=torch.float64)   # (batch, W, 9) as in mirror_window
    ref = features.position_velocity(pos.transpose(0, 1)).transpose(0, 1)
    assert torch.equal(features.position_velocity(pos, dim=-2), ref)


def test_position_velocity_of_one_frame_is_zero():
    assert torch.equal(features.position_velocity(torch.ones(1, 3, 3)), torch.zeros(1, 3, 3))


def test_sparse_from_globals_velocities_use_the_shared_convention():
    g_rot = torch.linalg.qr(torch.randn(4, 3, 3, 3, dtype=torch.float64))[0]
    g_pos = torch.randn(4, 3, 3, dtype=torch.float64)
    sparse = features.sparse_from_globals(g_rot, g_pos)
    assert sparse.shape == (4, features.SPARSE_DIM)
    assert torch.equal(sparse[:, 45:54], features.position_velocity(g_pos).reshape(4, 9))
    assert torch.equal(sparse[0, 18:36], sparse[1, 18:36])
