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
from .errors import one_line
from .geom.frames import Y_UP_TO_Z_UP  # SMPL's native Y-up axes -> the Z-up world
from .geom.rotations import matrix_to_quaternion
from .mocap.resample import resample_rotations as resample  # noqa: F401  (the add-on calls it model.resample)

Tensor = torch.Tensor

# The child a bone points at (its tail); joints missing here are leaves and get a tail of their own.
BONE_CHILD: dict[int, int] = {0: 3, 1: 4, 2: 5, 3: 6, 4: 7, 5: 8, 6: 9, 7: 10, 8: 11, 9: 12, 12: 15,
                              13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21}
_LEAF_LENGTH = {10: 0.08, 11: 0.08, 15: 0.2, 20: 0.08, 21: 0.08}


@dataclass(frozen=True)
class RigLayout:
    """SMPL rest skeleton as armature bones, Blender Z-up metres (armature object at the origin)."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    heads: np.ndarray       # (22, 3) rest joint positions, Z-up
    tails: np.ndarray       # (22, 3)
    roll_hints: np.ndarray  # (22, 3) direction each bone's local Z axis should face (edit_bone.align_roll)
    connected: tuple[bool, ...]  # parent's tail is this bone's head
    rest_joints: np.ndarray  # (22, 3) the SMPL-axes table the layout was made from (for the channels)


def rig_layout(rest: Tensor | np.ndarray | None = None, gender: str = "male") -> RigLayout:
    """Bone heads at the SMPL rest joints turned to Z-up, tails at the child joint (leaves: along the limb)."""
    if rest is None:
        rest = skeleton.rest_joints(gender, dtype=torch.float64)
    rest_np = np.asarray(rest, dtype=np.float64).reshape(skeleton.NUM_JOINTS, 3)
    heads = rest_np @ Y_UP_TO_Z_UP.T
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
    return RigLayout(skeleton.JOINT_NAMES, skeleton.PARENTS, heads, tails, hints, connected, rest_np)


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
    from .nn import inference
    from .tracking import recording as tracking
    from .body.motion import Motion

    trk = tracking.load_tracking(path)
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
