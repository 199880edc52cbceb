"""Reconstructed SMPL motion -> what exporters and the Blender rig need; plus the ``model.convert`` CLI.

Everything here is pure math (torch/numpy), shared by the Blender extension, its headless batch command
and the plain-Python CLI:

- the SMPL rest skeleton as an armature layout in Blender's Z-up axes (bone heads, tails, roll hints);
- SMPL local rotations + root translation -> pose-bone quaternions and pelvis location for a rig whose
  bones have arbitrary rest orientations (whatever Blender gives the bones: we read matrix_local back);
- resampling a motion by time to another frame rate (``resample``: model.mocap.resample.resample_rotations);
- a tracking file -> AMASS-style .npz, without Blender:

    python -m model.convert INPUT -o OUT.npz [--weights W] [--device cpu] [--steps N] [--seed S]
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .body import skeleton
from .errors import OptionError, one_line
from .geom.frames import Y_UP_TO_Z_UP  # SMPL's native Y-up axes -> the Z-up world
from .geom.rotations import matrix_to_quaternion
from .mocap.resample import resample_rotations as resample  # noqa: F401  (the add-on calls it model.resample)

Tensor = torch.Tensor

# The child a bone points at (its tail); joints missing here are leaves and get a tail of their own.
BONE_CHILD: dict[int, int] = {0: 3, 1: 4, 2: 5, 3: 6, 4: 7, 5: 8, 6: 9, 7: 10, 8: 11, 9: 12, 12: 15,
                              13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21}
_LEAF_LENGTH = {10: 0.08, 11: 0.08, 15: 0.2, 20: 0.08, 21: 0.08}


# Blender-style bone names (Rigify's metarig words; .L/.R suffixes so pose mirroring, X-axis mirror editing
# and "paste flipped" pair them), in SMPL joint order: bone j starts at SMPL joint j.
BLENDER_NAMES: tuple[str, ...] = (
    "pelvis", "thigh.L", "thigh.R", "spine", "shin.L", "shin.R", "spine.001", "foot.L", "foot.R", "spine.002",
    "toe.L", "toe.R", "neck", "shoulder.L", "shoulder.R", "head", "upper_arm.L", "upper_arm.R", "forearm.L",
    "forearm.R", "hand.L", "hand.R",
)
NAMINGS = ("blender", "smpl")
ROOT_NAME = "root"
_ROOT_LENGTH = 0.25  # m, the root bone lies on the floor pointing forward (-Y)
_TOE_FLOOR = 0.025   # m, the toe-base joint above the floor with the foot flat (cleanup.clean.FLOOR_CLEARANCE)


def bone_names(naming: str = "blender") -> tuple[str, ...]:
    """The 22 bone names of a naming ("blender": thigh.L ...; "smpl": left_hip ...), SMPL joint order."""
    if naming == "blender":
        return BLENDER_NAMES
    if naming == "smpl":
        return skeleton.JOINT_NAMES
    raise OptionError(f"bone naming must be one of {NAMINGS}, got {naming!r}")


@dataclass(frozen=True)
class RigLayout:
    """SMPL rest skeleton as armature bones, Blender Z-up metres (armature object at the origin).

    Bones 0..21 are the SMPL joints in SMPL order; with ``root`` a 23rd bone (index 22, "root") lies on the
    floor at the origin and parents the pelvis. ``lift`` raised the SMPL rest joints so that the feet stand
    on z = 0 (0: the SMPL rest pose as is, pelvis near the origin).
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    heads: np.ndarray       # (B, 3) rest joint positions, Z-up (B = 22, or 23 with the root)
    tails: np.ndarray       # (B, 3)
    roll_hints: np.ndarray  # (B, 3) direction each bone's local Z axis should face (edit_bone.align_roll)
    connected: tuple[bool, ...]  # parent's tail is this bone's head
    rest_joints: np.ndarray  # (22, 3) the SMPL-axes table the layout was made from (for the channels)
    lift: float = 0.0
    root: bool = False
    naming: str = "smpl"

    def bone_matrices(self) -> np.ndarray:
        """(B, 3, 3) rest orientation of each bone as Blender builds it (Y along the bone, Z towards the roll
        hint): what ``bone.matrix_local`` holds, computed without Blender."""
        y = self.tails - self.heads
        y = y / np.linalg.norm(y, axis=-1, keepdims=True)
        z = self.roll_hints - np.sum(self.roll_hints * y, axis=-1, keepdims=True) * y
        z = z / np.linalg.norm(z, axis=-1, keepdims=True)
        return np.stack([np.cross(y, z), y, z], axis=-1)


