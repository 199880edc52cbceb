"""Tempo augmentation (model.body.tempo): re-timed windows against features of the re-timed motion."""
from __future__ import annotations

import math

import torch

from model.body import features, skeleton, tempo
from model.geom.rotations import axis_angle_to_matrix

W = 24


def take(n: int = 120, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A smooth synthetic take: (local rotations (n, 22, 3, 3), trans (n, 3), rest) in float64."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float64)[:, None, None] / 60.0
    amp = torch.rand(1, 22, 3, generator=g, dtype=torch.float64) * 0.5
    phase = torch.rand(1, 22, 3, generator=g, dtype=torch.float64) * 6.0
    local = axis_angle_to_matrix(amp * torch.sin(3.0 * t + phase))
    trans = torch.cat([torch.sin(t[:, 0]), 0.3 * t[:, 0], 0.05 * torch.cos(5 * t[:, 0])], -1)
    return local, trans, skeleton.rest_joints("male", torch.float64)


def corpus(local, trans, rest):
    return features.sparse_from_motion(local, trans, rest), features.pose_to_6d(local)


def test_speed_one_gives_back_the_window_itself():
    sparse, pose = corpus(*take())
    first = torch.tensor([10, 37, 96])
    lo, hi = torch.zeros(3), torch.full((3,), 119.0)
    pos, speed = tempo.window_positions(first, torch.ones(3), W, lo, hi)
    assert torch.equal(pos[:, 0], first.double() - 1) and torch.equal(pos[:, -1], first.double() + W - 1)
    sp, po = tempo.retime_windows(sparse, pose, pos)
    for b, f in enumerate(first.tolist()):
        assert torch.allclose(sp[b], sparse[f:f + W], atol=1e-9)
        assert torch.allclose(po[b], pose[f:f + W], atol=1e-9)


def test_double_speed_is_the_features_of_every_other_frame():
    local, trans, rest = take()
    sparse, pose = corpus(local, trans, rest)
    odd = W + 1  # an odd window's centre is a whole frame, so at speed 2 every position is
    pos, _ = tempo.window_positions(torch.tensor([40]), torch.tensor([2.0]), odd, torch.zeros(1), torch.tensor([119.0]))
    assert torch.equal(pos[0], pos[0].round())  # whole frames: no interpolation
    sp, po = tempo.retime_windows(sparse, pose, pos)
    frames = pos[0].long()
    want = features.sparse_from_motion(local[frames], trans[frames], rest)[1:]  # velocities 2 frames apart
    assert torch.allclose(sp[0], want, atol=1e-9)
    assert torch.allclose(po[0], pose[frames[1:]], atol=1e-9)


def test_half_speed_halves_the_velocities_of_smooth_motion():
    local, trans, rest = take()
    sparse, pose = corpus(local, trans, rest)
    w = W - 1  # (w - 1) / 2 - (w + 1) / 4 is whole: every other position is a source frame
    pos, _ = tempo.window_positions(torch.tensor([50]), torch.tensor([0.5]), w, torch.zeros(1), torch.tensor([119.0]))
    sp, po = tempo.retime_windows(sparse, pose, pos)
    vel = sp[0, :, 45:54]
    src = sparse[int(pos[0, 1]):int(pos[0, -1]) + 1, 45:54]  # the source frames the window spans
    assert torch.allclose(vel.abs().mean(), 0.5 * src.abs().mean(), rtol=0.05)
    # rotations stay rotations: the 6D columns unit length and orthogonal after interpolation
    cols = po[0].unflatten(-1, (22, 2, 3))
    assert torch.allclose(cols.norm(dim=-1), torch.ones(w, 22, 2, dtype=torch.float64), atol=1e-9)
    assert (cols[..., 0, :] * cols[..., 1, :]).sum(-1).abs().max() < 1e-9
    # the head position at a whole source frame is that frame's
    whole = (pos[0, 1:] == pos[0, 1:].round()).nonzero()[:, 0]
    assert len(whole) == w // 2
    assert torch.allclose(sp[0, whole, 36:45], sparse[pos[0, 1:][whole].long(), 36:45], atol=1e-12)


def test_positions_stay_inside_the_take():
    lo, hi = torch.tensor([0.0, 100.0, 100.0]), torch.tensor([99.0, 129.0, 129.0])
    first = torch.tensor([0, 100, 106])  # a take's first window, and a 30-frame take of one window + 6
    pos, speed = tempo.window_positions(first, torch.tensor([1.25, 2.0, 0.8], dtype=torch.float64), W, lo, hi)
    assert (pos >= lo[:, None]).all() and (pos <= hi[:, None]).all()
    assert math.isclose(float(pos[0, 0]), 0.0)  # shifted inward from before the take's first frame
    assert math.isclose(float(speed[1]), 29 / W)  # 2x would need 48 frames: lowered to what the take holds
    assert math.isclose(float(speed[2]), 0.8) and torch.allclose(pos[2, 1:] - pos[2, :-1], torch.tensor(0.8).double())
