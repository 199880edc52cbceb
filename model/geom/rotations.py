"""Batched rotation conversions in torch.

Conventions used everywhere in the project:
- rotation matrices act on column vectors (v' = R @ v);
- 6D = the first two *columns* of the matrix, flattened as [c0x, c0y, c0z, c1x, c1y, c1z]
  (Zhou et al. 2019); the way back is Gram-Schmidt;
- quaternions are scalar-first (w, x, y, z), unit length;
- axis-angle is a 3-vector whose direction is the axis and whose norm is the angle (radians).
All functions take any leading batch shape.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

Tensor = torch.Tensor


def matrix_to_6d(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 6): first two columns."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def sixd_to_matrix(d6: Tensor) -> Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (works for un-normalised network output)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def axis_angle_to_matrix(aa: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3), Rodrigues; stable near zero angle."""
    return quaternion_to_matrix(axis_angle_to_quaternion(aa))


def axis_angle_to_quaternion(aa: Tensor) -> Tensor:
    angle = aa.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    small = angle < 1e-6
    # sin(x/2)/x with its Taylor series near 0
    k = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / angle.clamp_min(1e-12))
    return torch.cat([torch.cos(half), aa * k], dim=-1)


def quaternion_to_axis_angle(q: Tensor) -> Tensor:
    q = F.normalize(q, dim=-1)
    q = torch.where(q[..., :1] < 0, -q, q)  # shortest arc
    xyz = q[..., 1:]
    s = xyz.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    small = s < 1e-6
    k = torch.where(small, 2.0 / q[..., :1].clamp_min(1e-12), angle / s.clamp_min(1e-12))
    return xyz * k


def matrix_to_axis_angle(m: Tensor) -> Tensor:
    return quaternion_to_axis_angle(matrix_to_quaternion(m))


def relative_angle(a: Tensor, b: Tensor) -> Tensor:
    """(..., 3, 3) pairs -> (...) geodesic angle in radians of the turn from a to b: the axis-angle norm of
    a^T b (through the quaternion, so near zero it is not swamped, as acos of the trace is, by how far
    float32-made matrices are from orthonormal)."""
    return matrix_to_axis_angle(a.transpose(-1, -2) @ b).norm(dim=-1)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """(..., 4) wxyz -> (..., 3, 3)."""
    q = F.normalize(q, dim=-1)
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = torch.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 4) wxyz with w >= 0; picks the best-conditioned branch per element."""
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # four candidate (unnormalised) quaternions, each scaled by 4*|component|
    cands = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # (..., 4 candidates, 4)
    diag = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = diag.argmax(dim=-1, keepdim=True)
    q = torch.gather(cands, -2, best.unsqueeze(-1).expand(best.shape[:-1] + (1, 4))).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a*b (wxyz): rotation b first, then a."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quaternion_slerp(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
    """Shortest-path slerp between unit quaternions a and b; t broadcasts as (...,) or (..., 1)."""
    if t.dim() == a.dim() - 1:
        t = t.unsqueeze(-1)
    dot = (a * b).sum(-1, keepdim=True)
    b = torch.where(dot < 0, -b, b)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_t = torch.sin(theta)
    near = sin_t < 1e-6
    wa = torch.where(near, 1 - t, torch.sin((1 - t) * theta) / sin_t.clamp_min(1e-12))
    wb = torch.where(near, t, torch.sin(t * theta) / sin_t.clamp_min(1e-12))
    return F.normalize(wa * a + wb * b, dim=-1)


def euler_to_matrix(angles_deg: Tensor, order: str) -> Tensor:
    """Intrinsic Euler angles in degrees, applied in the order given (BVH convention).

    ``order`` like "ZXY" means R = Rz(a0) @ Rx(a1) @ Ry(a2) with angles_deg[..., i] for order[i].
    """
    rad = torch.deg2rad(angles_deg)
    out = None
    for i, axis in enumerate(order.upper()):
        r = _axis_matrix(rad[..., i], axis)
        out = r if out is None else out @ r
    return out


def yaw_matrix(angle: Tensor) -> Tensor:
    """(...,) radians -> (..., 3, 3) rotations about world Z (the vertical axis of the Z-up world)."""
    return _axis_matrix(angle, "Z")


def _axis_matrix(a: Tensor, axis: str) -> Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    if axis == "X":
        rows = [o, z, z, z, c, -s, z, s, c]
    elif axis == "Y":
        rows = [c, z, s, z, o, z, -s, z, c]
    elif axis == "Z":
        rows = [c, -s, z, s, c, z, z, z, o]
    else:
        raise ValueError(f"unknown rotation axis {axis!r}")
    return torch.stack(rows, -1).reshape(a.shape + (3, 3))
