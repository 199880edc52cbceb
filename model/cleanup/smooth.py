"""Optional smoothing of a reconstructed Motion: a zero-phase Gaussian low-pass on rotations and root.

Each joint's local rotation becomes a sign-continuous quaternion track, filtered component-wise with a
symmetric Gaussian kernel (no lag: the filter is applied forwards and backwards at once) and
renormalised; the root translation gets the same kernel. ``sigma_s`` is the kernel's standard deviation
in seconds: 0.03 s (``DEFAULT_SIGMA_S``, the documented setting; the gain halves at about 6 Hz) removes
frame-to-frame jitter and keeps steps, waves and turns (bundled sample and weights, default cleanup:
jitter -80 %, MPJPE +0.04 cm, hands within 1 cm of the controllers; 0.05 s: -80 %, +0.15 cm, 1.7 cm). The ends
are padded by reflection, so the first and last frames keep their values' trend.

Run it before model/cleanup/clean.py: the pins (head, hands, feet) are then laid exactly on top of
the smoothed body. The pins follow the tracked head and controllers, whose own jitter would come back
with them, so with smoothing on the pin targets get the same kernel (``smooth_transforms``).
"""
from __future__ import annotations

import numpy as np
import torch

from ..body.motion import Motion
from ..errors import OptionError
from ..geom.rotations import matrix_to_quaternion, quaternion_to_matrix
from ..mocap.target import continuous_quaternions

__all__ = ["smooth_motion", "smooth_transforms", "gaussian_filter", "DEFAULT_SIGMA_S"]

DEFAULT_SIGMA_S = 0.03


def gaussian_filter(x: np.ndarray, sigma: float) -> np.ndarray:
    """Zero-phase Gaussian filter along axis 0 (sigma in samples), ends padded by reflection."""
    x = np.asarray(x, dtype=np.float64)
    if sigma <= 0 or len(x) < 3:
        return x.copy()
    r = max(1, int(np.ceil(3 * sigma)))
    r = min(r, len(x) - 1)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    flat = x.reshape(len(x), -1)
    pad = np.pad(flat, ((r, r), (0, 0)), mode="reflect", reflect_type="odd")
    out = np.stack([np.convolve(pad[:, i], k, mode="valid") for i in range(flat.shape[1])], axis=1)
    return out.reshape(x.shape)


def _smooth_rotations(rot: torch.Tensor, sigma: float) -> torch.Tensor:
    """Rotation matrices (N, ..., 3, 3) low-passed along axis 0 as sign-continuous quaternions (float64)."""
    q = continuous_quaternions(matrix_to_quaternion(rot.double()).numpy())   # (N, ..., 4)
    q = gaussian_filter(q, sigma)
    q /= np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    return quaternion_to_matrix(torch.from_numpy(q))


def _check_sigma(sigma_s: float) -> None:
    if not 0 <= sigma_s <= 1.0:
        raise OptionError(f"smoothing sigma must be within 0-1 s, got {sigma_s:g}")


def smooth_motion(motion: Motion, sigma_s: float = DEFAULT_SIGMA_S) -> Motion:
    """A new Motion low-passed with a Gaussian of ``sigma_s`` seconds (0: an unchanged copy)."""
    _check_sigma(sigma_s)
    sigma = sigma_s * float(motion.fps)
    rot = motion.local_rot.detach().cpu().double()
    trans = motion.trans.detach().cpu().double().numpy()
    if sigma > 0 and motion.num_frames >= 3:
        rot = _smooth_rotations(rot, sigma)
        trans = gaussian_filter(trans, sigma)
    return Motion(rot.to(motion.local_rot.dtype), torch.from_numpy(np.ascontiguousarray(trans)).to(motion.trans.dtype),
                  motion.fps, gender=motion.gender, betas=motion.betas, source=motion.source,
                  meta={**motion.meta, "smoothed_sigma_s": float(sigma_s)}, scale=motion.scale)


def smooth_transforms(transforms: np.ndarray, fps: float, sigma_s: float = DEFAULT_SIGMA_S) -> np.ndarray:
    """Rigid transforms (N, ..., 4, 4), e.g. a Take's tracked joints, low-passed like smooth_motion.

    The pins of model/cleanup/clean.py follow these, so a smoothed body keeps smooth head and hands.
    """
    _check_sigma(sigma_s)
    t = np.array(transforms, dtype=np.float64)
    sigma = sigma_s * float(fps)
    if sigma <= 0 or len(t) < 3:
        return t
    t[..., :3, :3] = _smooth_rotations(torch.from_numpy(t[..., :3, :3]), sigma).numpy()
    t[..., :3, 3] = gaussian_filter(t[..., :3, 3], sigma)
    return t
