"""Batched rotation conversions in numpy (float64), for the code that must run without torch.

The same conventions as model/rotations.py (the torch version the network uses):
- rotation matrices act on column vectors (v' = R @ v), right-handed;
- quaternions are scalar-first (w, x, y, z); readers that meet (x, y, z, w) in a file reorder
  before calling these;
- Euler angles are intrinsic, in degrees, applied in the order given (BVH convention): order "ZXY"
  means R = Rz(a0) @ Rx(a1) @ Ry(a2) with a_i = angles[..., i];
- every function takes any leading batch shape.

Numpy only: model/tracking/formats/, model/tracking/recording.py and model/mocap/bvh.py import this,
and the first two must import inside Blender where torch may be missing.
"""
from __future__ import annotations

import numpy as np

_AXES = "XYZ"

__all__ = ["axis_rotation", "euler_to_matrix", "matrix_to_euler", "quat_to_matrix", "matrix_to_quat",
           "quat_slerp", "project_to_rotation", "rotation_between"]


def _axis_index(axis: str) -> int:
    i = _AXES.find(axis.upper()) if len(axis) == 1 else -1
    if i < 0:
        raise ValueError(f"unknown rotation axis {axis!r} (expected one of x, y, z)")
    return i


def _rot_rad(axis: str, rad: np.ndarray) -> np.ndarray:
    """Right-handed rotation by ``rad`` radians (...,) about one coordinate axis -> (..., 3, 3)."""
    i = _axis_index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3  # (i, j, k) cyclic: R e_j = cos e_j + sin e_k
    c, s = np.cos(rad), np.sin(rad)
    out = np.zeros(np.shape(rad) + (3, 3))
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., k, j] = s
    out[..., j, k] = -s
    return out


