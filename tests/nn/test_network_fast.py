"""The no-grad fast path of network.py gives the plain-torch (training) forward's outputs, with the same parameters.

The plain path (MambaLayer._forward_plain and MambaModule.forward's torch branch) is the forward as it
was before the fused kernels existed, so these tests compare "after" against "before" on fixed inputs.
"""
from __future__ import annotations

import hashlib

import pytest
import torch

from model.nn import network

from model.nn.ops import scan_cpu
from model.nn.network import build_denoiser, named_config

needs_kernel = pytest.mark.skipif(not scan_cpu.available(), reason="compiled scan kernel unavailable")

# sha256 of "name:shape;..." over state_dict(), computed with the network.py from before the fast path
# (commit 46c07b3): weights trained with that code must keep loading into the same names and shapes.
STATE_DICT_SIGNATURES = {
    "mmd": (392, "2ace42b8e63ede59"),
    "mmd_small": (224, "f5d487941a644972"),
    "agrol": (128, "4820eb46e54f8312"),
    "mmd_forward_tmm": (392, "1d39fae8ee149cca"),
    "mmd_no_smm": (224, "a21d0e9a51df59e8"),
}


@pytest.mark.parametrize("name", sorted(STATE_DICT_SIGNATURES))
def test_parameter_names_and_shapes_are_unchanged(name: str) -> None:
    sd = build_denoiser(named_config(name)).state_dict()
    sig = ";".join(f"{k}:{tuple(v.shape)}" for k, v in sd.items())
    assert (len(sd), hashlib.sha256(sig.encode()).hexdigest()[:16]) == STATE_DICT_SIGNATURES[name]


def _model_and_inputs(name: str, batch: int, **over):
    torch.manual_seed(0)
    cfg = named_config(name, **over)
    model = build_denoiser(cfg).eval()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(batch, cfg.window, 132, generator=g)
    s = torch.randn(batch, cfg.window, 54, generator=g)
    t = torch.randint(0, 1000, (batch,), generator=g)
    return model, (x, t, s)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.float() - b.float()).abs().max() / b.float().abs().max()).item()


@needs_kernel
@pytest.mark.parametrize("name,over,batch", [
    ("mmd", {}, 1), ("mmd", {}, 3), ("mmd_small", {}, 2),
    ("mmd", dict(latent=32, bidirectional=False), 2), ("mmd", dict(latent=32, spatial=False), 2),
    ("mmd", dict(latent=24, window=20, blocks=[1, 1, 1, 1, 1], d_state=5), 2),  # odd widths, partial blocks
])
def test_fast_forward_equals_plain_forward(name: str, over: dict, batch: int) -> None:
    model, inputs = _model_and_inputs(name, batch, **over)
    with torch.no_grad():
        with network.fused_kernels(model, False):
            plain = model(*inputs)
        fast = model(*inputs)
    assert _rel(fast, plain) < 1e-5


