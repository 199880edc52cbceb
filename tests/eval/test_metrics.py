"""Hand-made cases with known answers for every Table-1 metric."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.eval import metrics as M
from model.body import skeleton
from model.geom.rotations import axis_angle_to_matrix

FPS = 60.0
N = 40


def smooth_positions(n: int = N, seed: int = 0) -> torch.Tensor:
    """(n, 22, 3) arbitrary but deterministic joint trajectories in metres."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(22, 3, generator=g, dtype=torch.float64) * 0.3
    t = torch.arange(n, dtype=torch.float64)[:, None, None] / FPS
    return base + 0.2 * torch.sin(2.0 * t + base)


def identity_rots(n: int = N) -> torch.Tensor:
    return torch.eye(3, dtype=torch.float64).expand(n, 22, 3, 3).clone()


def test_constant_offset_on_one_joint():
    gt = smooth_positions()
    pred = gt.clone()
    pred[:, 20, 1] += 0.02  # 2 cm on the left wrist
    rots = identity_rots()
    m = M.sequence_metrics(pred, gt, rots, rots, FPS)
    assert m["mpjpe"] == pytest.approx(2.0 / 22)
    assert m["hand_pe"] == pytest.approx(1.0)
    assert m["upper_pe"] == pytest.approx(2.0 / 13)
    assert m["lower_pe"] == pytest.approx(0.0, abs=1e-12)
    assert m["root_pe"] == pytest.approx(0.0, abs=1e-12)
    assert m["mpjve"] == pytest.approx(0.0, abs=1e-9)  # a constant offset has no velocity error
    assert m["mpjre"] == pytest.approx(0.0, abs=1e-9)
    assert m["jitter"] == pytest.approx(m["gt_jitter"], rel=1e-9)
    assert m["n_frames"] == N and m["n_sequences"] == 1


def test_root_offset_counts_in_root_and_lower():
    gt = smooth_positions()
    pred = gt.clone()
    pred[:, 0, 2] -= 0.02
    rots = identity_rots()
    m = M.sequence_metrics(pred, gt, rots, rots, FPS)
    assert m["root_pe"] == pytest.approx(2.0)
    assert m["lower_pe"] == pytest.approx(2.0 / 9)
    assert m["upper_pe"] == pytest.approx(0.0, abs=1e-12)
    assert m["hand_pe"] == pytest.approx(0.0, abs=1e-12)


def test_joint_sets_partition_the_body():
    assert sorted(M.UPPER_JOINTS + M.LOWER_JOINTS) == list(range(22))
    assert set(M.HAND_JOINTS) <= set(M.UPPER_JOINTS) and M.ROOT_JOINTS == (0,)


def test_per_joint_position_error_array():
    gt = smooth_positions()
    pred = gt.clone()
    pred[:, 5] += torch.tensor([0.03, 0.0, 0.04], dtype=torch.float64)  # 5 cm
    e = M.per_joint_position_error(pred, gt)
    assert isinstance(e, np.ndarray) and e.shape == (N, 22)
    np.testing.assert_allclose(e[:, 5], 5.0)
    np.testing.assert_allclose(np.delete(e, 5, axis=1), 0.0, atol=1e-12)


def test_velocity_error_of_linear_drift():
    gt = smooth_positions()
    pred = gt.clone()
    frames = torch.arange(N, dtype=torch.float64)
    pred[:, 7, 0] += 0.01 * frames  # drifts 1 cm per frame = 60 cm/s
    rots = identity_rots()
    m = M.sequence_metrics(pred, gt, rots, rots, FPS)
    assert m["mpjve"] == pytest.approx(60.0 / 22)
    # mean drift over frames 0..N-1 is 0.5 cm * (N-1) on one joint
    assert m["mpjpe"] == pytest.approx(0.5 * (N - 1) / 22)
    assert M.velocity_error(pred, gt, fps=30.0) == pytest.approx(30.0 / 22)