def axis_rotation(axis: str, deg: float | np.ndarray) -> np.ndarray:
    """Right-handed rotation by ``deg`` degrees about "x", "y" or "z" (either case); (..., 3, 3)."""
    return _rot_rad(axis, np.deg2rad(np.asarray(deg, dtype=np.float64)))


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(..., k) degrees for the k axes in ``order`` -> (..., 3, 3); R = R_order[0] @ R_order[1] @ ...

    ``order`` is any string of axes ("ZXY", "ZX", "x", ...; case does not matter); "" gives identity.
    Angle columns beyond ``len(order)`` are ignored.
    """
    rad = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    if len(order) and (rad.ndim == 0 or rad.shape[-1] < len(order)):
        raise ValueError(f"angles must be (..., {len(order)}) for order {order!r}, got shape {rad.shape}")
    out = np.broadcast_to(np.eye(3), rad.shape[:-1] + (3, 3)).copy()
    for n, axis in enumerate(order):
        out = out @ _rot_rad(axis, rad[..., n])
    return out


def matrix_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) degrees with m = R_a(x0) @ R_b(x1) @ R_c(x2) for a three-axis ``order``.

    ``order`` is a permutation of XYZ (either case). Angles: x0, x2 in [-180, 180], x1 in [-90, 90].
    At gimbal lock (|x1| = 90, where only x0 -+ x2 is defined) x2 is set to 0. Near lock the angles
    are ill-conditioned, but x2 is computed from x0 so that the angles still rebuild ``m`` to rounding.
    """
    up = order.upper()
    if len(up) != 3 or sorted(up) != list(_AXES):
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    i, j, k = (_AXES.index(a) for a in up)
    e = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for a cyclic order (XYZ, YZX, ZXY), -1 otherwise
    m = np.asarray(m, dtype=np.float64)
    # row i of m is (cos b cos c, -e cos b sin c, e sin b) in the (i, j, k) components
    cos_b = np.hypot(m[..., i, i], m[..., i, j])
    b = np.arctan2(e * m[..., i, k], cos_b)
    lock = cos_b < 1e-12
    # column k is R_i(a) @ (e sin b e_i + cos b e_k): a from its j and k components; at lock, column
    # j (= R_i(a) e_j since c = 0) gives a instead
    a = np.where(lock, np.arctan2(e * m[..., k, j], m[..., j, j]), np.arctan2(-e * m[..., j, k], m[..., k, k]))
    # row j of R_i(a)^T m = R_b R_c is row j of R_c(c): (e sin c, cos c) in the (i, j) components
    ca, sa = np.cos(a), np.sin(a)
    c = np.arctan2(e * ca * m[..., j, i] + sa * m[..., k, i], ca * m[..., j, j] + e * sa * m[..., k, j])
    c = np.where(lock, 0.0, c)
    return np.rad2deg(np.stack([a, b, c], axis=-1))


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) with _skew(v) @ u = cross(v, u)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def axis_angle_rotation(axis: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations by ``rad`` (...) radians about the unit ``axis`` (..., 3) (Rodrigues)."""
    k = _skew(np.asarray(axis, dtype=np.float64))
    s, c = np.sin(rad)[..., None, None], np.cos(rad)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz (normalised here) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, v = q[..., 0, None, None], q[..., 1:]
    # Rodrigues in quaternion form: (w^2 - |v|^2) I + 2 v v^T + 2 w [v]x
    return ((w * w - np.sum(v * v, axis=-1)[..., None, None]) * np.eye(3)
            + 2.0 * v[..., :, None] * v[..., None, :] + 2.0 * w * _skew(v))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) wxyz with w >= 0, from the best-conditioned of four formulas.

    Row n of the symmetric matrix below is 4 q_n q (q = w, x, y, z); the row with the largest
    diagonal (the largest |q_n|) is normalised.
    """
    m = np.asarray(m, dtype=np.float64)
    tr = np.trace(m, axis1=-2, axis2=-1)
    sym = m + np.swapaxes(m, -1, -2)
    asym = m - np.swapaxes(m, -1, -2)
    k4 = np.empty(m.shape[:-2] + (4, 4))
    k4[..., 0, 0] = 1.0 + tr
    k4[..., 0, 1:] = np.stack([asym[..., 2, 1], asym[..., 0, 2], asym[..., 1, 0]], axis=-1)
    k4[..., 1:, 0] = k4[..., 0, 1:]
    k4[..., 1:, 1:] = sym + (1.0 - tr)[..., None, None] * np.eye(3)
    diag = np.nan_to_num(np.diagonal(k4, axis1=-2, axis2=-1), nan=-1.0)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(k4, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path slerp between unit wxyz quaternions a, b (..., 4) at fractions t (...,).

    t = 0 gives a, t = 1 gives b (or -b, the same rotation); the result is normalised.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))  # in [0, pi/2]
    # sin(u theta) / sin(theta) = u sinc(u theta / pi) / sinc(theta / pi): no 0/0 as theta -> 0, and
    # sinc(theta / pi) >= 2 / pi here
    s = np.sinc(theta / np.pi)
    q = ((1.0 - t) * np.sinc((1.0 - t) * theta / np.pi) * a + t * np.sinc(t * theta / np.pi) * b) / s
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def project_to_rotation(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest rotation (Frobenius norm; the polar factor) to each (..., 3, 3) matrix, and how far it was.

    Returns (R (..., 3, 3), residual (...,)) with residual the largest |singular value - 1|, i.e. how
    much scale or shear was removed. Where the nearest orthogonal matrix is a reflection (det < 0), the
    singular vector of the smallest singular value is flipped, giving the nearest proper rotation. Also
    the chordal mean of rotations: project their sum.
    """
    m = np.asarray(m, dtype=np.float64)
    u, s, vt = np.linalg.svd(m)
    d = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    u[..., :, -1] *= d[..., None]
    return u @ vt, np.max(np.abs(s - 1.0), axis=-1)


def rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smallest rotation (..., 3, 3) taking direction u to direction v (both (..., 3), any length).

    Antiparallel directions give a half turn about an axis perpendicular to u; a zero-length input
    gives the identity.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    axis = np.cross(u, v)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)  # sin of the angle
    c = np.sum(u * v, axis=-1, keepdims=True)          # cos of the angle
    ref = np.where(np.abs(u[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    alt = np.cross(u, ref)
    alt = alt / np.maximum(np.linalg.norm(alt, axis=-1, keepdims=True), 1e-12)
    # nearly antiparallel: the cross product's direction is mostly rounding error (about 1e-16 / sin),
    # so take an exact half turn about a perpendicular axis instead (off by at most the 1e-9 rad left)
    anti = (s <= 1e-9) & (c < 0)
    k = np.where(anti, alt, np.where(s > 1e-12, axis / np.maximum(s, 1e-12), 0.0))
    s = np.where(anti, 0.0, s)
    c = np.where(anti, -1.0, c)
    kx = _skew(k)
    # Rodrigues with sin = s, cos = c: I + sin [k]x + (1 - cos) [k]x^2
    return np.eye(3) + s[..., None] * kx + (1.0 - c)[..., None] * (kx @ kx)
