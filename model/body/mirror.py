"""Left-right mirror of sparse tracking and of poses: reflection through the world XZ plane, left and right swapped.

Why: a test-time average of the model's motion and the mirror of its motion for the mirrored tracking
(Reconstructor.run(mirror=True)): two views of one recording whose errors partly cancel; and a training
augmentation (`mirror_window`): the same motion performed by the mirrored body.

Two reflections are involved: the world's, M_w = diag(1, -1, 1) (y -> -y: in the window frame of
body.canonical the head faces +X, so XZ is the body's sagittal plane and the frame is kept), and the
body's own, M_b = diag(-1, 1, 1) (SMPL's rest frame has left and right along x). A global rotation G (rest
frame -> world) becomes M_w G M_b, a rotational velocity or a local joint rotation R becomes M_b R M_b, the
root's local rotation (a global one) M_w R M_b, a position or velocity M_w v. In 6D (a rotation's first two
columns) each is one sign per entry; M_b R M_b keeps the identity, so it applies unchanged to the window
frame's (6D - identity) rotational velocities.

Shapes: sparse (..., 54) = rotations, rotational velocities (6D) and positions, position velocities of
head, left wrist, right wrist; pose (..., 132) = 22 joint rotations in 6D, the root first.
"""
from __future__ import annotations

import torch

from . import features, skeleton

Tensor = torch.Tensor

SIGN_GLOBAL = (-1.0, 1.0, -1.0, 1.0, -1.0, 1.0)   # M_w G M_b in 6D
SIGN_BODY = (1.0, -1.0, -1.0, -1.0, 1.0, 1.0)     # M_b R M_b in 6D
SIGN_VEC = (1.0, -1.0, 1.0)                       # M_w v
DEVICE_SWAP = (0, 2, 1)                           # head, left wrist, right wrist -> head, right, left


def _swap_name(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[5:]
    if name.startswith("right_"):
        return "left_" + name[6:]
    return name


# joint j of the mirrored body is joint JOINT_SWAP[j] of the original, mirrored
JOINT_SWAP: tuple[int, ...] = tuple(skeleton.JOINT_NAMES.index(_swap_name(n)) for n in skeleton.JOINT_NAMES)


def _signed(x: Tensor, groups: int, sign: tuple[float, ...], order: tuple[int, ...]) -> Tensor:
    """(..., groups * len(sign)) -> each group multiplied by sign, groups reordered."""
    v = x.reshape(*x.shape[:-1], groups, len(sign)) * torch.tensor(sign, dtype=x.dtype, device=x.device)
    return v[..., list(order), :].reshape(x.shape)


def mirror_sparse(sparse: Tensor) -> Tensor:
    """The tracking of the mirrored performer: (..., 54) -> (..., 54). Its own inverse."""
    return torch.cat([_signed(sparse[..., 0:18], 3, SIGN_GLOBAL, DEVICE_SWAP),
                      _signed(sparse[..., 18:36], 3, SIGN_BODY, DEVICE_SWAP),
                      _signed(sparse[..., 36:45], 3, SIGN_VEC, DEVICE_SWAP),
                      _signed(sparse[..., 45:54], 3, SIGN_VEC, DEVICE_SWAP)], dim=-1)


def mirror_pose(pose6d: Tensor) -> Tensor:
    """The mirrored body's local joint rotations: (..., 132) -> (..., 132). Its own inverse."""
    body = _signed(pose6d, skeleton.NUM_JOINTS, SIGN_BODY, JOINT_SWAP)
    root = _signed(pose6d[..., 0:6], 1, SIGN_GLOBAL, (0,))
    return torch.cat([root, body[..., 6:]], dim=-1)


def mirror_window(sparse: Tensor, pose6d: Tensor, rest: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """A training pair mirrored so that its tracking is the tracking of its pose on `rest` (default: male).

    (..., W, 54), (..., W, 132) -> the same shapes. `mirror_sparse` alone is exact only for a symmetric
    skeleton; SMPL's rest joints are not (0.6-1.8 cm between a joint and its mirror image), so its
    mirrored head and wrists sit where the mirrored pose does not put them. Here the positions get the
    difference, computed by forward kinematics of both poses about the pelvis (the root's translation
    mirrors exactly and cancels), and the position velocities its frame-to-frame change
    (`features.position_velocity`). Rotations need nothing: a global rotation does not depend on the
    bone lengths.
    """
    if rest is None:
        rest = skeleton.rest_joints("male", dtype=pose6d.dtype)
    pose_m = mirror_pose(pose6d)
    idx = list(skeleton.SPARSE_JOINTS)

    def about_pelvis(p6: Tensor) -> Tensor:  # (..., W, 9): head, left wrist, right wrist
        pos = skeleton.forward_kinematics(features.pose_from_6d(p6), None, rest)[0]
        return (pos[..., idx, :] - pos[..., :1, :]).flatten(-2)

    delta = about_pelvis(pose_m) - _signed(about_pelvis(pose6d), 3, SIGN_VEC, DEVICE_SWAP)
    vel = features.position_velocity(delta, dim=-2)
    sparse_m = mirror_sparse(sparse)
    sparse_m = torch.cat([sparse_m[..., :36], sparse_m[..., 36:45] + delta, sparse_m[..., 45:54] + vel], dim=-1)
    return sparse_m, pose_m
