"""Network, diffusion, inference and weights."""
import json
import resource
import subprocess
import sys
import textwrap

import pytest
import torch

from model.body import features

from model.body import skeleton
from model.nn.diffusion import Diffusion, cosine_alphas_cumprod, respaced_timesteps
from model.nn.inference import Cancelled, Reconstructor
from model.nn.network import CONFIGS, build_denoiser, config_overrides, count_parameters, grow_state_dict, named_config
from model.nn.weights import load_weights, read_info, save_weights
from helpers import ROOT

SMALL = dict(latent=16, window=96, blocks=[1, 1, 1, 1, 1])


def test_default_config_is_the_papers_and_runs_a_5_step_window():
    cfg = named_config("mmd")
    assert (cfg.latent, cfg.window, cfg.blocks, cfg.steps) == (128, 96, [4, 2, 2, 2, 4], 5)
    model = build_denoiser(cfg).eval()
    n = count_parameters(model)
    print(f"default MMD parameters: {n / 1e6:.2f} M")
    assert 14e6 <= n <= 16.5e6
    sparse = torch.randn(1, 96, 54)
    out = Diffusion().sample(model, sparse, features.POSE_DIM, steps=5, generator=torch.Generator().manual_seed(0))
    assert out.shape == (1, 96, 132) and torch.isfinite(out).all()


@pytest.mark.parametrize("name", [n for n in CONFIGS if n not in ("mmd", "agrol", "mmd_blocks_44444", "mmd_window256", "mmd_window196")])
def test_every_ablation_config_builds_and_runs(name):
    cfg = named_config(name, latent=min(named_config(name).latent, 32))
    model = build_denoiser(cfg)
    x = torch.randn(2, cfg.window, 132)
    y = model(x, torch.tensor([0, 999]), torch.randn(2, cfg.window, 54))
    assert y.shape == x.shape


def test_bidirectional_module_sees_the_future_and_forward_only_does_not():
    for bidir, expect_change in ((True, True), (False, False)):
        cfg = named_config("mmd", latent=16, blocks=[1, 1, 1, 1, 1], bidirectional=bidir, spatial=False)
        stage = build_denoiser(cfg).enc1
        x = torch.randn(1, 96, 16)
        emb = torch.randn(1, 1, 16)
        y1 = stage(x, emb)
        x2 = x.clone()
        x2[:, 60:] += 1.0  # change only the future
        y2 = stage(x2, emb)
        changed = not torch.allclose(y1[:, :60], y2[:, :60], atol=1e-6)
        assert changed == expect_change


def test_out_skip_starts_at_zero_grows_from_weights_without_it_and_learns():
    base_cfg = named_config("mmd_mid", latent=16)
    skip_cfg = named_config("mmd_mid_skip", latent=16)
    assert skip_cfg.out_skip and not base_cfg.out_skip
    torch.manual_seed(0)
    base = build_denoiser(base_cfg)
    grown = build_denoiser(skip_cfg)
    grow_state_dict(grown, base.state_dict(), base_cfg, skip_cfg)
    x, t, sp = torch.randn(2, 96, 132), torch.tensor([0, 800]), torch.randn(2, 96, 54)
    with torch.no_grad():  # the zero start: the grown network computes what its weights did, fused path too
        assert torch.allclose(grown(x, t, sp), base(x, t, sp), atol=1e-6)
    grown.train()
    grown(x, t, sp).square().mean().backward()
    assert grown.skip_out.weight.grad.abs().sum() > 0  # and the new path learns from the first step
    # only switching on a growable switch keeps what the weights compute; anything else is refused
    for cfg in (named_config("mmd_mid", latent=32), named_config("mmd_mid_skip", latent=16, spatial=False)):
        with pytest.raises(ValueError, match="differs in"):
            grow_state_dict(build_denoiser(cfg), base.state_dict(), base_cfg, cfg)
    with pytest.raises(ValueError, match="out_skip is an MMD switch"):
        build_denoiser(named_config("agrol_small", out_skip=True))


