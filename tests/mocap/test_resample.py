import math

import numpy as np
import pytest
import torch

from model.geom import rotations as R
from model.body.motion import Motion
from model.geom.resample import output_times, resample_tracks
from model.mocap.resample import resample_motion, resample_rotations

AXIS = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
AXIS = AXIS / AXIS.norm()
OMEGA = 2.0  # rad/s, constant axis: slerp between samples is exact
VEL = torch.tensor([0.7, -0.2, 0.1], dtype=torch.float64)


def spinning(times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation exp(omega t axis) and position v t + c at the given times."""
    rot = R.axis_angle_to_matrix(times[:, None] * OMEGA * AXIS)
    pos = times[:, None] * VEL + torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)
    return rot, pos


def motion_at(fps: float, n: int) -> Motion:
    t = torch.arange(n, dtype=torch.float64) / fps
    rot, pos = spinning(t)
    local = torch.eye(3, dtype=torch.float64).expand(n, 22, 3, 3).clone()
    local[:, 0] = rot
    local[:, 18] = rot.transpose(-1, -2)
    return Motion(local_rot=local, trans=pos, fps=fps, source="synthetic")


def test_output_times_in_span():
    t = output_times(0.013, 1.0, 30.0)
    assert math.isclose(float(t[0]), 1 / 30) and math.isclose(float(t[-1]), 1.0)
    assert len(t) == 30
    assert len(output_times(0.0, 0.0, 60.0)) == 1
    with pytest.raises(ValueError):
        output_times(0.0, 1.0, 0.0)


def test_upsample_30_to_60_keeps_input_frames_and_halves():
    m = motion_at(30.0, 31)
    r = resample_motion(m, 60.0)
    assert r.fps == 60.0 and r.num_frames == 61 and r.meta["resampled_from_fps"] == 30.0
    assert torch.allclose(r.local_rot[::2], m.local_rot, atol=1e-9)
    want, pos = spinning(torch.arange(61, dtype=torch.float64) / 60)
    assert torch.allclose(r.local_rot[:, 0], want, atol=1e-9)
    assert torch.allclose(r.local_rot[:, 18], want.transpose(-1, -2), atol=1e-9)
    assert torch.allclose(r.trans, pos, atol=1e-12)


@pytest.mark.parametrize("fps_in,fps_out", [(30.0, 47.3), (60.0, 29.97), (120.0, 60.0), (24.0, 60.0)])
def test_non_integer_ratios_by_time(fps_in, fps_out):
    m = motion_at(fps_in, 50)
    r = resample_motion(m, fps_out)
    t = torch.arange(r.num_frames, dtype=torch.float64) / fps_out
    assert float(t[-1]) <= m.duration + 1e-9 < float(t[-1]) + 1 / fps_out
    want, pos = spinning(t)
    assert torch.allclose(r.local_rot[:, 0], want, atol=1e-9)
    assert torch.allclose(r.trans, pos, atol=1e-12)


def test_float32_motion_stays_float32():
    m = motion_at(30.0, 10)
    m32 = Motion(local_rot=m.local_rot.float(), trans=m.trans.float(), fps=30.0)
    r = resample_motion(m32, 60.0)
    assert r.local_rot.dtype == torch.float32 and r.trans.dtype == torch.float32
    det = torch.linalg.det(r.local_rot.double())
    assert torch.allclose(det, torch.ones_like(det), atol=1e-5)


def test_tracks_with_jittered_timestamps():
    g = torch.Generator().manual_seed(0)
    t = 0.2 + torch.cumsum(0.008 + 0.01 * torch.rand(200, generator=g, dtype=torch.float64), 0)
    rot, pos = spinning(t)
    quats = R.matrix_to_quaternion(torch.stack([rot, rot.transpose(-1, -2)], 1))  # (N, 2, 4)
    quats[::3] = -quats[::3]  # sign flips must not matter (shortest path)
    t_out, q, p = resample_tracks(t.numpy(), 90.0, quats.numpy(), torch.stack([pos, 2 * pos], 1).numpy())
    t_out, q, p = torch.from_numpy(t_out), torch.from_numpy(q), torch.from_numpy(p)
    assert float(t_out[0]) >= float(t[0]) and float(t_out[-1]) <= float(t[-1])
    k = torch.round(t_out * 90.0)
    assert torch.allclose(t_out * 90.0, k, atol=1e-9)
    want, wpos = spinning(t_out)
    assert torch.allclose(R.quaternion_to_matrix(q[:, 0]), want, atol=1e-9)
    assert torch.allclose(R.quaternion_to_matrix(q[:, 1]), want.transpose(-1, -2), atol=1e-9)
    assert torch.allclose(p[:, 1], 2 * wpos, atol=1e-12)


def test_tracks_bad_input():
    with pytest.raises(ValueError, match="strictly increasing"):
        resample_tracks(np.array([0.0, 0.1, 0.1]), 30.0, positions=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="frames"):
        resample_tracks(np.array([0.0, 0.1]), 30.0, positions=np.zeros((3, 3)))
    t, q, p = resample_tracks(np.array([0.5]), 10.0, positions=np.ones((1, 3)))
    assert t.tolist() == [0.5] and q is None and p.shape == (1, 3)


def test_every_resampler_is_the_one_core():
    import model.convert
    from model.tracking import recording as T

    assert model.convert.resample is resample_rotations
    m = motion_at(30.0, 31)
    rot, trans = resample_rotations(m.local_rot, m.trans, 30.0, 30.0)
    assert rot is m.local_rot and trans is m.trans  # equal rates: the inputs themselves
    with pytest.raises(ValueError, match="empty"):
        resample_rotations(m.local_rot[:0], m.trans[:0], 30.0, 60.0)
    # a tracking recording resamples on the same grid, with the same numbers, as a motion
    mats = np.tile(np.eye(4), (31, 1, 1))
    mats[:, :3, :3] = m.local_rot[:, 0].numpy()
    mats[:, :3, 3] = m.trans.numpy()
    tr = T.resample_tracking(T.Tracking(times=np.arange(31) / 30.0, head=mats, left=mats, right=mats, fps=30.0),
                             47.3)
    r = resample_motion(m, 47.3)
    assert tr.num_frames == r.num_frames
    np.testing.assert_allclose(tr.head[:, :3, :3], r.local_rot[:, 0].numpy(), atol=1e-12)
    np.testing.assert_allclose(tr.head[:, :3, 3], r.trans.numpy(), atol=1e-12)