def rig_layout(rest: Tensor | np.ndarray | None = None, gender: str = "male", *, naming: str = "smpl",
               root: bool = False, lift: bool | float = False) -> RigLayout:
    """Bone heads at the SMPL rest joints turned to Z-up, tails at the child joint (leaves: along the limb).

    naming: "smpl" (left_hip ...) or "blender" (thigh.L ...); root: add the "root" bone; lift: True puts
    the rest feet on z = 0 (the toe-base joints at their flat-foot height), a number lifts by that much.
    The game-ready rig the add-on builds by default is ``naming="blender", root=True, lift=True``.
    """
    if rest is None:
        rest = skeleton.rest_joints(gender, dtype=torch.float64)
    rest_np = np.asarray(rest, dtype=np.float64).reshape(skeleton.NUM_JOINTS, 3)
    names = bone_names(naming)
    heads = rest_np @ Y_UP_TO_Z_UP.T
    if lift is True:
        male = skeleton.rest_joints("male", dtype=torch.float64).numpy()
        scale = float(np.linalg.norm(rest_np[15] - rest_np[0]) / np.linalg.norm(male[15] - male[0]))  # a performer's
        lift_z = _TOE_FLOOR * scale - float(min(heads[10, 2], heads[11, 2]))
    else:
        lift_z = float(lift or 0.0)
    heads = heads + [0.0, 0.0, lift_z]
    tails = np.empty_like(heads)
    for j in range(skeleton.NUM_JOINTS):
        if j in BONE_CHILD:
            tails[j] = heads[BONE_CHILD[j]]
        elif j == skeleton.HEAD:
            tails[j] = heads[j] + [0.0, 0.0, _LEAF_LENGTH[j]]
        elif skeleton.JOINT_NAMES[j].endswith("_foot"):
            tails[j] = heads[j] + [0.0, -_LEAF_LENGTH[j], 0.0]  # toes point forward (-Y)
        else:  # wrists continue the forearm
            d = heads[j] - heads[skeleton.PARENTS[j]]
            tails[j] = heads[j] + d / np.linalg.norm(d) * _LEAF_LENGTH[j]
    hints = np.empty_like(heads)
    for j in range(skeleton.NUM_JOINTS):
        d = tails[j] - heads[j]
        d = d / np.linalg.norm(d)
        # bone Z faces forward (-Y) unless the bone itself points mostly forward (feet): then up
        hints[j] = [0.0, 0.0, 1.0] if abs(d[1]) > 0.7 else [0.0, -1.0, 0.0]
    connected = tuple(
        skeleton.PARENTS[j] >= 0 and BONE_CHILD.get(skeleton.PARENTS[j]) == j for j in range(skeleton.NUM_JOINTS)
    )
    parents = tuple(skeleton.PARENTS)
    if root:
        names = names + (ROOT_NAME,)
        parents = (skeleton.NUM_JOINTS,) + parents[1:] + (-1,)
        heads = np.vstack([heads, [0.0, 0.0, 0.0]])
        tails = np.vstack([tails, [0.0, -_ROOT_LENGTH, 0.0]])
        hints = np.vstack([hints, [0.0, 0.0, 1.0]])
        connected = connected + (False,)
    return RigLayout(tuple(names), parents, heads, tails, hints, connected, rest_np, lift_z, bool(root), naming)




