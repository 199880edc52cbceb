"""Resampling by time, the one core: rotations by slerp, positions linearly; any rate, any timestamps.

Numpy only (the tracking readers resample inside Blender, where torch may be missing). Everything
that changes a frame rate goes through here: ``model.mocap.resample`` (motions, torch tensors; also
what ``model.convert.resample`` and the add-on use) and ``model.tracking.recording`` (VR recordings).

- ``output_times``: the grid, t = k / fps (k an integer) inside [t_first, t_last];
- ``sample_tracks``: tracks given at increasing times, evaluated at any query times (each query is
  interpolated between the two samples around it; queries outside the span hold the end sample);
- ``resample_tracks``: both, after checking the input;
- the bounds every reader checks before it allocates anything by time: ``MIN_RATE_HZ`` .. ``MAX_RATE_HZ``
  for a file's sample rate, ``MAX_DURATION_S`` (10 h) for its span, and ``MAX_FRAMES`` for any output
  (``check_rate``, ``check_duration``; ``output_times`` refuses a grid longer than ``MAX_FRAMES``).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError, OptionError
from .rotations_np import quat_slerp

__all__ = ["TIME_TOL", "MIN_RATE_HZ", "MAX_RATE_HZ", "MAX_DURATION_S", "MAX_FRAMES", "check_rate",
           "check_duration", "output_times", "sample_tracks", "resample_tracks"]

TIME_TOL = 1e-9  # seconds: an output time this close outside the input span still counts as inside

# Plausible recordings: a sample rate from 1 Hz (a slow logger) to 1 kHz (optical mocap), at most 10 hours.
MIN_RATE_HZ = 1.0
MAX_RATE_HZ = 1000.0
MAX_DURATION_S = 10 * 3600.0
MAX_FRAMES = int(MAX_DURATION_S * 240) + 1  # any output grid: 10 h at up to 240 fps


def check_rate(rate_hz: float, what: str, *, error: type[InputError] = InputError, **where) -> float:
    """``rate_hz`` as a float if it is a plausible sample rate, else ``error`` (``where``: path/line/field)."""
    try:
        r = float(rate_hz)
    except (TypeError, ValueError, OverflowError):
        raise error(f"{what} is not a number ({rate_hz!r})", **where) from None
    if not (math.isfinite(r) and MIN_RATE_HZ <= r <= MAX_RATE_HZ):
        raise error(f"{what} is {r:.6g} frames per second; a recording has {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} "
                    f"(a frame time of {1 / MAX_RATE_HZ:g} to {1 / MIN_RATE_HZ:g} s)", **where)
    return r


def check_duration(seconds: float, what: str, *, error: type[InputError] = InputError, hint: str = "",
                   **where) -> float:
    """``seconds`` if it is a plausible recording length (finite, at most ``MAX_DURATION_S``), else ``error``."""
    s = float(seconds)
    if not (math.isfinite(s) and 0 <= s <= MAX_DURATION_S):
        raise error(f"{what} is {s:.6g} s, more than the {MAX_DURATION_S / 3600:g} h a recording may last"
                    + (f"; {hint}" if hint else ""), **where)
    return s


def output_times(t_first: float, t_last: float, fps: float, *, tol: float = TIME_TOL) -> np.ndarray:
    """All k / fps (float64) with t_first - tol <= k / fps <= t_last + tol (k integer)."""
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    if t_last < t_first:
        raise ValueError(f"time span is empty ({t_first} .. {t_last})")
    if not (math.isfinite(t_first) and math.isfinite(t_last)):
        raise ValueError(f"time span is not finite ({t_first} .. {t_last})")
    span = (t_last - t_first) * fps
    if not span <= MAX_FRAMES:
        raise OptionError(f"{t_last - t_first:.6g} s at {fps:g} fps would be {span:,.0f} frames, more than "
                          f"the {MAX_FRAMES:,} an output may have ({MAX_DURATION_S / 3600:g} h at 240 fps)")
    if max(abs(t_first), abs(t_last)) * fps > 2.0 ** 52:
        raise ValueError(f"times too large for a frame grid ({t_first} .. {t_last} s)")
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
