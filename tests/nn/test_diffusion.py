"""Training on the sampler's own inputs (``chain``): the x_t it builds is what sampling at temperature 0 feeds."""
import pytest
import torch

from model.errors import OptionError
from model.nn.diffusion import Diffusion, respaced_timesteps
from model.nn.network import build_denoiser, named_config


class Recorder:
    """A denoiser that remembers every input and predicts a fixed function of its inputs."""

    def __init__(self):
        self.seen = []
        self.w = torch.randn(54, 132) * 0.1

    def __call__(self, x, t, sparse):
        self.seen.append((x.clone(), t.clone()))
        return torch.tanh(x * 0.5 + sparse @ self.w + t.view(-1, 1, 1) / 1000)


def test_the_chain_inputs_are_what_sampling_at_temperature_0_feeds_the_model():
    d, rec = Diffusion(), Recorder()
    sparse = torch.randn(3, 8, 54)
    d.sample(rec, sparse, 132, steps=5, noise=torch.zeros(5, 3, 8, 132))
    fed = {int(t[0]): x for x, t in rec.seen}
    assert sorted(fed, reverse=True) == respaced_timesteps(5) and not fed[800].any()
    # each window asks for its own step; windows share the chain up to the deepest one
    t = torch.tensor([0, 600, 200])
    got = d.sampler_inputs(rec, sparse, t, 132)
    for i, ti in enumerate(t.tolist()):
        assert torch.allclose(got[i], fed[ti][i], atol=1e-6), ti
    assert not d.sampler_inputs(rec, sparse, torch.tensor([800, 800, 800]), 132).any()


def test_training_with_chain_feeds_the_chain_inputs_and_without_it_is_unchanged():
    d, rec = Diffusion(), Recorder()
    x0, sparse = torch.randn(6, 8, 132), torch.randn(6, 8, 54)
    base = d.training_loss(rec, x0, sparse, torch.Generator().manual_seed(1), timesteps="sampler")
    same = d.training_loss(rec, x0, sparse, torch.Generator().manual_seed(1), timesteps="sampler", chain=0.0)
    assert torch.equal(base, same)
    rec.seen.clear()
    d.training_loss(rec, x0, sparse, torch.Generator().manual_seed(1), timesteps="sampler", chain=1.0)
    x_t, t = rec.seen[-1]  # the call with gradient comes last, after the chain's own
    want = d.sampler_inputs(rec, sparse, t, 132)
    assert torch.allclose(x_t, want, atol=1e-6)
    # a share between: the picked windows get the chain, the others the forward process
    rec.seen.clear()
    d.training_loss(rec, x0, sparse, torch.Generator().manual_seed(2), timesteps="sampler", chain=0.5)
    x_t, t = rec.seen[-1]
    q = d.q_sample(x0, t, torch.zeros_like(x0))  # the noiseless part of q_sample
    chained = torch.tensor([torch.allclose(a, b, atol=1e-6) for a, b in zip(x_t, d.sampler_inputs(rec, sparse, t, 132))])
    assert 0 < int(chained.sum()) < 6 and not any(torch.allclose(a, b) for a, b in zip(x_t[~chained], q[~chained]))


def test_chain_needs_the_samplers_own_timesteps():
    d, rec = Diffusion(), Recorder()
    x0, sparse = torch.randn(2, 8, 132), torch.randn(2, 8, 54)
    with pytest.raises(OptionError, match="chain needs"):
        d.training_loss(rec, x0, sparse, timesteps="uniform", chain=0.5)
    with pytest.raises(OptionError, match="chain needs"):
        d.training_loss(rec, x0, sparse, timesteps="sampler", spread=10, chain=0.5)


def test_a_real_denoiser_trains_through_the_chain_and_its_no_grad_steps_hold_no_graph():
    torch.manual_seed(0)
    model = build_denoiser(named_config("mmd_tiny"))
    x0, sparse = torch.randn(4, model.cfg.window, 132), torch.randn(4, model.cfg.window, 54)
    d = Diffusion()
    x = d.sampler_inputs(model, sparse, torch.tensor([0, 200, 400, 600]), 132)
    assert not x.requires_grad and x.shape == x0.shape and bool(x[3].ne(0).any())
    loss = d.training_loss(model, x0, sparse, torch.Generator().manual_seed(0), timesteps="sampler", chain=1.0)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
