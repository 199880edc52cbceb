"""The body-centred window frame: invariance, round trip, and a canonical model's equivariance."""
import math

import torch

from model.body import canonical, features, skeleton
from model.geom.rotations import sixd_to_matrix, yaw_matrix
from model.nn.inference import Reconstructor
from model.nn.network import ModelConfig

REST = skeleton.rest_joints("male")


def _motion(n: int = 40, seed: int = 0):
    """A smooth random motion standing away from the origin, facing anywhere."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(22, 6, generator=g) * 0.3 + torch.tensor([1.0, 0, 0, 0, 1, 0])
    drift = torch.randn(22, 6, generator=g) * 0.01
    six = base + drift * torch.arange(n, dtype=torch.float32)[:, None, None]
    local = features.pose_from_6d(six.reshape(n, 132))
    trans = torch.cumsum(torch.randn(n, 3, generator=g) * 0.01, 0) + torch.tensor([2.0, -1.5, 0.9])
    return local, trans


def _windows(seed: int = 0):
    local, trans = _motion(seed=seed)
    return features.sparse_from_motion(local, trans, REST)[None], features.pose_to_6d(local)[None]


def test_canonical_frame_puts_the_middle_head_over_the_origin_facing_x():
    sparse, pose = _windows()
    c, cp, yaw = canonical.to_canonical(sparse, pose)
    mid = c[0, sparse.shape[1] // 2]
    assert torch.allclose(mid[36:38], torch.zeros(2), atol=1e-5)       # head over the origin
    assert math.isclose(float(canonical.head_heading(mid)), 0.0, abs_tol=1e-5)  # facing +X
    assert torch.allclose(mid[38], sparse[0, sparse.shape[1] // 2, 38])   # height kept
    # velocities per second: position velocity x 60, rotational velocity (6D - identity) x 60
    turned = canonical.turn_windows(sparse, None, *canonical.window_frame(sparse))[0]
    assert torch.allclose(c[..., 45:54], turned[..., 45:54] * 60, atol=1e-5)
    ident = torch.tensor([1.0, 0, 0, 0, 1, 0]).repeat(3)
    assert torch.allclose(c[..., 18:36], (sparse[..., 18:36] - ident) * 60, atol=1e-4)
    # only the root orientation of the pose changes, and pose_to_world undoes it
    assert torch.equal(cp[..., 6:], pose[..., 6:])
    assert torch.allclose(canonical.pose_to_world(cp, yaw), pose, atol=1e-6)


def test_canonical_inputs_do_not_depend_on_where_the_user_stood_or_faced():
    sparse, pose = _windows(seed=1)
    yaw = yaw_matrix(torch.tensor([2.1]))
    moved = canonical.turn_windows(sparse, pose, yaw, torch.tensor([[-3.0, 0.7, 0.0]]))
    a, ap, _ = canonical.to_canonical(sparse, pose)
    b, bp, _ = canonical.to_canonical(*moved)
    assert torch.allclose(a, b, atol=1e-4) and torch.allclose(ap, bp, atol=1e-5)


def test_model_frame_off_is_the_identity():
    sparse, pose = _windows()
    s, p, turn = canonical.model_frame(False, sparse, pose)
    assert s is sparse and p is pose and turn is None
    assert canonical.pose_from_model_frame(pose, None) is pose


def test_a_canonical_model_turns_and_moves_with_the_user():
    """Same recording, turned and moved: the same body motion, turned and moved (any weights)."""
    rec = Reconstructor.random({"arch": "mmd", "latent": 16, "window": 16, "blocks": [1, 1, 1, 1, 1],
                                "canonical": True})
    local, trans = _motion(n=40, seed=2)
    sparse = features.sparse_from_motion(local, trans, REST)
    yaw, shift = yaw_matrix(torch.tensor([0.9])), torch.tensor([[0.5, 2.0, 0.0]])
    moved = canonical.turn_windows(sparse[None], None, yaw, shift)[0][0]
    a, b = rec.run(sparse, seed=3), rec.run(moved, seed=3)
    assert torch.allclose(a.local_rot[:, 1:], b.local_rot[:, 1:], atol=1e-4)
    assert torch.allclose(yaw[0] @ a.local_rot[:, 0], b.local_rot[:, 0], atol=1e-4)
    want = a.joints @ yaw[0].T + shift[0]
    assert torch.allclose(want, b.joints, atol=1e-4)
    # a world-frame model (the default) has no such guarantee: its config says so
    assert not ModelConfig().canonical and not ModelConfig.from_dict({"latent": 16}).canonical


def test_heading_of_a_turned_head():
    rot = yaw_matrix(torch.tensor([0.7])) @ sixd_to_matrix(torch.tensor([[1.0, 0, 0, 0, 0, 1]]))
    f = rot[0, :, 2]
    assert math.isclose(float(canonical.heading(rot)[0]), math.atan2(float(f[1]), float(f[0])), abs_tol=1e-6)


def test_the_frame_travels_with_the_weights_file(tmp_path):
    import json

    import pytest

    from model.errors import WeightsError
    from model.nn.network import build_denoiser, named_config
    from model.nn.weights import load_weights, save_weights
    cfg = named_config("mmd_tiny", canonical=True)
    p = save_weights(tmp_path / "c.safetensors", build_denoiser(cfg), cfg, torch.zeros(132), torch.ones(132))
    assert load_weights(p).config.canonical
    assert Reconstructor(p, device="cpu").cfg.canonical
    # a file written before the option existed has no such key: a world-frame model, as it was trained
    old = named_config("mmd_tiny")
    raw = old.to_dict()
    raw.pop("canonical")
    q = save_weights(tmp_path / "old.safetensors", build_denoiser(old), old, torch.zeros(132), torch.ones(132))
    from model.nn.weights import config_from_info
    assert not config_from_info({"config": raw}, q).canonical
    with pytest.raises(WeightsError, match="canonical"):
        config_from_info({"config": {**raw, "canonical": "yes"}}, q)
    assert json.loads((tmp_path / "c.json").read_text())["config"]["canonical"] is True
    # the default sampling temperature travels the same way: missing = 1 (the trained diffusion), checked
    assert config_from_info({"config": raw}, q).temperature == 1.0
    assert config_from_info({"config": {**raw, "temperature": 0}}, q).temperature == 0
    for bad in (1.5, -0.1, "low", True):
        with pytest.raises(WeightsError, match="temperature"):
            config_from_info({"config": {**raw, "temperature": bad}}, q)
    # and the default window overlap: missing or null = window // 6, else frames in 0..window-1
    assert config_from_info({"config": raw}, q).default_overlap() == raw["window"] // 6
    assert config_from_info({"config": {**raw, "overlap": 5}}, q).default_overlap() == 5
    for bad in (raw["window"], -1, 2.5, "wide", True):
        with pytest.raises(WeightsError, match="overlap"):
            config_from_info({"config": {**raw, "overlap": bad}}, q)
