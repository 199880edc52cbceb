"""Two trivial baselines that run through the same evaluation as the model.

Both take the protocol's sparse input (N, 54) and return a `Motion` (joint positions included), as
``model.nn.inference.Reconstructor`` does; the root translation is always the protocol's
``features.root_from_head`` (tracked head minus the pose's head offset), as for the model.

- ``mean_pose``: one fixed body pose, the chordal mean of every training frame's local rotations
  (joints 1..21). The root orientation is the mean *heading-free* root orientation, turned to the
  current heading of the tracked head (yaw about world Z), so the body stands upright and faces
  where the head faces.
- ``nearest``: nearest neighbour over 96-frame windows of the training split. Each window's sparse
  features (head/wrist 6D rotations and positions, every ``feature_step``-th frame) are expressed in
  the frame of the window's middle head: horizontal position subtracted, heading removed. A test
  sequence is cut into consecutive 96-frame windows (the last one aligned to the end, AGRoL's
  non-overlapping scheme); each copies the local rotations of its nearest training window, with
  the root orientation turned by the heading difference.

Fitted baselines save to / load from ``.npz`` (plain arrays, no pickle).
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError, OptionError
from ..body import features
from ..body import skeleton
from ..body.motion import Motion
from ..body.canonical import head_heading, heading, turn_windows, window_frame
from ..geom.rotations import matrix_to_quaternion, quaternion_to_matrix, yaw_matrix
from ..geom.rotations_np import project_to_rotation

Tensor = torch.Tensor

NAMES = ("mean_pose", "nearest")
FORWARD = (0.0, 0.0, 1.0)  # a SMPL body (and its head joint) faces +Z in its own frame


def _male_rest() -> Tensor:
    return skeleton.rest_joints("male")


def _finish(local_rot: Tensor, sparse: Tensor, fps: float, rest: Tensor) -> Motion:
    local_rot = local_rot.to(sparse.dtype)
    rest = rest.to(sparse.dtype)
    trans = features.root_from_head(local_rot, features.head_position(sparse), rest)
    joints, _ = skeleton.forward_kinematics(local_rot, trans, rest)
    return Motion(local_rot, trans, fps, source="baseline", joints=joints)


def _check_sparse(sparse: Tensor) -> Tensor:
    sparse = torch.as_tensor(sparse)
    if sparse.dim() != 2 or sparse.shape[1] != features.SPARSE_DIM or sparse.shape[0] == 0:
        raise ValueError(f"sparse input must be (N>0, {features.SPARSE_DIM}), got {tuple(sparse.shape)}")
    return sparse.float() if not sparse.is_floating_point() else sparse


class MeanPoseBaseline:
    """The mean training pose, facing the head's heading, root from the head."""

    name = "mean_pose"

    def __init__(self, local_rot: Tensor, fps: float = 60.0, rest: Tensor | None = None) -> None:
        if local_rot.shape != (skeleton.NUM_JOINTS, 3, 3):
            raise ValueError(f"mean pose must be (22, 3, 3), got {tuple(local_rot.shape)}")
        self.local_rot = local_rot.float()  # joint 0: heading-free root orientation
        self.fps = float(fps)
        self.rest = _male_rest() if rest is None else rest

    @classmethod
    def fit(cls, motions: Iterable[Motion], fps: float = 60.0, rest: Tensor | None = None) -> "MeanPoseBaseline":
        """Chordal mean of all frames' local rotations; root orientations with the head's heading removed."""
        rest = _male_rest() if rest is None else rest
        total = torch.zeros(skeleton.NUM_JOINTS, 3, 3, dtype=torch.float64)
        count = 0
        for m in motions:
            rot = m.local_rot.double()
            _, g_rot = skeleton.forward_kinematics(rot, None, rest.double())
            h = heading(g_rot[:, skeleton.HEAD])
            root = yaw_matrix(-h) @ rot[:, 0]
            total[0] += root.sum(0)
            total[1:] += rot[:, 1:].sum(0)
            count += rot.shape[0]
        if count == 0:
            raise InputError("mean_pose: no training frames")
        mean, _ = project_to_rotation((total / count).numpy())  # the chordal mean
        return cls(torch.from_numpy(mean).float(), fps=fps, rest=rest)

    def run(self, sparse: Tensor, **_: object) -> Motion:
        """Sparse (N, 54) -> Motion; extra keyword arguments (steps, seed, ...) are ignored."""
        sparse = _check_sparse(sparse)
        n = sparse.shape[0]
        local = self.local_rot.to(sparse.dtype).expand(n, -1, -1, -1).clone()
        local[:, 0] = yaw_matrix(head_heading(sparse)) @ local[:, 0]
        return _finish(local, sparse, self.fps, self.rest)

    def save(self, path: str | Path) -> None:
        np.savez(path, kind=np.array(self.name), local_rot=self.local_rot.numpy(), fps=np.array(self.fps))

    @classmethod
    def load(cls, path: str | Path) -> "MeanPoseBaseline":
        with np.load(path, allow_pickle=False) as z:
            if str(z["kind"]) != cls.name:
                raise InputError(f"{path}: not a {cls.name} baseline")
            return cls(torch.from_numpy(z["local_rot"]), fps=float(z["fps"]))