def rig_channels(local_rot: Tensor | np.ndarray, trans: Tensor | np.ndarray, bone_rest: np.ndarray,
                 rest: Tensor | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SMPL motion -> pose-bone quaternions (N, 22, 4) wxyz and pelvis pose location (N, 3).

    bone_rest: (22, 3, 3) rest orientation B_j of each bone in armature space (bone.matrix_local);
    rest: (22, 3) SMPL rest joints (native axes) the armature was built from, heads = C @ rest.
    With C the Y-up -> Z-up turn, joint j's armature-rest-space points move by A_j = G_j C^-1 (G_j the SMPL
    global rotation). Blender poses a bone as P_j = P_parent Rest_parent^-1 Rest_j Basis_j, so the posed
    bone frame A_j B_j needs the basis rotation
        Q_j = B_j^-1 C L_j C^-1 B_j     (j > 0, L_j the SMPL local rotation; the parent terms cancel)
        Q_0 = B_0^-1 L_0 C^-1 B_0       (root: its rotation already maps into the Z-up world)
    and only the root moves: head_0 = C r_0 + B_0 loc_0 = r_0 + trans (SMPL pelvis) gives loc_0.
    Quaternions are made sign-continuous over time so Blender's per-channel interpolation takes the short way.
    """
    lr = torch.as_tensor(np.asarray(local_rot), dtype=torch.float64)
    tr = torch.as_tensor(np.asarray(trans), dtype=torch.float64)
    b = torch.as_tensor(np.asarray(bone_rest, dtype=np.float64))
    r = torch.as_tensor(np.asarray(rest, dtype=np.float64))
    c = torch.as_tensor(Y_UP_TO_Z_UP)
    bt = b.transpose(-1, -2)
    q_mat = bt @ c @ lr @ c.T @ b                        # (N, 22, 3, 3) for j > 0
    q_mat[:, 0] = bt[0] @ lr[:, 0] @ c.T @ b[0]          # root
    quat = matrix_to_quaternion(q_mat)
    quat = make_quaternions_continuous(quat)
    loc = (bt[0] @ (r[0] + tr - c @ r[0]).unsqueeze(-1)).squeeze(-1)
    return quat.numpy(), loc.numpy()


@dataclass
class RigPose:
    """Per-frame channels of a RigLayout's armature: what gets keyed.

    quat: (N, 22, 4) wxyz pose-bone quaternions of the SMPL bones; pelvis_loc: (N, 3) the pelvis bone's
    location; root_loc / root_quat: (N, 3) / (N, 4) the root bone's (None without a root).
    """

    quat: np.ndarray
    pelvis_loc: np.ndarray
    root_loc: np.ndarray | None = None
    root_quat: np.ndarray | None = None

    def flat(self) -> np.ndarray:
        """(N, K) every channel side by side (for key reduction): quats, pelvis loc, root loc, root quat."""
        parts = [self.quat.reshape(len(self.quat), -1), self.pelvis_loc]
        if self.root_loc is not None:
            parts += [self.root_loc, self.root_quat]
        return np.concatenate(parts, axis=1)

    def with_flat(self, flat: np.ndarray) -> "RigPose":
        n = flat.shape[0]
        q = flat[:, :88].reshape(n, 22, 4)
        loc = flat[:, 88:91]
        if self.root_loc is None:
            return RigPose(q, loc)
        return RigPose(q, loc, flat[:, 91:94], flat[:, 94:98])


def _matrix_to_quat_np(m: np.ndarray) -> np.ndarray:
    return matrix_to_quaternion(torch.as_tensor(m, dtype=torch.float64)).numpy()


def root_track(local_rot: np.ndarray, trans: np.ndarray, rest: np.ndarray, fps: float = 60.0,
               yaw_smooth_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Ground projection of the pelvis (N, 3) (z = 0) and the body's yaw (N,) radians (0: facing -Y), unwrapped
    and smoothed (Gaussian, ``yaw_smooth_s`` seconds): what the root bone carries."""
    from .cleanup.smooth import gaussian_filter

    lr = np.asarray(local_rot, dtype=np.float64)
    tr = np.asarray(trans, dtype=np.float64)
    xy = np.asarray(rest, dtype=np.float64)[0] + tr
    xy[:, 2] = 0.0
    f = lr[:, 0, :, 2]  # the pelvis's forward (SMPL +Z) in the world
    yaw = np.unwrap(np.arctan2(f[:, 0], -f[:, 1]))
    return xy, gaussian_filter(yaw, yaw_smooth_s * fps)


