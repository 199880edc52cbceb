"""The SMPL 22-joint body: names, parents, rest joints and batched forward kinematics.

Rest joints come in SMPL's native axes (Y-up, subject faces +Z, +X = subject's left), metres.
Motions live in the AMASS world frame (Z-up): the root orientation carries the Y-up -> Z-up turn,
exactly as in AMASS files, so forward kinematics needs no extra axis change.
"""
from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import torch
from ..errors import InputError, OptionError
from ..paths import DATA_DIR, PACKAGE_DIR

Tensor = torch.Tensor

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)
PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
NUM_JOINTS = 22
HEAD, LEFT_WRIST, RIGHT_WRIST = 15, 20, 21
SPARSE_JOINTS = (HEAD, LEFT_WRIST, RIGHT_WRIST)
GENDERS = ("male", "neutral", "female")

_FILE_NAME = "smpl_rest_joints.json"


def rest_joints_file() -> Path:
    """Where the rest-joint table is read from.

    Order: $MMD_SMPL_REST_JOINTS, the copy inside the package (model/data/, placed there by
    build.py so the Blender extension is self-contained), then ../shared/data/ beside the repo.
    """
    env = os.environ.get("MMD_SMPL_REST_JOINTS")
    candidates = [Path(env)] if env else []
    candidates += [DATA_DIR / _FILE_NAME, PACKAGE_DIR.parent.parent / "shared" / "data" / _FILE_NAME]
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"{_FILE_NAME} not found (looked in: {', '.join(str(c) for c in candidates)}); "
        "run `python build.py setup` or set MMD_SMPL_REST_JOINTS"
    )


@lru_cache(maxsize=None)
def _rest_table(gender: str) -> tuple[tuple[float, float, float], ...]:
    if gender not in GENDERS:
        raise OptionError(f"gender must be one of {GENDERS}, got {gender!r}")
    path = rest_joints_file()
    data = json.loads(path.read_text())
    if tuple(data["joint_names"]) != JOINT_NAMES or tuple(data["parents"]) != PARENTS:
        raise InputError(f"{path}: joint names/parents differ from the SMPL 22-joint body")
    joints = data[gender]["joints"]
    if len(joints) != NUM_JOINTS:
        raise InputError(f"{path}: {gender} has {len(joints)} joints, expected {NUM_JOINTS}")
    return tuple(tuple(float(v) for v in j) for j in joints)


def rest_joints(gender: str = "male", dtype: torch.dtype = torch.float32) -> Tensor:
    """(22, 3) rest-pose joint positions in metres, SMPL native axes."""
    return torch.tensor(_rest_table(gender), dtype=dtype)


def rest_offsets(rest: Tensor) -> Tensor:
    """(22, 3) offset of each joint from its parent (root keeps its absolute position)."""
    parents = torch.tensor([0] + list(PARENTS[1:]))
    off = rest - rest[parents]
    off[0] = rest[0]
    return off


def forward_kinematics(local_rot: Tensor, root_trans: Tensor | None = None,
                       rest: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Local rotations (..., 22, 3, 3) + root translation (..., 3) -> global positions and rotations.

    SMPL semantics: the pelvis sits at rest[0] + trans (the root rotation turns the body about the
    rest pelvis), each child at parent_pos + parent_global_rot @ (rest[j] - rest[parent]).
    Returns (positions (..., 22, 3), global rotations (..., 22, 3, 3)).
    """
    if rest is None:
        rest = rest_joints(dtype=local_rot.dtype)
    rest = rest.to(local_rot)
    off = rest_offsets(rest)
    batch = local_rot.shape[:-3]
    local = local_rot.unbind(-3)  # one view per joint; its backward is one stack, not 22 zero-filled copies
    g_rot = [local[0]]
    root = rest[0].expand(batch + (3,))
    if root_trans is not None:
        root = root + root_trans
    g_pos = [root]
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        g_rot.append(g_rot[p] @ local[j])
        g_pos.append(g_pos[p] + (g_rot[p] @ off[j].unsqueeze(-1)).squeeze(-1))
    return torch.stack(g_pos, dim=-2), torch.stack(g_rot, dim=-3)


def global_to_local(global_rot: Tensor) -> Tensor:
    """Inverse of the rotation part of FK: (..., 22, 3, 3) global -> local."""
    glob = global_rot.unbind(-3)
    local = [glob[0]]
    for j in range(1, NUM_JOINTS):
        local.append(glob[PARENTS[j]].transpose(-1, -2) @ glob[j])
    return torch.stack(local, dim=-3)