def test_refine_blocks_start_at_zero_grow_one_by_one_and_learn():
    skip_cfg = named_config("mmd_mid_skip", latent=16)
    torch.manual_seed(0)
    base = build_denoiser(skip_cfg)
    x, t, sp = torch.randn(2, 96, 132), torch.tensor([0, 800]), torch.randn(2, 96, 54)
    with torch.no_grad():
        want = base(x, t, sp)
    prev, prev_cfg = base, skip_cfg
    for n in (1, 3):  # grown from none, then from one block to three
        cfg = named_config("mmd_mid_skip", latent=16, refine=n)
        grown = build_denoiser(cfg)
        grow_state_dict(grown, prev.state_dict(), prev_cfg, cfg)
        assert len(grown.refine) == n
        with torch.no_grad():
            assert torch.allclose(grown(x, t, sp), want, atol=1e-6)
        prev, prev_cfg = grown, cfg
    grown.train()
    grown(x, t, sp).square().mean().backward()
    assert all(b.fc2.weight.grad.abs().sum() > 0 for b in grown.refine)  # each block learns from the first step
    # a sampling setting may change beside a growth: it is not what the network computes
    sampled = named_config("mmd_mid_skip", latent=16, refine=4, temperature=0.0, overlap=32)
    grow_state_dict(build_denoiser(sampled), grown.state_dict(), prev_cfg, sampled)
    with pytest.raises(ValueError, match="differs in refine"):  # fewer blocks drop what the weights compute
        grow_state_dict(build_denoiser(skip_cfg), grown.state_dict(), prev_cfg, skip_cfg)
    with pytest.raises(ValueError, match="refine is an MMD switch"):
        build_denoiser(named_config("agrol_small", refine=1))
    with pytest.raises(ValueError, match="0 or more"):
        build_denoiser(named_config("mmd_mid", refine=-1))


def test_schedule_and_respacing():
    ab = cosine_alphas_cumprod()
    assert ab.shape == (1000,) and bool((ab[1:] < ab[:-1]).all()) and ab[0] > 0.999 and ab[-1] < 1e-3
    assert respaced_timesteps(5) == [800, 600, 400, 200, 0]
    assert respaced_timesteps(2) == [500, 0]
    assert len(respaced_timesteps(50)) == 50


