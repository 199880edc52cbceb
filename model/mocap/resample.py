"""Resampling a motion by time: local rotations by slerp, root translation linearly, any rate ratio.

A thin torch wrapper over the numpy core ``model.geom.resample`` (the one resampler, also used for
VR recordings). Output frames sit at t = k / fps (k an integer) inside the motion's span: a motion
starts at t = 0, so its output starts at frame 0 and ends at the last k / fps <= duration.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ..body.motion import Motion
from ..geom.resample import resample_tracks
from ..geom.rotations import matrix_to_quaternion, quaternion_to_matrix

Tensor = torch.Tensor


def resample_rotations(local_rot: Tensor, trans: Tensor, fps_in: float, fps_out: float) -> tuple[Tensor, Tensor]:
    """(N, J, 3, 3) local rotations and (N, 3) translations sampled at fps_in -> the same at fps_out.

    Frame k of the output is the motion at k / fps_out seconds; the output covers the input's
    duration (its last frame is at or before the input's last sample). Dtypes are kept; equal rates
    return the inputs themselves.
    """
    n = local_rot.shape[0]
    if n == 0:
        raise ValueError("cannot resample an empty motion")
    if fps_in <= 0 or fps_out <= 0:
        raise ValueError(f"frame rates must be positive, got {fps_in} -> {fps_out}")
    if abs(fps_in - fps_out) < 1e-9:
        return local_rot, trans
    times = np.arange(n, dtype=np.float64) / fps_in
    quats = matrix_to_quaternion(local_rot.detach().cpu().double()).numpy()
    _, q, p = resample_tracks(times, fps_out, quats, trans.detach().cpu().double().numpy())
    rot = quaternion_to_matrix(torch.from_numpy(q)).to(dtype=local_rot.dtype, device=local_rot.device)
    return rot, torch.from_numpy(p).to(dtype=trans.dtype, device=trans.device)


def resample_motion(motion: Motion, fps: float) -> Motion:
    """`motion` at a new frame rate (see `resample_rotations`); meta records the old rate."""
    rot, trans = resample_rotations(motion.local_rot, motion.trans, motion.fps, fps)
    meta = dict(motion.meta)
    meta["resampled_from_fps"] = motion.fps
    return replace(motion, local_rot=rot, trans=trans, fps=float(fps), meta=meta)