def rig_pose(local_rot: Tensor | np.ndarray, trans: Tensor | np.ndarray, layout: RigLayout,
             bone_rest: np.ndarray | None = None, *, fps: float = 60.0, in_place: bool = False) -> RigPose:
    """SMPL motion -> the channels of ``layout``'s armature (see rig_channels for the bone math).

    bone_rest: (B, 3, 3) bones' rest orientations as Blender has them (default: layout.bone_matrices()).
    The pelvis bone gets P_0 = P_root Rest_root^-1 Rest_0 Basis_0 (Blender's pose rule) solved for its
    basis; the root carries the pelvis's ground position and the smoothed yaw (root_track). in_place: the
    root stays at the origin (it keeps the yaw), so the pelvis stays above it.
    """
    b = np.asarray(layout.bone_matrices() if bone_rest is None else bone_rest, dtype=np.float64)
    lr = np.asarray(local_rot, dtype=np.float64)
    tr = np.asarray(trans, dtype=np.float64)
    rest = layout.rest_joints
    quat, _ = rig_channels(lr, tr, b[:22], rest)
    c = Y_UP_TO_Z_UP
    n = len(lr)
    rot_m = lr[:, 0] @ c.T @ b[0]                    # the pelvis bone's world orientation
    p0 = rest[0] + tr                                 # the pelvis joint in the world
    h0 = layout.heads[0]
    if not layout.root:
        loc = (b[0].T @ (p0 - h0)[..., None])[..., 0]
        return RigPose(quat, loc)
    br = b[skeleton.NUM_JOINTS]
    xy, yaw = root_track(lr, tr, rest, fps)
    cz, sz = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((n, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = cz, -sz, sz, cz, 1.0
    # the root's pose matrix is P_root = [rz br | xy] (its own axes turned by the yaw), Rest_root = [br | 0],
    # so Basis_0 = Rest_0^-1 Rest_root P_root^-1 M_0 = [b0^T rz^T R_M | b0^T (rz^T (p0 - xy) - h0)]
    rzt = np.swapaxes(rz, -1, -2)
    r_basis = b[0].T @ rzt @ rot_m
    loc = (b[0].T @ ((rzt @ (p0 - xy)[..., None])[..., 0] - h0)[..., None])[..., 0]
    quat = quat.copy()
    quat[:, 0] = _matrix_to_quat_np(r_basis)
    root_q = _matrix_to_quat_np(br.T @ rz @ br)
    root_l = (br.T @ (np.zeros_like(xy) if in_place else xy)[..., None])[..., 0]
    quat[:, 0] = make_quaternions_continuous(torch.as_tensor(quat[:, 0])).numpy()
    root_q = make_quaternions_continuous(torch.as_tensor(root_q)).numpy()
    return RigPose(quat, loc, root_l, root_q)


def _quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    from .geom.rotations_np import quat_to_matrix

    q = np.asarray(q, dtype=np.float64)
    return quat_to_matrix(q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12))


def rig_heads(pose: RigPose, layout: RigLayout, bone_rest: np.ndarray | None = None) -> np.ndarray:
    """(N, B, 3) armature-space bone heads of a posed rig, by Blender's pose rule (quaternions normalised
    as Blender does): the rig's own forward kinematics, independent of the SMPL math."""
    b = np.asarray(layout.bone_matrices() if bone_rest is None else bone_rest, dtype=np.float64)
    n = len(pose.quat)
    nb = len(layout.names)
    rest4 = np.tile(np.eye(4), (nb, 1, 1))
    rest4[:, :3, :3] = b
    rest4[:, :3, 3] = layout.heads
    pose4 = np.empty((n, nb, 4, 4))
    order = ([skeleton.NUM_JOINTS] if layout.root else []) + list(range(skeleton.NUM_JOINTS))
    for j in order:
        basis = np.tile(np.eye(4), (n, 1, 1))
        if j == skeleton.NUM_JOINTS:
            basis[:, :3, :3] = _quat_to_matrix_np(pose.root_quat)
            basis[:, :3, 3] = pose.root_loc
        else:
            basis[:, :3, :3] = _quat_to_matrix_np(pose.quat[:, j])
            if j == 0:
                basis[:, :3, 3] = pose.pelvis_loc
        p = layout.parents[j]
        if p < 0:
            pose4[:, j] = rest4[j] @ basis
        else:
            pose4[:, j] = pose4[:, p] @ (np.linalg.inv(rest4[p]) @ rest4[j]) @ basis
    return pose4[..., :3, 3]


def rig_groups(pose: RigPose) -> list[tuple[str, int, slice]]:
    """(kind, bone index, columns of pose.flat()) of each keyed group: 22 quaternions, the pelvis location,
    the root's location and quaternion."""
    out = [("quat", j, slice(4 * j, 4 * j + 4)) for j in range(skeleton.NUM_JOINTS)]
    out.append(("loc", 0, slice(88, 91)))
    if pose.root_loc is not None:
        out += [("loc", skeleton.NUM_JOINTS, slice(91, 94)), ("quat", skeleton.NUM_JOINTS, slice(94, 98))]
    return out


def reduce_rig_keys(pose: RigPose, layout: RigLayout, bone_rest: np.ndarray | None = None,
                    tol: float = 0.005, max_rounds: int = 2000) -> tuple[list[np.ndarray], np.ndarray]:
    """Per keyed group (see rig_groups), the frames to key so that every bone head stays within ``tol``
    metres of the per-frame animation, the curves between keys being Bezier with handles along the dense
    curves' slopes (cleanup.keys.hermite: exactly what Blender evaluates). Returns (key frames per
    group, the (N, K) slopes of ``pose.flat()``).

    Each bone keeps its own keys: round after round the frames still off by more than ``tol`` are
    charged to the group that moves the worst joint most there (a rotation's angle error times the lever
    from its bone's head, a location's error), and each charged group gets its worst such frame in every
    span of its keys.
    """
    from .cleanup import keys as K

    if tol <= 0:
        raise OptionError(f"key reduction tolerance must be positive, got {tol:g}")
    dense = pose.flat()
    n = len(dense)
    groups = rig_groups(pose)
    slope = K.slopes(dense)
    keep = [np.zeros(n, dtype=bool) for _ in groups]
    for k in keep:
        k[[0, n - 1]] = True
    if n <= 2:
        return [np.nonzero(k)[0] for k in keep], slope
    heads = rig_heads(pose, layout, bone_rest)
    nb = len(layout.names)
    # ancestors (bones whose pose moves this bone's head), for the charge
    movers = []
    for j in range(nb):
        up, p = [], layout.parents[j]
        while p >= 0:
            up.append(p)
            p = layout.parents[p]
        movers.append(up)
    approx = dense.copy()
    for _ in range(max_rounds):
        for g, (_, _, cols) in enumerate(groups):
            kk = np.nonzero(keep[g])[0]
            approx[:, cols] = K.hermite(kk, dense[kk][:, cols], slope[kk][:, cols], n)
        err = np.linalg.norm(rig_heads(pose.with_flat(approx), layout, bone_rest) - heads, axis=-1)  # (N, B)
        worst_j = err.argmax(axis=1)
        worst = err[np.arange(n), worst_j]
        bad = np.nonzero(worst > tol)[0]
        if not len(bad):
            break
        charge = np.zeros((len(bad), len(groups)))
        for g, (kind, bone, cols) in enumerate(groups):
            d = approx[bad][:, cols] - dense[bad][:, cols]
            if kind == "loc":
                size = np.linalg.norm(d, axis=-1)
                affects = np.array([bone in movers[j] or bone == j or (bone == 0 and j != nb - 1 and layout.root)
                                    or not layout.root for j in worst_j[bad]])
                charge[:, g] = np.where(affects, size, 0.0)
            else:
                qa = approx[bad][:, cols]
                qa = qa / np.maximum(np.linalg.norm(qa, axis=-1, keepdims=True), 1e-12)
                qd = dense[bad][:, cols] / np.maximum(np.linalg.norm(dense[bad][:, cols], axis=-1, keepdims=True), 1e-12)
                ang = 2 * np.arccos(np.clip(np.abs(np.sum(qa * qd, axis=-1)), 0.0, 1.0))
                lever = np.linalg.norm(heads[bad, worst_j[bad]] - heads[bad, bone], axis=-1)
                affects = np.array([bone in movers[j] for j in worst_j[bad]])
                charge[:, g] = np.where(affects, ang * lever, 0.0)
        who = charge.argmax(axis=1)
        for g in np.unique(who):
            frames = bad[who == g]
            kk = np.nonzero(keep[g])[0]
            seg = np.searchsorted(kk, frames, side="right") - 1
            e = worst[frames]
            order = np.lexsort((-e, seg))
            first = np.ones(len(order), dtype=bool)
            first[1:] = seg[order][1:] != seg[order][:-1]
            keep[g][frames[order[first]]] = True
    return [np.nonzero(k)[0] for k in keep], slope


def key_fraction(pose: RigPose, keys: list[np.ndarray]) -> float:
    """Keys kept over keys per frame, counted per F-curve channel."""
    groups = rig_groups(pose)
    total = sum((g[2].stop - g[2].start) * len(pose.quat) for g in groups)
    return sum((g[2].stop - g[2].start) * len(k) for g, k in zip(groups, keys)) / total


def make_quaternions_continuous(q: Tensor) -> Tensor:
    """Flip signs along time (dim 0) so consecutive quaternions have a non-negative dot product."""
    if q.shape[0] < 2:
        return q
    dots = (q[1:] * q[:-1]).sum(-1)
    flips = torch.cumprod(torch.where(dots < 0, -1.0, 1.0).to(q.dtype), dim=0)
    out = q.clone()
    out[1:] = q[1:] * flips.unsqueeze(-1)
    return out


def motion_to_bvh(local_rot: Tensor | np.ndarray, trans: Tensor | np.ndarray, fps: float,
                  rest: Tensor | np.ndarray | None = None, units: str = "m"):
    """SMPL motion (AMASS Z-up world) -> model.bvh.BVH in the usual BVH axes (Y-up), metres or cm.

    Joints are the SMPL bones with their names; offsets are the SMPL rest offsets (native axes are
    already Y-up). Only the world turns: G'_j = C^-1 G_j and p'_j = C^-1 p_j, so the root's local
    rotation becomes C^-1 L_0, its position C^-1 (rest[0] + trans), and every other joint keeps L_j.
    """
    from .mocap import bvh

    scale = {"m": 1.0, "cm": 100.0}[units]
    lr = np.asarray(local_rot, dtype=np.float64).copy()
    tr = np.asarray(trans, dtype=np.float64)
    r = np.asarray(skeleton.rest_joints(dtype=torch.float64) if rest is None else rest, dtype=np.float64)
    n, nj = lr.shape[0], skeleton.NUM_JOINTS
    c_inv = Y_UP_TO_Z_UP.T
    lr[:, 0] = c_inv @ lr[:, 0]
    offsets = np.asarray(skeleton.rest_offsets(torch.as_tensor(r)), dtype=np.float64) * scale
    local_trans = np.broadcast_to(offsets, (n, nj, 3)).copy()
    local_trans[:, 0] = (r[0] + tr) @ c_inv.T * scale
    end_sites = {}
    for leaf in (k for k in range(nj) if k not in BONE_CHILD):
        if leaf == skeleton.HEAD:
            end_sites[leaf] = np.array([0.0, 0.2, 0.0]) * scale
        elif skeleton.JOINT_NAMES[leaf].endswith("_foot"):
            end_sites[leaf] = np.array([0.0, 0.0, 0.08]) * scale
        else:
            d = r[leaf] - r[skeleton.PARENTS[leaf]]
            end_sites[leaf] = d / np.linalg.norm(d) * 0.08 * scale
    return bvh.BVH(names=list(skeleton.JOINT_NAMES), parents=list(skeleton.PARENTS), offsets=offsets,
                   channels=bvh.default_channels(list(skeleton.PARENTS)), local_rot=lr, local_trans=local_trans,
                   frame_time=1.0 / fps, end_sites=end_sites, source="mmd")


# --------------------------------------------------------------------------------------------------
# CLI: tracking file -> AMASS-style npz (no Blender)

def convert_file(path: str | Path, out: str | Path, *, weights: str | None = None, device: str = "auto",
                 steps: int | None = None, seed: int = 0, overlap: int | None = None,
                 show_progress: bool = True) -> Path:
    """Load a tracking file, reconstruct the body with MMD and write an AMASS-style .npz."""
    if Path(out).exists() and Path(out).resolve() == Path(path).resolve():
        raise OptionError(f"{out}: the output would replace the input; choose another -o")
    from .nn import inference
    from .tracking import recording as tracking
    from .body.motion import Motion

    from .tracking.detect import detection_summary

    trk = tracking.load_tracking(path, offsets="auto")
    print(f"detected: {detection_summary(trk.info, Path(path).name)}", file=sys.stderr)
    for w in getattr(trk, "warnings", ()) or ():
        print(f"warning: {Path(path).name}: {w}", file=sys.stderr)
    rec = inference.Reconstructor(weights, device=device)
    bar = _progress_bar(show_progress, Path(path).name)
    try:
        result = rec.run(trk.to_sparse(), steps=steps, seed=seed, overlap=overlap,
                         progress=bar.update if bar else None)
    finally:
        if bar:
            bar.close()
    motion = Motion(result.local_rot.detach().cpu(), result.trans.detach().cpu(), float(result.fps),
                    source=str(path))
    from .mocap import amass

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    amass.write_amass(out, motion)
    return out


class _Bar:
    """tqdm driven by (done, total) callbacks; total is only known once inference starts."""

    def __init__(self, desc: str) -> None:
        from tqdm import tqdm
        self._tqdm = tqdm
        self._bar = None
        self._desc = desc

    def update(self, done: int, total: int) -> None:
        if self._bar is None:
            self._bar = self._tqdm(total=total, desc=self._desc, unit="step", leave=False)
        self._bar.n = done
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _progress_bar(enabled: bool, desc: str) -> _Bar | None:
    if not enabled:
        return None
    try:
        return _Bar(desc)
    except ImportError:
        return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m model.convert``; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m model.convert",
                                description="VR tracking file (CSV/TSV/JSONL/BVH) -> AMASS-style SMPL-H .npz")
    p.add_argument("input", help="tracking file")
    p.add_argument("-o", "--output", required=True, help="output .npz")
    p.add_argument("--weights", default=None, help="weights .safetensors (default: the bundled ones)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, ...")
    p.add_argument("--steps", type=int, default=None, help="diffusion steps (default: the model's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overlap", type=int, default=None, help="window overlap in frames (default: the model's)")
    a = p.parse_args(argv)
    try:
        out = convert_file(a.input, a.output, weights=a.weights, device=a.device, steps=a.steps, seed=a.seed,
                           overlap=a.overlap)
    except (OSError, ValueError, RuntimeError, ImportError) as ex:
        msg = one_line(ex)
        name = Path(a.input).name
        print(f"error: {msg if name in msg else f'{name}: {msg}'}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
