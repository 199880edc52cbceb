"""The one-node training mixer (scan_cpu.mamba_inner_train / KernelMambaInner): the same bits as the conv
kernel, x_proj and the fused scan through autograd, and the torch ops' values."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from model.nn import network
from model.nn.ops import scan_cpu
from helpers import assert_same_training, mamba_layer_grads

pytestmark = pytest.mark.skipif(not scan_cpu.available(), reason="no C compiler for the CPU kernel")


def _inner(G, monkeypatch, use: bool, bf16: bool = False, d_model: int = 40, d_state: int = 16):
    return mamba_layer_grads(monkeypatch, "mamba_inner_train", "inner_train_usable", use, G=G, d_model=d_model,
                             d_state=d_state, bf16=bf16)


def _pieces(G, monkeypatch, bf16: bool = False, d_model: int = 40, d_state: int = 16):
    """The layer through KernelConvSiLU -> x_proj -> KernelMambaScan (the inner node refused)."""
    return mamba_layer_grads(monkeypatch, "scan_train", "scan_train_usable", True, G=G, d_model=d_model,
                             d_state=d_state, bf16=bf16)


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("G, d_model, d_state", [(1, 40, 16), (2, 40, 16), (2, 24, 5)])
def test_one_node_is_the_kernels_through_autograd(G, d_model, d_state, bf16, monkeypatch):
    """Bit for bit in float32; with bf16 autocast to float rounding (the conv reads the bf16 xz itself
    instead of a float32 copy, so its sums may round differently)."""
    inner = _inner(G, monkeypatch, True, bf16, d_model, d_state)
    pieces = _pieces(G, monkeypatch, bf16, d_model, d_state)
    assert inner[2] and pieces[2]
    if bf16:
        assert_same_training(inner, pieces)
        return
    assert torch.equal(inner[0], pieces[0])
    for name, g in pieces[1].items():
        assert torch.equal(inner[1][name], g), name


@pytest.mark.parametrize("G", [1, 2])
def test_one_node_trains_as_the_torch_ops(G, monkeypatch):
    inner = _inner(G, monkeypatch, True)
    torch_ops = mamba_layer_grads(monkeypatch, "mamba_inner_train", "inner_train_usable", False, G=G, d_model=40,
                                  d_state=16)
    assert inner[2] and not torch_ops[2]
    assert_same_training(inner, torch_ops)


def test_bf16_autocast_stays_close_to_float32(monkeypatch):
    y, grads, used = _inner(2, monkeypatch, True, bf16=True)
    y_32, g_32, _ = _inner(2, monkeypatch, True)
    assert used and float((y - y_32).norm() / y_32.norm()) < 2e-2
    for name in g_32:
        assert F.cosine_similarity(grads[name].flatten().float(), g_32[name].flatten(), dim=0) > 0.999, name


@pytest.mark.parametrize("scan_path, fused", [("torch", True), ("reference", True), ("auto", False)])
def test_torch_scan_paths_and_the_unfused_reference_do_not_use_it(scan_path, fused, monkeypatch):
    calls = []
    real = scan_cpu.mamba_inner_train
    monkeypatch.setattr(scan_cpu, "mamba_inner_train", lambda *a: calls.append(1) or real(*a))
    layer = network.MambaLayer(16, 2, d_state=4, scan_path=scan_path, fused=fused)
    layer(torch.randn(2, 1, 6, 16, requires_grad=True)).sum().backward()
    assert not calls