@pytest.mark.parametrize("fps", [60.0, 30.0])
def test_jitter_of_cubic_trajectory(fps):
    a = 50.0  # x(t) = a t^3 has jerk 6a = 300 m/s^3 = 3.0 in 10^2 m/s^3
    t = torch.arange(N, dtype=torch.float64) / fps
    pos = torch.zeros(N, 22, 3, dtype=torch.float64)
    pos[:, :, 0] = a * t[:, None] ** 3
    assert M.jitter(pos, fps) == pytest.approx(3.0, rel=1e-6)
    assert M.jerk(pos, fps).shape == (N - 3, 22)


def test_jitter_zero_for_quadratic_and_split_by_joint_set():
    t = torch.arange(N, dtype=torch.float64) / FPS
    gt = torch.zeros(N, 22, 3, dtype=torch.float64)
    gt[:, :, 2] = 4.9 * t[:, None] ** 2 + 0.3 * t[:, None]  # constant acceleration: no jerk
    pred = gt.clone()
    up = list(M.UPPER_JOINTS)
    pred[:, up, 1] += 10.0 * t[:, None] ** 3  # jerk 60 m/s^3 on the upper body only
    rots = identity_rots()
    m = M.sequence_metrics(pred, gt, rots, rots, FPS)
    assert m["gt_jitter"] == pytest.approx(0.0, abs=1e-6)
    assert m["upper_jitter"] == pytest.approx(0.6, rel=1e-6)
    assert m["lower_jitter"] == pytest.approx(0.0, abs=1e-6)
    assert m["jitter"] == pytest.approx(0.6 * 13 / 22, rel=1e-6)


def test_jitter_of_alternating_noise():
    # +e, -e, +e, ... : third difference 8e per frame
    e = 0.001
    pos = torch.zeros(N, 22, 3, dtype=torch.float64)
    pos[:, :, 0] = e * (-1.0) ** torch.arange(N, dtype=torch.float64)[:, None]
    assert M.jitter(pos, FPS) == pytest.approx(8 * e * FPS ** 3 / 100.0)


def _rot(axis: tuple[float, float, float], deg: float) -> torch.Tensor:
    return axis_angle_to_matrix(torch.tensor(axis, dtype=torch.float64) * math.radians(deg))


def test_mpjre_ten_degrees_on_one_joint():
    gt = identity_rots()
    pred = gt.clone()
    pred[:, 5] = _rot((1.0, 0.0, 0.0), 10.0)
    # axis-angle component difference (10 deg, 0, 0) on 1 of 21 joints x 3 components
    assert M.rotation_error(pred, gt) == pytest.approx(10.0 / 63)
    geo = M.geodesic_rotation_error(pred, gt)
    np.testing.assert_allclose(geo[:, 5], 10.0, rtol=1e-9)
    np.testing.assert_allclose(np.delete(geo, 5, axis=1), 0.0, atol=1e-5)


def test_mpjre_ignores_root_and_is_symmetric():
    gt = identity_rots()
    pred = gt.clone()
    pred[:, 0] = _rot((0.0, 0.0, 1.0), 90.0)
    assert M.rotation_error(pred, gt) == pytest.approx(0.0, abs=1e-9)
    pred[:, 12] = _rot((0.0, 1.0, 0.0), 30.0)
    gt[:, 12] = _rot((0.0, 1.0, 0.0), -6.0)
    assert M.rotation_error(pred, gt) == pytest.approx(36.0 / 63)
    assert M.rotation_error(gt, pred) == pytest.approx(36.0 / 63)


def test_mpjre_wraps_component_difference():
    gt = identity_rots()
    pred = gt.clone()
    gt[:, 3] = _rot((0.0, 0.0, 1.0), 170.0)
    pred[:, 3] = _rot((0.0, 0.0, 1.0), -170.0)  # axis-angle (0, 0, -170 deg): difference 340 -> -20
    assert M.rotation_error(pred, gt) == pytest.approx(20.0 / 63)