def window_features(sparse: Tensor, starts: Tensor, window: int, step: int) -> tuple[Tensor, Tensor]:
    """Features of sparse[s : s + window : step] for each start s in the frame of the window's middle head
    (body.canonical.window_frame: heading removed, head over the origin), as a canonical model sees them.

    Returns (features (W, D) float32, the middle head's heading (W,)). Per sampled frame and device: the
    turned global rotation (6D) and position.
    """
    idx = starts[:, None] + torch.arange(0, window, step)[None, :]  # (W, T)
    mid = sparse[starts + window // 2]                               # (W, 54)
    yaw, shift = window_frame(mid[:, None])                          # the middle frame as a 1-frame window
    turned, _ = turn_windows(sparse[idx], None, yaw, shift)          # (W, T, 54)
    w, t = idx.shape
    feat = torch.cat([turned[..., 0:18].reshape(w, t, 3, 6), turned[..., 36:45].reshape(w, t, 3, 3)], dim=-1)
    return feat.reshape(w, -1).float(), head_heading(mid)


def agrol_windows(n: int, window: int) -> list[tuple[int, int]]:
    """AGRoL's non-overlapping windows for n >= window: (start, first new frame inside the window)."""
    out, count = [], 0
    while count < n:
        if count + window > n:
            start = n - window
            out.append((start, count - start))
        else:
            out.append((count, 0))
        count += window
    return out


class NearestWindowBaseline:
    """Copy the pose of the nearest training window (sparse-feature L2), root from the head."""

    name = "nearest"

    def __init__(self, feats: Tensor, headings: Tensor, quats: Tensor, starts: Tensor, window: int = 96,
                 step: int = 4, fps: float = 60.0, rest: Tensor | None = None) -> None:
        self.feats = feats.float()  # (W, D)
        self.headings = headings.float()  # (W,)
        self.quats = quats.float()  # (F, 22, 4) all training frames, concatenated
        self.starts = starts.long()  # (W,) window start in quats
        self.window, self.step, self.fps = int(window), int(step), float(fps)
        self.rest = _male_rest() if rest is None else rest
        self._sq = (self.feats ** 2).sum(-1)

    @classmethod
    def fit(cls, motions: Iterable[Motion], window: int = 96, stride: int = 16, step: int = 4,
            fps: float = 60.0, rest: Tensor | None = None) -> "NearestWindowBaseline":
        """Index every ``stride``-th window of each training motion (motions shorter than a window are skipped)."""
        rest = _male_rest() if rest is None else rest
        feats, heads, quats, starts = [], [], [], []
        offset = 0
        for m in motions:
            n = m.num_frames
            if n < window:
                continue
            rot = m.local_rot.float()
            sparse = features.sparse_from_motion(rot, m.trans.float(), rest.float())
            s = torch.arange(0, n - window + 1, stride)
            f, h = window_features(sparse, s, window, step)
            feats.append(f)
            heads.append(h)
            starts.append(s + offset)
            quats.append(matrix_to_quaternion(rot))
            offset += n
        if not feats:
            raise InputError(f"nearest: no training motion has {window} frames")
        return cls(torch.cat(feats), torch.cat(heads), torch.cat(quats), torch.cat(starts), window, step, fps, rest)

    def nearest(self, query: Tensor) -> Tensor:
        """(Q, D) -> (Q,) index of the nearest database window."""
        out = []
        for q in query.float().split(1024):
            d = self._sq[None, :] - 2 * q @ self.feats.T
            out.append(d.argmin(dim=1))
        return torch.cat(out)

    def run(self, sparse: Tensor, **_: object) -> Motion:
        """Sparse (N, 54) -> Motion; extra keyword arguments (steps, seed, ...) are ignored."""
        sparse = _check_sparse(sparse)
        n, w = sparse.shape[0], self.window
        pad = max(0, w - n)
        src = torch.cat([sparse[:1].expand(pad, -1), sparse]) if pad else sparse  # AGRoL pads at the start
        wins = agrol_windows(src.shape[0], w)
        s = torch.tensor([a for a, _ in wins])
        f, h = window_features(src, s, w, self.step)
        best = self.nearest(f)
        pieces = []
        for (start, keep), b, hq in zip(wins, best.tolist(), h):
            t0 = int(self.starts[b])
            rot = quaternion_to_matrix(self.quats[t0:t0 + w])  # (w, 22, 3, 3)
            turn = yaw_matrix(hq - self.headings[b])
            rot[:, 0] = turn @ rot[:, 0]
            pieces.append(rot[keep:])
        local = torch.cat(pieces)[pad:]
        return _finish(local, sparse, self.fps, self.rest)

    def save(self, path: str | Path) -> None:
        np.savez(path, kind=np.array(self.name), feats=self.feats.numpy(), headings=self.headings.numpy(),
                 quats=self.quats.numpy(), starts=self.starts.numpy(),
                 params=np.array([self.window, self.step]), fps=np.array(self.fps))

    @classmethod
    def load(cls, path: str | Path) -> "NearestWindowBaseline":
        with np.load(path, allow_pickle=False) as z:
            if str(z["kind"]) != cls.name:
                raise InputError(f"{path}: not a {cls.name} baseline")
            window, step = (int(v) for v in z["params"])
            return cls(torch.from_numpy(z["feats"]), torch.from_numpy(z["headings"]), torch.from_numpy(z["quats"]),
                       torch.from_numpy(z["starts"]), window, step, float(z["fps"]))


BASELINES = {"mean_pose": MeanPoseBaseline, "nearest": NearestWindowBaseline}


def fit_baseline(name: str, motions: Iterable[Motion], **kwargs: object):
    """Fit the baseline called ``name`` (one of :data:`NAMES`) on training motions."""
    if name not in BASELINES:
        raise OptionError(f"unknown baseline {name!r}; choose from {NAMES}")
    return BASELINES[name].fit(motions, **kwargs)


def load_baseline(path: str | Path):
    """Load a saved baseline of either kind from ``.npz``."""
    with np.load(path, allow_pickle=False) as z:
        kind = str(z["kind"])
    if kind not in BASELINES:
        raise InputError(f"{path}: unknown baseline kind {kind!r}")
    return BASELINES[kind].load(path)


__all__ = ["MeanPoseBaseline", "NearestWindowBaseline", "fit_baseline", "load_baseline",
           "NAMES", "heading", "head_heading", "window_features", "agrol_windows"]