@needs_kernel
def test_fast_forward_under_bf16_autocast_stays_close() -> None:
    model, inputs = _model_and_inputs("mmd_small", 2)
    with torch.no_grad():
        ref = model(*inputs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            with network.fused_kernels(model, False):
                plain = model(*inputs).float()
            fast = model(*inputs).float()
    assert _rel(plain, ref) < 5e-2 and _rel(fast, ref) < 5e-2  # bf16 rounding, either path


def test_training_path_is_the_plain_one_and_has_gradients() -> None:
    model, inputs = _model_and_inputs("mmd", 2, latent=16, blocks=[1, 1, 1, 1, 1])
    y = model(*inputs)
    y.square().mean().backward()
    layer = model.enc1.blocks[0].temporal.mixer
    assert layer.A_log.grad is not None and layer.conv_weight.grad is not None and layer.D.grad is not None
    with torch.no_grad(), network.fused_kernels(model, False):
        assert _rel(y.detach(), model(*inputs)) < 1e-6


@needs_kernel
@pytest.mark.parametrize("reverse_from", [0, 1, 2])
def test_conv_and_fused_scan_kernels_match_torch(reverse_from: int) -> None:
    from model.nn.ops.scan import selective_scan_reference

    G, B, L, E, N, R = 2, 3, 11, 40, 16, 4
    g = torch.Generator().manual_seed(0)
    xz = torch.randn(G, B, L, 2 * E, generator=g)
    w, bias = torch.randn(G * E, 1, 4, generator=g), torch.randn(G * E, generator=g)
    dbc = torch.randn(G, B, L, R + 2 * N, generator=g)
    Wdt, bdt = torch.randn(G, R, E, generator=g) * 0.5, torch.randn(G, 1, E, generator=g) - 1
    dt = torch.baddbmm(bdt, dbc[..., :R].reshape(G, B * L, R), Wdt).reshape(G, B, L, E)
    A = -torch.rand(G, E, N, generator=g) * 3
    D = torch.randn(G, E, generator=g)
    x = scan_cpu.conv_silu(xz, E, w, bias, reverse_from)
    y = scan_cpu.scan_fused(x, dbc, R, Wdt, bdt, A, D, xz, reverse_from)
    y2 = scan_cpu.scan_fused(x, dbc, R, Wdt, bdt, A, D, xz, reverse_from, side_by_side=True)
    for gi in range(G):
        rev = gi >= reverse_from
        f = (lambda t: t.flip(1)) if rev else (lambda t: t)  # noqa: E731  time-flip of (B, L, C)
        xs = f(xz[gi, ..., :E]).transpose(1, 2)
        conv = torch.nn.functional.conv1d(torch.nn.functional.pad(xs, (3, 0)), w[gi * E:(gi + 1) * E],
                                          bias[gi * E:(gi + 1) * E], groups=E)
        xc = f(torch.nn.functional.silu(conv).transpose(1, 2))
        assert _rel(x[gi], xc) < 1e-5
        delta = torch.nn.functional.softplus(dt[gi])
        ys = selective_scan_reference(f(xc), f(delta), A[gi], f(dbc[gi, ..., R:R + N]), f(dbc[gi, ..., R + N:]))
        ref = (f(ys) + D[gi] * xc) * torch.nn.functional.silu(xz[gi, ..., E:])
        assert _rel(y[gi], ref) < 1e-5
        assert torch.equal(y2[..., gi * E:(gi + 1) * E], y[gi])
    xb = scan_cpu.conv_silu(xz.bfloat16(), E, w, bias, reverse_from)
    yb = scan_cpu.scan_fused(xb, dbc.bfloat16(), R, Wdt, bdt, A, D, xz.bfloat16(), reverse_from)
    assert xb.dtype == yb.dtype == torch.bfloat16
    assert _rel(xb, x) < 2e-2 and _rel(yb, y) < 5e-2


def test_softplus_and_exp_of_the_kernel_are_accurate() -> None:
    """Through the fused scan with one channel and state: delta enters only via softplus and exp."""
    if not scan_cpu.available():
        pytest.skip("compiled scan kernel unavailable")
    v = torch.linspace(-30, 30, 601)
    L = v.numel()
    x = torch.ones(1, 1, L, 1)
    one, zero = torch.ones(1, 1, 1), torch.zeros(1, 1, 1)
    dbc = torch.zeros(1, 1, L, 3)  # dt_in, B, C
    dbc[..., 1] = 1.0  # B = 1, C = 0: y = D x * silu(z) -> checks the gate
    z = torch.zeros(1, 1, L, 2)
    z[..., 1] = v
    y = scan_cpu.scan_fused(x, dbc, 1, one, zero, -one, torch.ones(1, 1), z, 1)
    assert torch.allclose(y.flatten(), torch.nn.functional.silu(v), rtol=1e-5, atol=1e-6)
    # one step from h = 0 with C = 1, D = 0: y = softplus(dt) * x * B * silu(30) -> softplus itself
    dbc[..., 2] = 1.0
    dbc[..., 0] = v
    z[..., 1] = 30.0
    ys = [scan_cpu.scan_fused(x[..., i:i + 1, :], dbc[..., i:i + 1, :], 1, one, zero, -one, torch.zeros(1, 1),
                              z[..., i:i + 1, :], 1) for i in range(L)]
    got = torch.cat([t.flatten() for t in ys]) / 30.0
    assert torch.allclose(got, torch.nn.functional.softplus(v), rtol=2e-6, atol=1e-12)