def test_motion_metrics_through_forward_kinematics():
    g = torch.Generator().manual_seed(3)
    rots = axis_angle_to_matrix(torch.randn(N, 22, 3, generator=g, dtype=torch.float64) * 0.3)
    trans = torch.cumsum(torch.full((N, 3), 0.01, dtype=torch.float64), 0)
    shifted = trans + torch.tensor([0.0, 0.02, 0.0], dtype=torch.float64)
    m = M.motion_metrics(rots, shifted, rots, trans, FPS)
    for k in ("mpjpe", "hand_pe", "upper_pe", "lower_pe", "root_pe"):
        assert m[k] == pytest.approx(2.0), k
    assert m["mpjve"] == pytest.approx(0.0, abs=1e-9)
    assert m["mpjre"] == pytest.approx(0.0, abs=1e-9)
    assert m["jitter"] == pytest.approx(m["gt_jitter"])
    # a 10 deg turn of the left wrist (a leaf) moves no joint position, only MPJRE
    bent = rots.clone()
    bent[:, 20] = bent[:, 20] @ _rot((0.0, 1.0, 0.0), 10.0)
    m = M.motion_metrics(bent, trans, rots, trans, FPS)
    assert m["mpjpe"] == pytest.approx(0.0, abs=1e-9)
    assert m["mpjre"] > 0.0


def test_rotating_a_joint_moves_its_children_by_the_chord():
    rots = identity_rots()
    trans = torch.zeros(N, 3, dtype=torch.float64)
    bent = rots.clone()
    bent[:, 18] = _rot((0.0, 0.0, 1.0), 10.0)  # left elbow; only the left wrist (20) moves
    rest = skeleton.rest_joints("male", dtype=torch.float64)
    radius = float((rest[20] - rest[18])[:2].norm())  # distance of the wrist from the elbow's z axis
    chord = 2 * radius * math.sin(math.radians(5.0))
    m = M.motion_metrics(bent, trans, rots, trans, FPS)
    assert m["hand_pe"] == pytest.approx(chord * 100 / 2)
    assert m["mpjpe"] == pytest.approx(chord * 100 / 22)
    assert m["mpjre"] == pytest.approx(10.0 / 63)


def test_short_sequences_give_nan_not_errors():
    gt = smooth_positions(2)
    rots = identity_rots(2)
    m = M.sequence_metrics(gt, gt, rots, rots, FPS)
    assert m["mpjpe"] == 0.0 and math.isfinite(m["mpjve"])
    assert math.isnan(m["jitter"]) and math.isnan(m["gt_jitter"])


def test_average_is_per_sequence_equal_weight():
    a = {k: 1.0 for k in M.METRIC_KEYS} | {"n_sequences": 1, "n_frames": 10}
    b = {k: 3.0 for k in M.METRIC_KEYS} | {"n_sequences": 1, "n_frames": 1000}
    c = {k: 2.0 for k in M.METRIC_KEYS} | {"jitter": float("nan"), "n_sequences": 1, "n_frames": 2}
    avg = M.average_metrics([a, b, c])
    assert avg["mpjpe"] == pytest.approx(2.0)
    assert avg["jitter"] == pytest.approx(2.0)  # NaN sequence skipped
    assert avg["n_sequences"] == 3 and avg["n_frames"] == 1012
    assert set(avg) == set(M.RESULT_KEYS)


def test_shape_mismatch_raises():
    gt = smooth_positions()
    with pytest.raises(ValueError):
        M.sequence_metrics(gt[:-1], gt, identity_rots(), identity_rots(), FPS)
    with pytest.raises(ValueError):
        M.rotation_error(identity_rots(3), identity_rots(4))


def test_format_table_lists_every_metric():
    r = {k: 1.234 for k in M.METRIC_KEYS} | {"n_sequences": 2, "n_frames": 100}
    text = M.format_table({"mmd": r, "mean_pose": r})
    for k in M.METRIC_KEYS:
        assert M.TABLE_HEADERS[k] in text
    assert "1.23" in text and "mean_pose" in text
