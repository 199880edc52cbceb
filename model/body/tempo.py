"""Tempo augmentation: a training window replayed s times faster (s < 1: slower).

Bandai-1's test takes pair actions with styles no training take pairs, and part of what a style such as "old"
or "tired" changes is the tempo (a hypothesis, to be measured in a run). Re-timing windows shows the model
each action at tempi it was not performed at. Frames are read at fractional positions of the take; rotations (6D) and
positions are interpolated linearly between neighbouring frames and the 6D re-orthonormalised (at 60 fps
neighbours are close, so this is slerp to well under a degree); the tracking velocities are then recomputed
from the re-timed frames as ``features.sparse_from_globals`` defines them, so they scale with s.
"""
from __future__ import annotations

import torch

from ..geom.rotations import matrix_to_6d, sixd_to_matrix

Tensor = torch.Tensor


def window_positions(first: Tensor, speed: Tensor, window: int, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Fractional source frames (B, window + 1) of re-timed windows, and the speeds actually used (B,).

    The window of `window` frames starting at `first` is re-timed about its centre; position 0 is the frame
    the first output frame's velocities are taken from. The span is kept inside the take's frames
    [lo, hi] (per window): a window near an end shifts inward, and a speed whose span does not fit the
    take is lowered to what does. At speed 1 the positions are first - 1 .. first + window - 1.
    """
    first, lo, hi = first.double(), lo.double(), hi.double()
    speed = torch.minimum(speed.double(), (hi - lo) / window)
    start = first + (window - 1) / 2 - speed * (window + 1) / 2
    start = torch.maximum(torch.minimum(start, hi - speed * window), lo)
    pos = start[:, None] + speed[:, None] * torch.arange(window + 1, dtype=torch.float64)
    return torch.maximum(torch.minimum(pos, hi[:, None]), lo[:, None]), speed  # (rounding never leaves the take)


def _interpolate(frames: Tensor, pos: Tensor) -> Tensor:
    """frames (N, D) read at fractional positions pos (B, W) -> (B, W, D), linear between neighbours."""
    i0 = pos.floor().long().clamp(0, frames.shape[0] - 1)
    i1 = (i0 + 1).clamp_max(frames.shape[0] - 1)
    w = (pos - i0.double()).clamp(0.0, 1.0).to(frames.dtype)[..., None]
    return frames[i0] * (1 - w) + frames[i1] * w


def _orthonormal_6d(d6: Tensor) -> Tensor:
    """(..., 6) -> the 6D of the nearest rotation by Gram-Schmidt (what sixd_to_matrix reads it as)."""
    return matrix_to_6d(sixd_to_matrix(d6))


def retime_windows(sparse: Tensor, pose6d: Tensor, pos: Tensor) -> tuple[Tensor, Tensor]:
    """Re-timed windows from a take-concatenated corpus.

    sparse (N, 54) and pose6d (N, 132) are every frame of the corpus; pos (B, W + 1) are fractional frames
    (``window_positions``). Returns sparse (B, W, 54) and pose6d (B, W, 132) at pos[:, 1:], the velocities
    of each frame taken against the position before it.
    """
    s = _interpolate(sparse, pos)                                          # (B, W+1, 54)
    rot = sixd_to_matrix(s[..., 0:18].unflatten(-1, (3, 6)))             # (B, W+1, 3, 3, 3) global rotations
    p = s[..., 36:45].unflatten(-1, (3, 3))                               # (B, W+1, 3, 3) global positions
    rot_vel = rot[:, :-1].transpose(-1, -2) @ rot[:, 1:]                  # R(t-1)^-1 R(t)
    pos_vel = p[:, 1:] - p[:, :-1]
    out = torch.cat([matrix_to_6d(rot[:, 1:]).flatten(-2), matrix_to_6d(rot_vel).flatten(-2),
                     p[:, 1:].flatten(-2), pos_vel.flatten(-2)], dim=-1)  # (B, W, 54)
    q = _interpolate(pose6d, pos[:, 1:])                                   # (B, W, 132)
    q = _orthonormal_6d(q.unflatten(-1, (-1, 6))).flatten(-2)
    return out.to(sparse.dtype), q.to(pose6d.dtype)
