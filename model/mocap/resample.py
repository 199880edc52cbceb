"""Resampling by time: rotations by slerp, positions linearly; any rate ratio, any input timestamps.

Output frames sit at t = k / fps (k an integer) inside the input span [t_first, t_last]; a
`Motion` starts at t = 0, so its output starts at frame 0 and ends at the last k/fps <= duration.
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch

from ..body.motion import Motion
from ..geom.rotations import matrix_to_quaternion, quaternion_slerp, quaternion_to_matrix

Tensor = torch.Tensor
_EPS = 1e-9  # seconds: an output time this close past the last input still counts as inside


def output_times(t_first: float, t_last: float, fps: float, dtype: torch.dtype = torch.float64) -> Tensor:
    """All k / fps with t_first <= k / fps <= t_last (k integer)."""
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if t_last < t_first:
        raise ValueError(f"time span is empty ({t_first} .. {t_last})")
    k0 = math.ceil(t_first * fps - _EPS * fps)
    k1 = math.floor(t_last * fps + _EPS * fps)
    return torch.arange(k0, k1 + 1, dtype=torch.float64).div(fps).to(dtype)


def _brackets(times: Tensor, t_out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Left index i, right index i+1 and weight w in [0, 1] of each output time."""
    n = times.shape[0]
    if n == 1:
        z = torch.zeros(t_out.shape, dtype=torch.long)
        return z, z, torch.zeros(t_out.shape, dtype=torch.float64)
    i = torch.searchsorted(times, t_out, right=True) - 1
    i = i.clamp(0, n - 2)
    t0, t1 = times[i], times[i + 1]
    w = ((t_out - t0) / (t1 - t0)).clamp(0.0, 1.0)
    return i, i + 1, w


def resample_tracks(times: Tensor, fps: float, quats: Tensor | None = None, positions: Tensor | None = None
                    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Resample tracks given at `times` (N,) seconds, strictly increasing, to t = k / fps.

    quats (N, ..., 4) wxyz are slerped (shortest path), positions (N, ..., 3) interpolated linearly.
    Returns (new_times (M,), quats (M, ..., 4) or None, positions (M, ..., 3) or None).
    """
    times = torch.as_tensor(times, dtype=torch.float64)
    if times.dim() != 1 or times.shape[0] == 0:
        raise ValueError("times must be a non-empty 1-D sequence")
    if times.shape[0] > 1 and not bool((times[1:] > times[:-1]).all()):
        raise ValueError("times must be strictly increasing")
    for name, x in (("quats", quats), ("positions", positions)):
        if x is not None and x.shape[0] != times.shape[0]:
            raise ValueError(f"{name} has {x.shape[0]} frames but times has {times.shape[0]}")
    t_out = output_times(float(times[0]), float(times[-1]), fps)
    i0, i1, w = _brackets(times, t_out)
    q_out = p_out = None
    if quats is not None:
        wq = w.to(quats.dtype).reshape((-1,) + (1,) * (quats.dim() - 1))
        q_out = quaternion_slerp(quats[i0], quats[i1], wq.expand(quats[i0].shape[:-1] + (1,)))
    if positions is not None:
        wp = w.to(positions.dtype).reshape((-1,) + (1,) * (positions.dim() - 1))
        p_out = positions[i0] * (1 - wp) + positions[i1] * wp
    return t_out, q_out, p_out


def resample_motion(motion: Motion, fps: float) -> Motion:
    """`motion` at a new frame rate: local rotations slerped, root translation linear, by time."""
    n = motion.num_frames
    times = torch.arange(n, dtype=torch.float64) / motion.fps
    quats = matrix_to_quaternion(motion.local_rot.double())
    _, q, p = resample_tracks(times, fps, quats, motion.trans.double())
    meta = dict(motion.meta)
    meta["resampled_from_fps"] = motion.fps
    return replace(motion, local_rot=quaternion_to_matrix(q).to(motion.local_rot.dtype),
                   trans=p.to(motion.trans.dtype), fps=float(fps), meta=meta)
