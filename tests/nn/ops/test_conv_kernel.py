"""The compiled training conv + SiLU (scan_cpu.conv_silu_train / KernelConvSiLU) equals the torch reference of
MambaLayer._forward_plain (permute, left pad K-1, depthwise F.conv1d, SiLU), forward and gradients, and a
MambaLayer trains the same with it as without it (fp32 and CPU bf16 autocast)."""

import pytest
import torch
import torch.nn.functional as F

from model.nn.ops import scan_cpu
from helpers import assert_same_training, mamba_layer_grads

pytestmark = pytest.mark.skipif(not scan_cpu.available(),
                                reason=f"compiled kernel unavailable: {scan_cpu.unavailable_reason()}")

# (G, B, L, E, K): full channel blocks (E % 32 == 0), partial ones (E = 40, 33, 7), L < K, G = 1 and 2, B = 1, K = 3
SHAPES = [(2, 2, 96, 128, 4), (2, 3, 17, 40, 4), (1, 1, 2, 7, 4), (2, 1, 3, 33, 4), (1, 2, 5, 16, 3), (2, 4, 48, 96, 4)]


def reference(xz, E, weight, bias):
    """The torch code of MambaLayer._forward_plain: (G, B, L, 2E) -> (G, B, L, E)."""
    G, B, L, _ = xz.shape
    x = xz[..., :E].permute(1, 0, 3, 2).reshape(B, G * E, L)
    x = F.conv1d(F.pad(x, (weight.shape[-1] - 1, 0)), weight, bias, groups=G * E)
    return F.silu(x).reshape(B, G, E, L).permute(1, 0, 3, 2)


def inputs(G, B, L, E, K, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    xz = torch.randn(G, B, L, 2 * E, generator=g, dtype=torch.float64)
    w = torch.randn(G * E, 1, K, generator=g, dtype=torch.float64) / K ** 0.5
    b = torch.randn(G * E, generator=g, dtype=torch.float64)
    gy = torch.randn(G, B, L, E, generator=g, dtype=torch.float64)
    return [t.to(dtype).requires_grad_() for t in (xz, w, b)], gy.to(dtype)


def rel(a, b):
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30)).item()


@pytest.mark.parametrize("shape", SHAPES)
def test_forward_and_gradients_match_the_reference(shape):
    E = shape[3]
    (xz, w, b), gy = inputs(*shape)
    y = scan_cpu.conv_silu_train(xz, E, w, b)
    g = torch.autograd.grad(y, (xz, w, b), gy)
    assert y.shape == shape[:4] and y.dtype == torch.float32 and y.is_contiguous()

    # against float64: float32 rounding
    ref64 = [t.detach().double().requires_grad_() for t in (xz, w, b)]
    y64 = reference(ref64[0], E, *ref64[1:])
    g64 = torch.autograd.grad(y64, ref64, gy.double())
    assert rel(y, y64) < 1e-6
    for name, a, c in zip(("xz", "weight", "bias"), g, g64):
        assert rel(a, c) < 1e-5, name
    assert g[0][..., E:].abs().max() == 0  # z's half gets no gradient from the conv

    # against torch autograd of the same reference in float32
    ref32 = [t.detach().requires_grad_() for t in (xz, w, b)]
    y32 = reference(ref32[0], E, *ref32[1:])
    g32 = torch.autograd.grad(y32, ref32, gy)
    torch.testing.assert_close(y, y32, rtol=1e-5, atol=1e-5 * y32.abs().max().item())
    for a, c in zip(g, g32):
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-5 * c.abs().max().item())


