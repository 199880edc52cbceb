"""The paper's Table-1 metrics, with the AGRoL/MMD evaluation definitions.

Reference: facebookresearch/AGRoL ``utils/metrics.py`` + ``test.py`` (identical in HitBadTrap/MMD).
Everything is computed per sequence (a mean over that sequence's frames and joints) and the
sequences are then averaged with equal weight, whatever their length, as ``test.py`` does
(``log[metric] / len(dataset)``).

Definitions (P = predicted joint positions, G = ground truth, both (N, 22, 3) metres from SMPL forward
kinematics with the male zero-shape rest joints, fps = 60 in the protocol):

- ``mpjre`` (degrees): local rotations of joints 1..21 (SMPL ``pose_body``; the root orientation is
  excluded) as axis-angle vectors; d = aa_gt - aa_pred component-wise, each component wrapped once
  into [-pi, pi] (``d > pi -> d - 2pi``, ``d < -pi -> d + 2pi``), then mean |d| over N x 21 x 3
  components, times 180/pi. This is NOT a geodesic angle: a 10 degree turn of one joint about a
  coordinate axis gives 10/63 degrees. (AGRoL takes the ground-truth axis-angle straight from the
  AMASS file and the prediction from un-orthonormalised 6D; here both come from rotation matrices via
  ``rotations.matrix_to_axis_angle``, angle in [0, pi] - identical for proper rotations whose stored
  angle is at most pi.) :func:`geodesic_rotation_error` gives the geodesic angle for display.
- ``mpjpe`` (cm): mean over N x 22 of |P - G|.
- ``hand_pe`` / ``upper_pe`` / ``lower_pe`` / ``root_pe`` (cm): the same mean over the joints
  :data:`HAND_JOINTS`, :data:`UPPER_JOINTS`, :data:`LOWER_JOINTS`, :data:`ROOT_JOINTS`.
- ``mpjve`` (cm/s): V = (X[1:] - X[:-1]) * fps for both; mean over (N-1) x 22 of |V_P - V_G|.
- ``jitter`` (10^2 m/s^3): jerk of the prediction, J = (P[3:] - 3P[2:-1] + 3P[1:-2] - P[:-3]) * fps^3;
  mean over (N-3) x 22 of |J|. AGRoL's code prints m/s^3 (coefficient 1.0); the papers' tables list
  it in units of 10^2 m/s^3, so the value here is AGRoL's number / 100.
- ``upper_jitter`` / ``lower_jitter``: the same mean restricted to the upper / lower joint sets
  (an MMD table column; AGRoL's code has only the all-joint version).
- ``gt_jitter``: the all-joint jitter of the ground truth itself (reference for smoothness).

A metric that has no frames to average (MPJVE with N < 2, jitter with N < 4) is NaN for that
sequence and sequences with a NaN are left out of that metric's average (MMD's ``test.py`` skips
NaNs too, though it still divides by the total count; we divide by the count averaged).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from ..body import skeleton
from ..geom.rotations import matrix_to_axis_angle, relative_angle

Tensor = torch.Tensor

HAND_JOINTS: tuple[int, ...] = (20, 21)
UPPER_JOINTS: tuple[int, ...] = (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
LOWER_JOINTS: tuple[int, ...] = (0, 1, 2, 4, 5, 7, 8, 10, 11)
ROOT_JOINTS: tuple[int, ...] = (0,)

M_TO_CM = 100.0
RAD_TO_DEG = 180.0 / math.pi
JITTER_UNIT = 100.0  # jitter is reported in 10^2 m/s^3

#: Averaged metrics, in table order.
METRIC_KEYS: tuple[str, ...] = (
    "mpjre", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe",
    "jitter", "upper_jitter", "lower_jitter", "gt_jitter",
)
#: Every key of a result dict (metrics + counts), the JSON schema of ``model.evaluate``.
RESULT_KEYS: tuple[str, ...] = METRIC_KEYS + ("n_sequences", "n_frames")

TABLE_HEADERS: dict[str, str] = {
    "mpjre": "MPJRE [deg]",
    "mpjpe": "MPJPE [cm]",
    "mpjve": "MPJVE [cm/s]",
    "hand_pe": "Hand PE [cm]",
    "upper_pe": "Upper PE [cm]",
    "lower_pe": "Lower PE [cm]",
    "root_pe": "Root PE [cm]",
    "jitter": "Jitter [1e2 m/s^3]",
    "upper_jitter": "Upper Jitter [1e2 m/s^3]",
    "lower_jitter": "Lower Jitter [1e2 m/s^3]",
    "gt_jitter": "GT Jitter [1e2 m/s^3]",
}


def _check_positions(pred: Tensor, gt: Tensor) -> None:
    if pred.shape != gt.shape or pred.dim() != 3 or pred.shape[-1] != 3:
        raise ValueError(f"positions must both be (N, J, 3), got {tuple(pred.shape)} and {tuple(gt.shape)}")


def _mean(x: Tensor) -> float:
    """Mean as a float; NaN (not a warning) for an empty tensor."""
    return float(x.mean()) if x.numel() else float("nan")


def joint_distances(pred_pos: Tensor, gt_pos: Tensor) -> Tensor:
    """(N, J, 3) x2 -> (N, J) Euclidean distance in the input unit."""
    _check_positions(pred_pos, gt_pos)
    return (pred_pos - gt_pos).norm(dim=-1)


def per_joint_position_error(pred_pos: Tensor, gt_pos: Tensor) -> np.ndarray:
    """(N, J) position error in centimetres per frame and joint (positions in metres)."""
    return (joint_distances(pred_pos.double(), gt_pos.double()) * M_TO_CM).cpu().numpy()


def position_error(pred_pos: Tensor, gt_pos: Tensor, joints: Sequence[int] | None = None) -> float:
    """Mean position error in cm over all frames and the given joints (all when None)."""
    d = joint_distances(pred_pos.double(), gt_pos.double())
    if joints is not None:
        d = d[:, list(joints)]
    return _mean(d) * M_TO_CM


def velocity_error(pred_pos: Tensor, gt_pos: Tensor, fps: float) -> float:
    """MPJVE in cm/s: mean |finite-difference velocity error| over (N-1) frames and all joints."""
    _check_positions(pred_pos, gt_pos)
    p, g = pred_pos.double(), gt_pos.double()
    vp = (p[1:] - p[:-1]) * fps
    vg = (g[1:] - g[:-1]) * fps
    return _mean((vp - vg).norm(dim=-1)) * M_TO_CM


def jerk(pos: Tensor, fps: float) -> Tensor:
    """(N, J, 3) metres -> (N-3, J) jerk magnitude in m/s^3 by the third finite difference."""
    p = pos.double()
    d3 = p[3:] - 3 * p[2:-1] + 3 * p[1:-2] - p[:-3]
    return (d3 * fps ** 3).norm(dim=-1)


def jitter(pos: Tensor, fps: float, joints: Sequence[int] | None = None) -> float:
    """Mean jerk in 10^2 m/s^3 over (N-3) frames and the given joints (all when None)."""
    if pos.dim() != 3 or pos.shape[-1] != 3:
        raise ValueError(f"positions must be (N, J, 3), got {tuple(pos.shape)}")
    j = jerk(pos, fps)
    if joints is not None:
        j = j[:, list(joints)]
    return _mean(j) / JITTER_UNIT


def rotation_error(pred_local_rot: Tensor, gt_local_rot: Tensor) -> float:
    """MPJRE in degrees, AGRoL's definition (see module docstring): joints 1..21, axis-angle
    component differences wrapped into [-pi, pi], mean absolute value."""
    if pred_local_rot.shape != gt_local_rot.shape or pred_local_rot.shape[-3:] != (skeleton.NUM_JOINTS, 3, 3):
        raise ValueError(f"local rotations must both be (N, 22, 3, 3), got {tuple(pred_local_rot.shape)} "
                         f"and {tuple(gt_local_rot.shape)}")
    aa_p = matrix_to_axis_angle(pred_local_rot[..., 1:, :, :].double())
    aa_g = matrix_to_axis_angle(gt_local_rot[..., 1:, :, :].double())
    d = aa_g - aa_p
    d = torch.where(d > math.pi, d - 2 * math.pi, d)
    d = torch.where(d < -math.pi, d + 2 * math.pi, d)
    return _mean(d.abs()) * RAD_TO_DEG


def geodesic_rotation_error(pred_local_rot: Tensor, gt_local_rot: Tensor) -> np.ndarray:
    """(N, 22) geodesic angle in degrees between predicted and true local rotations (display only,
    not a Table-1 metric)."""
    return (relative_angle(pred_local_rot.double(), gt_local_rot.double()) * RAD_TO_DEG).cpu().numpy()


def sequence_metrics(pred_pos: Tensor, gt_pos: Tensor, pred_local_rot: Tensor, gt_local_rot: Tensor,
                     fps: float) -> dict[str, float]:
    """All Table-1 metrics of one sequence from joint positions (N, 22, 3) m and local rotations."""
    if pred_pos.shape[-2] != skeleton.NUM_JOINTS:
        raise ValueError(f"expected {skeleton.NUM_JOINTS} joints, got {pred_pos.shape[-2]}")
    n = int(gt_pos.shape[0])
    if pred_local_rot.shape[0] != n or gt_local_rot.shape[0] != n or pred_pos.shape[0] != n:
        raise ValueError("prediction and ground truth must have the same number of frames")
    return {
        "mpjre": rotation_error(pred_local_rot, gt_local_rot),
        "mpjpe": position_error(pred_pos, gt_pos),
        "mpjve": velocity_error(pred_pos, gt_pos, fps),
        "hand_pe": position_error(pred_pos, gt_pos, HAND_JOINTS),
        "upper_pe": position_error(pred_pos, gt_pos, UPPER_JOINTS),
        "lower_pe": position_error(pred_pos, gt_pos, LOWER_JOINTS),
        "root_pe": position_error(pred_pos, gt_pos, ROOT_JOINTS),
        "jitter": jitter(pred_pos, fps),
        "upper_jitter": jitter(pred_pos, fps, UPPER_JOINTS),
        "lower_jitter": jitter(pred_pos, fps, LOWER_JOINTS),
        "gt_jitter": jitter(gt_pos, fps),
        "n_sequences": 1,
        "n_frames": n,
    }


def motion_metrics(pred_local_rot: Tensor, pred_trans: Tensor, gt_local_rot: Tensor, gt_trans: Tensor,
                   fps: float, rest: Tensor | None = None) -> dict[str, float]:
    """Table-1 metrics of one sequence from SMPL local rotations + root translations.

    Both bodies go through forward kinematics with the same rest joints (male zero shape by default,
    as the protocol does for prediction and ground truth alike), in float64.
    """
    if rest is None:
        rest = skeleton.rest_joints("male", dtype=torch.float64)
    rest = rest.double()
    pred_pos, _ = skeleton.forward_kinematics(pred_local_rot.double(), pred_trans.double(), rest)
    gt_pos, _ = skeleton.forward_kinematics(gt_local_rot.double(), gt_trans.double(), rest)
    return sequence_metrics(pred_pos, gt_pos, pred_local_rot, gt_local_rot, fps)


def average_metrics(per_sequence: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Equal-weight mean over sequences of each metric (NaNs skipped); sums n_sequences and n_frames."""
    out: dict[str, float] = {}
    for k in METRIC_KEYS:
        vals = [float(s[k]) for s in per_sequence if k in s and math.isfinite(float(s[k]))]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    out["n_sequences"] = int(sum(int(s.get("n_sequences", 1)) for s in per_sequence))
    out["n_frames"] = int(sum(int(s.get("n_frames", 0)) for s in per_sequence))
    return out


def format_table(results: Mapping[str, Mapping[str, float]], keys: Sequence[str] = METRIC_KEYS) -> str:
    """Plain-text table: one row per metric, one column per method (``{method: result dict}``)."""
    names = list(results)
    counts = [f"{int(results[n].get('n_sequences', 0))} seq {int(results[n].get('n_frames', 0))} fr" for n in names]
    label_w = max(len(TABLE_HEADERS.get(k, k)) for k in keys)
    col_w = max([10] + [len(n) for n in names] + [len(c) for c in counts])
    lines = [" " * label_w + "  " + "  ".join(n.rjust(col_w) for n in names)]
    for k in keys:
        cells = [f"{float(results[n].get(k, float('nan'))):.2f}".rjust(col_w) for n in names]
        lines.append(TABLE_HEADERS.get(k, k).ljust(label_w) + "  " + "  ".join(cells))
    lines.append("data".ljust(label_w) + "  " + "  ".join(c.rjust(col_w) for c in counts))
    return "\n".join(lines)
