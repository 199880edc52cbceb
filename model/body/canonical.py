"""The body-centred frame of a window: what a `canonical` model sees instead of the world frame.

A window of tracking lives wherever the user stood and faced: world positions span metres and the
heading is anything. A canonical model (ModelConfig.canonical) gets each window turned about world Z
so the head at the window's middle frame faces +X, moved so that head stands over the origin, and its
velocities in per-second units (position velocity in m/s, rotational velocity as (6D - identity) per
second): every input channel is of order 1 and nothing depends on where the recording happened. Its
pose output comes in the same frame; `pose_to_world` turns the root orientation back. (The local
joint rotations and the root translation from the head do not depend on the frame.)

Shapes: B windows, W frames; sparse (B, W, 54), pose6d (B, W, 132).
"""
from __future__ import annotations

import torch

from ..geom.rotations import sixd_to_matrix, yaw_matrix

Tensor = torch.Tensor

FPS = 60.0                                    # the features' frame rate: velocities per frame -> per second
_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)  # matrix_to_6d(eye(3)): first two columns


def heading(rot: Tensor) -> Tensor:
    """Yaw (radians, about world Z) of where a global rotation's +Z axis points: (..., 3, 3) -> (...)."""
    f = rot[..., :, 2]
    return torch.atan2(f[..., 1], f[..., 0])


def head_heading(sparse: Tensor) -> Tensor:
    """(..., 54) -> (...) heading of the tracked head."""
    return heading(sixd_to_matrix(sparse[..., 0:6]))


def turn_windows(sparse: Tensor, pose6d: Tensor | None, yaw: Tensor, shift: Tensor) -> tuple[Tensor, Tensor | None]:
    """Turn whole windows about world Z by `yaw` (B, 3, 3), then move them by `shift` (B, 3).

    Global rotations (6D columns), positions and position velocities turn; rotational velocities
    R(t-1)^T R(t) are yaw-invariant; of the pose only the root orientation (first 6 values) turns.
    """
    b, w = sparse.shape[:2]
    yt = yaw.transpose(1, 2).to(sparse.dtype)

    def turn(x: Tensor, k: int) -> Tensor:  # (B, W, 3k) of 3-vectors -> turned
        return torch.bmm(x.reshape(b, w * k, 3), yt).reshape(b, w, 3 * k)

    pos = turn(sparse[..., 36:45], 3).reshape(b, w, 3, 3) + shift[:, None, None, :].to(sparse.dtype)
    sp = torch.cat([turn(sparse[..., 0:18], 6), sparse[..., 18:36], pos.reshape(b, w, 9),
                    turn(sparse[..., 45:54], 3)], dim=-1)
    if pose6d is None:
        return sp, None
    po = torch.cat([turn(pose6d[..., 0:6], 2), pose6d[..., 6:]], dim=-1)
    return sp, po


def window_frame(sparse: Tensor) -> tuple[Tensor, Tensor]:
    """The turn (B, 3, 3) and shift (B, 3) that take each window to its body-centred frame."""
    mid = sparse[:, sparse.shape[1] // 2]                        # (B, 54)
    yaw = yaw_matrix(-head_heading(mid))                         # head faces +X
    xy = torch.zeros(sparse.shape[0], 3, dtype=sparse.dtype, device=sparse.device)
    xy[:, :2] = mid[:, 36:38]
    shift = -(yaw.to(sparse.dtype) @ xy.unsqueeze(-1)).squeeze(-1)  # the turned head lands on the Z axis
    return yaw, shift


def to_canonical(sparse: Tensor, pose6d: Tensor | None = None) -> tuple[Tensor, Tensor | None, Tensor]:
    """World-frame windows -> (canonical sparse, canonical pose or None, the turn (B, 3, 3) used)."""
    yaw, shift = window_frame(sparse)
    sp, po = turn_windows(sparse, pose6d, yaw, shift)
    ident = torch.tensor(_IDENTITY_6D, dtype=sp.dtype, device=sp.device).repeat(3)
    sp = torch.cat([sp[..., 0:18], (sp[..., 18:36] - ident) * FPS, sp[..., 36:45], sp[..., 45:54] * FPS], dim=-1)
    return sp, po, yaw


def pose_to_world(pose6d: Tensor, yaw: Tensor) -> Tensor:
    """Canonical pose (B, W, 132) -> world pose: the root orientation turned back by yaw^T."""
    b, w = pose6d.shape[:2]
    root = torch.bmm(pose6d[..., 0:6].reshape(b, w * 2, 3), yaw.to(pose6d.dtype)).reshape(b, w, 6)
    return torch.cat([root, pose6d[..., 6:]], dim=-1)


def model_frame(enabled: bool, sparse: Tensor, pose6d: Tensor | None = None
                ) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """What a model with ModelConfig.canonical = `enabled` is fed: to_canonical, or the windows as they are
    (turn None). The one switch for training, validation and inference."""
    if not enabled:
        return sparse, pose6d, None
    return to_canonical(sparse, pose6d)


def pose_from_model_frame(pose6d: Tensor, yaw: Tensor | None) -> Tensor:
    """The inverse of model_frame for the model's pose output (turn None: unchanged)."""
    return pose6d if yaw is None else pose_to_world(pose6d, yaw)