def test_any_row_layout_and_repeatable_bits():
    """The whole xz, its column slice, a contiguous x and a non-row-strided one (read through a copy) give
    the same values and gradients; twice the same bits."""
    G, B, L, E, K = 2, 3, 11, 40, 4
    (xz, w, b), gy = inputs(G, B, L, E, K)
    w2 = w.detach().reshape(G * E, K)
    x = xz.detach()[..., :E]
    srcs = [xz.detach(), x, x.contiguous(), x.transpose(0, 1).contiguous().transpose(0, 1)]  # last: (G, B) swapped
    results = []
    for src in srcs:
        src = src.requires_grad_()
        y = scan_cpu.KernelConvSiLU.apply(src, E, w2, b)
        (gs,) = torch.autograd.grad(y, src, gy)
        assert gs.shape == src.shape and not gs[..., E:].any()  # z's columns (if any) get no gradient
        results.append((y, gs[..., :E]))
    for y, gs in results[1:]:
        assert torch.equal(y, results[0][0]) and torch.equal(gs, results[0][1])
    g1 = torch.autograd.grad(scan_cpu.conv_silu_train(xz, E, w, b), (xz, w, b), gy)
    g2 = torch.autograd.grad(scan_cpu.conv_silu_train(xz, E, w, b), (xz, w, b), gy)
    assert all(torch.equal(a, c) for a, c in zip(g1, g2))  # weight/bias sums in a fixed order


def test_bf16_autocast_input_is_cast_to_float32():
    G, B, L, E, K = 2, 2, 24, 40, 4
    (xz, w, b), gy = inputs(G, B, L, E, K)
    xz16 = xz.detach().bfloat16().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert scan_cpu.conv_train_usable(xz16, w, b)
        y = scan_cpu.conv_silu_train(xz16, E, w, b)
    gx, gw, gb = torch.autograd.grad(y, (xz16, w, b), gy)
    assert y.dtype == torch.float32 and gx.dtype == torch.bfloat16 and gw.dtype == torch.float32
    # exactly the float32 kernel on the bf16-rounded input; the gradient to xz rounded to bf16
    ref = [xz16.detach().float().requires_grad_(), w.detach().requires_grad_(), b.detach().requires_grad_()]
    y_ref = scan_cpu.conv_silu_train(ref[0], E, *ref[1:])
    g_ref = torch.autograd.grad(y_ref, ref, gy)
    assert torch.equal(y, y_ref) and torch.equal(gw, g_ref[1]) and torch.equal(gb, g_ref[2])
    assert torch.equal(gx, g_ref[0].bfloat16())
    # and the float32 torch reference of that input
    assert rel(y, reference(ref[0], E, *ref[1:])) < 1e-5
    assert not scan_cpu.conv_train_usable(xz16, w, b)  # bf16 outside autocast: the torch path


def _layer_grads(G, monkeypatch, kernel: bool, bf16: bool = False, scan_path: str = "auto"):
    return mamba_layer_grads(monkeypatch, "conv_silu_train", "conv_train_usable", kernel, G=G, bf16=bf16,
                             scan_path=scan_path)


@pytest.mark.parametrize("G", [1, 2])
def test_mamba_layer_trains_the_same_with_and_without_the_kernel(G, monkeypatch):
    with_kernel, without = _layer_grads(G, monkeypatch, kernel=True), _layer_grads(G, monkeypatch, kernel=False)
    assert with_kernel[2] and not without[2]
    assert_same_training(with_kernel, without)


def test_mamba_layer_bf16_autocast_matches_loosely(monkeypatch):
    y_k, g_k, used = _layer_grads(2, monkeypatch, kernel=True, bf16=True)
    y_t, g_t, _ = _layer_grads(2, monkeypatch, kernel=False, bf16=True)
    y_32, g_32, _ = _layer_grads(2, monkeypatch, kernel=False)
    assert used
    assert rel(y_k, y_t) < 2e-2 and rel(y_k, y_32) < 2e-2
    for name in g_t:
        cos = F.cosine_similarity(g_k[name].flatten().float(), g_32[name].flatten(), dim=0)
        assert cos > 0.999, (name, float(cos))


@pytest.mark.parametrize("scan_path", ["torch", "reference"])
def test_torch_scan_paths_keep_the_torch_conv(scan_path, monkeypatch):
    _, _, used = _layer_grads(2, monkeypatch, kernel=True, scan_path=scan_path)
    assert not used
