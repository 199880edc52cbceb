"""The AGRoL/MMD input and output representations.

Sparse input, 54 values per frame, grouped by feature then joint (head, left wrist, right wrist):
    [0:18]  global rotation, 6D               (3 x 6)
    [18:36] global rotational velocity, 6D    R(t-1)^-1 @ R(t)   (3 x 6)
    [36:45] global position                   (3 x 3)
    [45:54] position velocity                 p(t) - p(t-1)      (3 x 3)
The protocol drops frame 0 because it has no velocity. We keep every frame so the output has as many
frames as the recording: frame 0 repeats frame 1's velocities (constant-velocity assumption); a
single-frame input gets identity / zero velocity.

Output, 132 values per frame: 22 local rotations in 6D (joint 0 = root orientation).
"""
from __future__ import annotations

import torch

from . import skeleton
from ..geom.rotations import matrix_to_6d, sixd_to_matrix

Tensor = torch.Tensor

SPARSE_DIM = 54
POSE_DIM = skeleton.NUM_JOINTS * 6


def position_velocity(pos: Tensor, dim: int = 0) -> Tensor:
    """p(t) - p(t-1) along the frame axis `dim`, the input's convention: frame 0 repeats frame 1's, a single
    frame gets zero. Same shape as `pos`."""
    pos = pos.movedim(dim, 0)
    vel = torch.zeros_like(pos)
    if pos.shape[0] > 1:
        vel[1:] = pos[1:] - pos[:-1]
        vel[0] = vel[1]
    return vel.movedim(0, dim)


def sparse_from_globals(g_rot: Tensor, g_pos: Tensor) -> Tensor:
    """Global rotations (N, 3, 3, 3) and positions (N, 3, 3) of head/lwrist/rwrist -> (N, 54)."""
    n = g_rot.shape[0]
    if n == 0:
        raise ValueError("sparse features need at least one frame")
    rot_vel = torch.empty_like(g_rot)
    if n > 1:
        rot_vel[1:] = g_rot[:-1].transpose(-1, -2) @ g_rot[1:]
        rot_vel[0] = rot_vel[1]
    else:
        rot_vel[0] = torch.eye(3, dtype=g_rot.dtype)
    pos_vel = position_velocity(g_pos)
    return torch.cat(
        [
            matrix_to_6d(g_rot).reshape(n, 18),
            matrix_to_6d(rot_vel).reshape(n, 18),
            g_pos.reshape(n, 9),
            pos_vel.reshape(n, 9),
        ],
        dim=-1,
    )


def sparse_from_motion(local_rot: Tensor, trans: Tensor, rest: Tensor | None = None) -> Tensor:
    """Synthesise the tracking input from ground-truth SMPL motion (benchmark mode / training)."""
    pos, rot = skeleton.forward_kinematics(local_rot, trans, rest)
    idx = list(skeleton.SPARSE_JOINTS)
    return sparse_from_globals(rot[:, idx], pos[:, idx])


def head_position(sparse: Tensor) -> Tensor:
    """(..., 54) -> (..., 3) head world position."""
    return sparse[..., 36:39]


def pose_to_6d(local_rot: Tensor) -> Tensor:
    """(..., 22, 3, 3) -> (..., 132)."""
    return matrix_to_6d(local_rot).flatten(-2)


def pose_from_6d(pose: Tensor) -> Tensor:
    """(..., 132) -> (..., 22, 3, 3)."""
    return sixd_to_matrix(pose.unflatten(-1, (skeleton.NUM_JOINTS, 6)))


def root_from_head(local_rot: Tensor, head_pos: Tensor, rest: Tensor | None = None) -> Tensor:
    """Protocol root translation: tracked head position minus the pose's head offset from the root."""
    pos0, _ = skeleton.forward_kinematics(local_rot, None, rest)
    return head_pos - pos0[..., skeleton.HEAD, :]