def test_sampling_with_a_perfect_denoiser_returns_x0_and_is_seedable():
    target = torch.randn(3, 8, 132)
    oracle = lambda x, t, s: target  # noqa: E731
    d = Diffusion()
    for sampler in ("ddpm", "ddim"):
        out = d.sample(oracle, torch.zeros(3, 8, 54), 132, steps=5, sampler=sampler)
        assert torch.allclose(out, target)
    model = build_denoiser(named_config("mmd_tiny"))
    s = torch.randn(2, 16, 54)
    a = d.sample(model, s, 132, generator=torch.Generator().manual_seed(3))
    b = d.sample(model, s, 132, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


@pytest.mark.slow
def test_training_loss_decreases_on_one_batch():
    torch.manual_seed(0)
    model = build_denoiser(named_config("mmd", **{**SMALL, "window": 16}))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    x0, sparse = torch.randn(4, 16, 132), torch.randn(4, 16, 54)
    d = Diffusion()
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(60):
        loss = d.training_loss(model, x0, sparse, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < 0.8 * sum(losses[:5]) / 5


@pytest.mark.parametrize("n", [1, 50, 96, 97, 1000])
def test_inference_any_length(n):
    rec = Reconstructor.random(SMALL)
    sparse = torch.randn(n, 54) * 0.1
    out = rec.run(sparse, steps=2, seed=1)
    assert out.local_rot.shape == (n, 22, 3, 3) and out.trans.shape == (n, 3) and out.joints.shape == (n, 22, 3)
    eye = torch.eye(3).expand(n, 22, 3, 3)
    assert torch.allclose(out.local_rot @ out.local_rot.transpose(-1, -2), eye, atol=1e-5)
    # the protocol's root: the reconstructed head sits exactly where the tracked head is
    assert torch.allclose(out.joints[:, skeleton.HEAD], features.head_position(sparse), atol=1e-5)


def test_inference_is_seeded_and_independent_of_batching():
    rec = Reconstructor.random(SMALL)
    sparse = torch.randn(400, 54) * 0.1
    a = rec.run(sparse, steps=2, seed=5, batch_windows=1)
    b = rec.run(sparse, steps=2, seed=5, batch_windows=16)
    c = rec.run(sparse, steps=2, seed=6)
    assert torch.allclose(a.local_rot, b.local_rot, atol=1e-4)  # float rounding of batched matmuls
    assert not torch.allclose(a.local_rot, c.local_rot, atol=1e-3)


def test_temperature_scales_the_noise_and_zero_is_seed_free():
    from model.errors import OptionError

    rec = Reconstructor.random(SMALL)
    sparse = torch.randn(200, 54) * 0.1
    a = rec.run(sparse, steps=3, seed=5)
    assert torch.equal(a.local_rot, rec.run(sparse, steps=3, seed=5, temperature=1.0).local_rot)
    half = rec.run(sparse, steps=3, seed=5, temperature=0.5)
    assert not torch.allclose(half.local_rot, a.local_rot, atol=1e-3)
    z5, z6 = (rec.run(sparse, steps=3, seed=s, temperature=0.0) for s in (5, 6))
    assert torch.equal(z5.local_rot, z6.local_rot)  # no noise left: the seed does not matter
    for bad in (-0.1, 1.5):
        with pytest.raises(OptionError, match="temperature"):
            rec.run(sparse, temperature=bad)


def test_the_weights_own_overlap_is_the_default():
    # an overlap chosen on validation travels in the config (ModelConfig.overlap); None is window // 6
    rec = Reconstructor.random(SMALL)
    assert rec.cfg.overlap is None and rec.cfg.default_overlap() == 16
    wide = Reconstructor.random({**SMALL, "overlap": 32})
    assert wide.cfg.default_overlap() == 32
    sparse = torch.randn(300, 54) * 0.1
    a = wide.run(sparse, steps=2, seed=3)
    assert torch.equal(a.local_rot, wide.run(sparse, steps=2, seed=3, overlap=32).local_rot)
    assert not torch.allclose(a.local_rot, wide.run(sparse, steps=2, seed=3, overlap=16).local_rot, atol=1e-4)


def test_windows_blend_without_seams():
    rec = Reconstructor.random(SMALL)
    starts = rec.window_starts(1000, 16)
    assert starts[0] == 0 and starts[-1] == 1000 - 96 and all(b - a <= 80 for a, b in zip(starts, starts[1:]))
    w = rec._blend_weights(96, 16)
    assert w[0] < w[15] < w[16] == 1.0


def test_cancel_and_progress():
    import threading
    rec = Reconstructor.random(SMALL)
    seen = []
    ev = threading.Event()

    def progress(done, total):
        seen.append((done, total))
        if done >= 1:
            ev.set()

    with pytest.raises(Cancelled):
        rec.run(torch.zeros(2000, 54), steps=1, batch_windows=2, progress=progress, cancel=ev)
    assert seen[0] == (0, seen[0][1]) and len(seen) >= 2


def test_bad_input_is_refused_clearly():
    rec = Reconstructor.random(SMALL)
    with pytest.raises(ValueError, match="54"):
        rec.run(torch.zeros(10, 12))
    bad = torch.zeros(10, 54)
    bad[3, 4] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        rec.run(bad)


def test_weights_round_trip(tmp_path):
    cfg = named_config("mmd", **SMALL)
    model = build_denoiser(cfg)
    mean, std = torch.randn(132), torch.rand(132) + 0.5
    p = save_weights(tmp_path / "w.safetensors", model, cfg, mean, std, {"licence": "CC BY-NC 4.0"})
    assert read_info(p)["meta"]["licence"] == "CC BY-NC 4.0"
    assert (tmp_path / "w.json").is_file()
    ck = load_weights(p)
    assert ck.config == cfg and torch.equal(ck.mean, mean) and torch.equal(ck.std, std)
    for (k, a), (_, b) in zip(model.state_dict().items(), ck.model.state_dict().items()):
        assert torch.equal(a, b), k
    rec = Reconstructor(p, device="cpu")
    assert rec.run(torch.zeros(5, 54), steps=1).local_rot.shape == (5, 22, 3, 3)
    # float16 storage (the bundled file): half the bytes, float32 parameters after loading
    h = save_weights(tmp_path / "h.safetensors", model, cfg, mean, std, dtype=torch.float16)
    assert h.stat().st_size < 0.6 * p.stat().st_size
    ck16 = load_weights(h)
    assert torch.equal(ck16.mean, mean) and torch.equal(ck16.std, std)
    for (k, a), (_, b) in zip(model.state_dict().items(), ck16.model.state_dict().items()):
        assert b.dtype == a.dtype and torch.equal(b, a.to(torch.float16).to(a.dtype)), k


@pytest.mark.slow
def test_hour_long_recording_stays_under_2gb():
    # a fresh process, so its peak RSS is this job's alone
    code = textwrap.dedent("""
        import resource, torch
        from model.nn.inference import Reconstructor
        rec = Reconstructor.random(dict(latent=8, window=96, blocks=[1, 1, 1, 1, 1]))
        out = rec.run(torch.zeros(216000, 54), steps=1, batch_windows=64)
        assert out.local_rot.shape[0] == 216000
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    """)
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    peak_mb = int(res.stdout.split()[-1]) / 1024
    print(f"peak RSS for 216,000 frames: {peak_mb:.0f} MB")
    assert peak_mb < 2048


def test_config_overrides_parse_json_values_and_name_a_bad_item():
    assert config_overrides(["refine=2", "blocks=[1,1,1,1,1]", "canonical=true", "scan_path=torch"]) == {
        "refine": 2, "blocks": [1, 1, 1, 1, 1], "canonical": True, "scan_path": "torch"}
    with pytest.raises(ValueError, match="'refien=2': refien is not a config key"):
        config_overrides(["refine=1", "refien=2"])
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        config_overrides(["refine"])


def test_bundled_sidecar_json_matches_the_weights_own_metadata():
    """assets/mmd_weights.json travels in the add-on beside the weights: it must describe the bundled file
    (it had gone stale for three shipped exports before this test)."""
    weights = ROOT / "assets" / "mmd_weights.safetensors"
    sidecar = json.loads(weights.with_suffix(".json").read_text())
    assert sidecar == read_info(weights)
