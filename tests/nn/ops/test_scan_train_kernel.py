"""The fused training scan (scan_cpu.scan_train / KernelMambaScan) against the unfused torch ops."""
from __future__ import annotations


import pytest
import torch
import torch.nn.functional as F

from model.nn import network
from model.nn.ops import scan_cpu
from helpers import assert_same_training, mamba_layer_grads
from model.nn.ops.scan import selective_scan

pytestmark = pytest.mark.skipif(not scan_cpu.available(), reason="no C compiler for the CPU kernel")

# (G, B, L, E, N, R): partial channel blocks (E = 40, 48), a state size that is not 16, several R
SHAPES = [(2, 3, 11, 40, 5, 3), (2, 2, 20, 64, 16, 4), (1, 2, 7, 32, 16, 8), (2, 1, 5, 48, 17, 1)]
NAMES = ("x", "dbc", "W", "dtb", "A", "D", "xz")


def inputs(G, B, L, E, N, R, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(G, B, L, E, generator=g)
    dbc = torch.randn(G, B, L, R + 2 * N, generator=g)
    W = torch.randn(G, R, E, generator=g) * 0.5
    dtb = torch.randn(G, 1, E, generator=g) - 1
    A = -torch.rand(G, E, N, generator=g) * 3
    D = torch.randn(G, E, generator=g)
    xz = torch.randn(G, B, L, 2 * E, generator=g)
    return [t.requires_grad_() for t in (x, dbc, W, dtb, A, D, xz)]


def reference(x, dbc, R, W, dtb, A, D, xz):
    """The unfused training path of MambaLayer: dt_proj, softplus, scan (reference loop), D skip, gate."""
    G, B, L, E = x.shape
    N = A.shape[-1]
    dt, Bm, Cm = dbc.float().split([R, N, N], dim=-1)
    delta = F.softplus(torch.baddbmm(dtb, dt.reshape(G, B * L, R), W)).reshape(G, B, L, E)
    y = selective_scan(x.reshape(G * B, L, E), delta.reshape(G * B, L, E),
                       A.unsqueeze(1).expand(G, B, E, N).reshape(G * B, E, N),
                       Bm.reshape(G * B, L, N), Cm.reshape(G * B, L, N),
                       D.unsqueeze(1).expand(G, B, E).reshape(G * B, E), path="reference").reshape(G, B, L, E)
    return y * F.silu(xz[..., E:].float())


def rel(a, b):
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


@pytest.mark.parametrize("shape", SHAPES)
def test_forward_and_every_gradient_match_the_reference(shape):
    G, B, L, E, N, R = shape
    ins = inputs(*shape)
    gy = torch.randn(G, B, L, E, generator=torch.Generator().manual_seed(9))
    y = scan_cpu.scan_train(ins[0], ins[1], R, *ins[2:])
    y_ref = reference(ins[0], ins[1], R, *ins[2:])
    assert y.dtype == torch.float32 and y.shape == (G, B, L, E)
    assert rel(y, y_ref) < 1e-5
    grads = torch.autograd.grad(y, ins, gy)
    grads_ref = torch.autograd.grad(y_ref, ins, gy)
    for name, g, r in zip(NAMES, grads, grads_ref):
        assert g.shape == r.shape, name
        assert rel(g, r) < 1e-5, (name, rel(g, r))
    # z's gradient is the second half of xz's; the first half (the conv's input) gets nothing from here
    assert torch.count_nonzero(grads[-1][..., :E]) == 0


def test_bits_do_not_depend_on_the_thread_count():
    shape = (2, 3, 9, 64, 16, 4)
    ins = inputs(*shape)
    gy = torch.randn(*shape[:4], generator=torch.Generator().manual_seed(2))
    out = []
    prev = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            y = scan_cpu.scan_train(ins[0], ins[1], shape[-1], *ins[2:])
            out.append((y.detach(), torch.autograd.grad(y, ins, gy)))
    finally:
        torch.set_num_threads(prev)
    assert torch.equal(out[0][0], out[1][0])
    for a, b in zip(out[0][1], out[1][1]):
        assert torch.equal(a, b)


def test_bf16_autocast_inputs_are_read_as_bf16_and_stay_close():
    shape = G, B, L, E, N, R = (2, 2, 12, 64, 16, 4)
    ins = inputs(*shape)
    gy = torch.randn(G, B, L, E, generator=torch.Generator().manual_seed(3))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        dbc16, xz16 = ins[1].bfloat16(), ins[6].bfloat16()
        assert scan_cpu.scan_train_usable(ins[0], dbc16, xz16, R, N)
        y = scan_cpu.scan_train(ins[0], dbc16, R, ins[2], ins[3], ins[4], ins[5], xz16)
    ref = reference(ins[0], ins[1], R, *ins[2:])
    assert y.dtype == torch.bfloat16 and rel(y, ref) < 1e-2  # y as out_proj's bf16 matmul reads it
    gy = gy.bfloat16()  # and its gradient as that matmul's backward gives it
    g = torch.autograd.grad(y, ins, gy)
    g_ref = torch.autograd.grad(ref, ins, gy.float())
    for name, a, b in zip(NAMES, g, g_ref):
        assert a.dtype == torch.float32
        assert F.cosine_similarity(a.flatten(), b.flatten(), dim=0) > 0.9999, name
    # bf16 outside autocast is not taken (the torch path handles it)
    assert not scan_cpu.scan_train_usable(ins[0], ins[1].bfloat16(), ins[6].bfloat16(), R, N)


def _layer(G, monkeypatch, fused: bool, bf16: bool = False):
    return mamba_layer_grads(monkeypatch, "scan_train", "scan_train_usable", fused, G=G, d_model=40, d_state=16,
                             bf16=bf16)


@pytest.mark.parametrize("G", [1, 2])
def test_mamba_layer_trains_the_same_with_and_without_the_fused_scan(G, monkeypatch):
    fused, unfused = _layer(G, monkeypatch, fused=True), _layer(G, monkeypatch, fused=False)
    assert fused[2] and not unfused[2]
    assert_same_training(fused, unfused)


def test_mamba_layer_under_bf16_autocast_uses_it(monkeypatch):
    y_f, g_f, used = _layer(2, monkeypatch, fused=True, bf16=True)
    y_32, g_32, _ = _layer(2, monkeypatch, fused=False)
    assert used and rel(y_f, y_32) < 2e-2
    for name in g_32:
        assert F.cosine_similarity(g_f[name].flatten().float(), g_32[name].flatten(), dim=0) > 0.999, name


@pytest.mark.parametrize("scan_path", ["torch", "reference"])
def test_torch_scan_paths_do_not_use_it(scan_path, monkeypatch):
    calls = []
    real = scan_cpu.scan_train
    monkeypatch.setattr(scan_cpu, "scan_train", lambda *a: calls.append(1) or real(*a))
    layer = network.MambaLayer(16, 2, d_state=4, scan_path=scan_path)
    layer(torch.randn(2, 1, 6, 16, requires_grad=True)).sum().backward()
    assert not calls
