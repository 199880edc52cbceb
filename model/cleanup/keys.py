"""Key reduction: keep few Bezier keys that reproduce a dense per-frame animation within a tolerance.

The dense animation is K channels sampled on every frame (N, K). A reduced one keeps the channels'
values at a subset of frames (the same frames for every channel, so a pose stays a pose) and gives
each key Bezier handles one third of the way to its neighbours, sloped as the dense curve is at that
frame (its central difference). Between two keys such a curve is exactly the cubic Hermite spline
through the two values with those slopes; Blender evaluates it the same way when the handles are set
explicitly (handle type FREE; ``mmd_blender/anim.py`` writes them), so what is checked here is what the
animator gets.

``reduce_keys`` starts from the first and last frame and, round after round, adds to every span
whose worst frame is off by more than ``tol`` that worst frame, until none is. "Off" is measured by
``error(approx)`` -> (N,) per-frame error of the approximated channels (N, K), e.g. the largest joint
position difference from the dense pose (``convert.rig_key_error``), so the tolerance is in metres of
joint position, not in channel units.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..errors import OptionError

__all__ = ["slopes", "hermite", "reduce_keys", "key_handles"]


def slopes(values: np.ndarray) -> np.ndarray:
    """(N, K) per-frame slopes (value per frame) of dense channels: central differences, one-sided at the ends."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) < 2:
        return np.zeros_like(v)
    return np.gradient(v, axis=0)


def hermite(keys: np.ndarray, values: np.ndarray, slope: np.ndarray, n: int) -> np.ndarray:
    """(n, K) channels on every frame 0..n-1 from key frames ``keys`` (M,) (sorted, first 0, last n-1)
    with their ``values`` and ``slope`` (M, K): a cubic Hermite spline per span."""
    keys = np.asarray(keys, dtype=np.int64)
    t = np.arange(n)
    seg = np.clip(np.searchsorted(keys, t, side="right") - 1, 0, len(keys) - 2)
    x0, x1 = keys[seg], keys[seg + 1]
    h = (x1 - x0).astype(np.float64)
    u = ((t - x0) / h)[:, None]
    y0, y1 = values[seg], values[seg + 1]
    m0, m1 = slope[seg] * h[:, None], slope[seg + 1] * h[:, None]
    u2, u3 = u * u, u * u * u
    return ((2 * u3 - 3 * u2 + 1) * y0 + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * y1 + (u3 - u2) * m1)


def reduce_keys(values: np.ndarray, error: Callable[[np.ndarray], np.ndarray], tol: float,
                forced: np.ndarray | None = None, max_rounds: int = 10_000) -> np.ndarray:
    """Sorted key frames (M,) such that the Hermite curve through them is within ``tol`` of the dense one
    by ``error`` on every frame (see module docstring). ``forced``: frames that must stay keys."""
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    if tol <= 0:
        raise OptionError(f"key reduction tolerance must be positive, got {tol:g}")
    if n <= 2:
        return np.arange(n)
    m = slopes(v)
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    if forced is not None:
        keep[np.asarray(forced, dtype=np.int64)] = True
    for _ in range(max_rounds):
        keys = np.nonzero(keep)[0]
        err = np.asarray(error(hermite(keys, v[keys], m[keys], n)), dtype=np.float64)
        err[keys] = 0.0
        if err.max() <= tol:
            return keys
        seg = np.clip(np.searchsorted(keys, np.arange(n), side="right") - 1, 0, len(keys) - 2)
        bad = err > tol
        # the worst frame of every span that has one over the tolerance
        order = np.lexsort((-err, seg))
        first = np.ones(n, dtype=bool)
        first[1:] = seg[order][1:] != seg[order][:-1]
        worst = order[first]
        keep[worst[bad[worst]]] = True
    return np.nonzero(keep)[0]


def key_handles(keys: np.ndarray, values: np.ndarray, slope: np.ndarray, frames: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Left and right Bezier handles (M, K, 2) as (frame, value) for keys at scene ``frames`` (M,)
    (frame units of the keys' spacing: ``frames = start + keys * step``): one third of the way to the
    neighbouring key, along the slope (per key index unit, converted to per scene frame)."""
    keys = np.asarray(keys, dtype=np.int64)
    frames = np.asarray(frames, dtype=np.float64)
    step = (frames[-1] - frames[0]) / max(keys[-1] - keys[0], 1) if len(keys) > 1 else 1.0
    d_prev = np.diff(frames, prepend=frames[0] - (frames[1] - frames[0] if len(frames) > 1 else 1.0))
    d_next = np.diff(frames, append=frames[-1] + (frames[-1] - frames[-2] if len(frames) > 1 else 1.0))
    s = slope / step  # value per scene frame
    left = np.stack([np.broadcast_to((frames - d_prev / 3)[:, None], values.shape),
                     values - s * (d_prev / 3)[:, None]], axis=-1)
    right = np.stack([np.broadcast_to((frames + d_next / 3)[:, None], values.shape),
                      values + s * (d_next / 3)[:, None]], axis=-1)
    return left, right
