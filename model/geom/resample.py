"""Resampling by time, the one core: rotations by slerp, positions linearly; any rate, any timestamps.

Numpy only (the tracking readers resample inside Blender, where torch may be missing). Everything
that changes a frame rate goes through here: ``model.mocap.resample`` (motions, torch tensors; also
what ``model.convert.resample`` and the add-on use) and ``model.tracking.recording`` (VR recordings).

- ``output_times``: the grid, t = k / fps (k an integer) inside [t_first, t_last];
- ``sample_tracks``: tracks given at increasing times, evaluated at any query times (each query is
  interpolated between the two samples around it; queries outside the span hold the end sample);
- ``resample_tracks``: both, after checking the input.
"""
from __future__ import annotations

import math

import numpy as np

from .rotations_np import quat_slerp

__all__ = ["TIME_TOL", "output_times", "sample_tracks", "resample_tracks"]

TIME_TOL = 1e-9  # seconds: an output time this close outside the input span still counts as inside


def output_times(t_first: float, t_last: float, fps: float, *, tol: float = TIME_TOL) -> np.ndarray:
    """All k / fps (float64) with t_first - tol <= k / fps <= t_last + tol (k integer)."""
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if t_last < t_first:
        raise ValueError(f"time span is empty ({t_first} .. {t_last})")
    k0 = math.ceil(t_first * fps - tol * fps)
    k1 = math.floor(t_last * fps + tol * fps)
    return np.arange(k0, k1 + 1, dtype=np.float64) / fps


def _brackets(times: np.ndarray, t_out: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left index i, right index i+1 and weight w in [0, 1] of each output time."""
    n = times.shape[0]
    if n == 1:
        z = np.zeros(t_out.shape, dtype=np.int64)
        return z, z, np.zeros(t_out.shape, dtype=np.float64)
    i = np.clip(np.searchsorted(times, t_out, side="right") - 1, 0, n - 2)
    t0, t1 = times[i], times[i + 1]
    w = np.clip((t_out - t0) / (t1 - t0), 0.0, 1.0)
    return i, i + 1, w


def sample_tracks(times: np.ndarray, t_out: np.ndarray, quats: np.ndarray | None = None,
                  positions: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Tracks given at `times` (N,) seconds, increasing, evaluated at `t_out` (M,) seconds.

    quats (N, ..., 4) unit wxyz are slerped (shortest path), positions (N, ..., 3) interpolated
    linearly (float64). Returns (quats (M, ..., 4) or None, positions (M, ..., 3) or None).
    """
    times = np.asarray(times, dtype=np.float64)
    t_out = np.asarray(t_out, dtype=np.float64)
    for name, x in (("quats", quats), ("positions", positions)):
        if x is not None and len(x) != times.shape[0]:
            raise ValueError(f"{name} has {len(x)} frames but times has {times.shape[0]}")
    i0, i1, w = _brackets(times, t_out)
    q_out = p_out = None
    if quats is not None:
        quats = np.asarray(quats, dtype=np.float64)
        a, b = quats[i0], quats[i1]
        q_out = quat_slerp(a, b, np.broadcast_to(w.reshape((-1,) + (1,) * (quats.ndim - 2)), a.shape[:-1]))
    if positions is not None:
        positions = np.asarray(positions, dtype=np.float64)
        wp = w.reshape((-1,) + (1,) * (positions.ndim - 1))
        p_out = positions[i0] * (1 - wp) + positions[i1] * wp
    return q_out, p_out


def resample_tracks(times: np.ndarray, fps: float, quats: np.ndarray | None = None,
                    positions: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Resample tracks given at `times` (N,) seconds, strictly increasing, to t = k / fps in their span.

    quats (N, ..., 4) wxyz are slerped (shortest path), positions (N, ..., 3) interpolated linearly.
    Returns (new_times (M,), quats (M, ..., 4) or None, positions (M, ..., 3) or None), float64.
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or times.shape[0] == 0:
        raise ValueError("times must be a non-empty 1-D sequence")
    if times.shape[0] > 1 and not bool(np.all(times[1:] > times[:-1])):
        raise ValueError("times must be strictly increasing")
    t_out = output_times(float(times[0]), float(times[-1]), fps)
    q_out, p_out = sample_tracks(times, t_out, quats, positions)
    return t_out, q_out, p_out
