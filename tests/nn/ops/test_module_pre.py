"""The training pre-norm of a Mamba module (scan_cpu.module_pre_train / KernelModulePre) against the torch
ops of MambaModule.forward: (h + r) + e_g, the groups' RMSNorms, direction 1 flipped, the new residual."""
from __future__ import annotations

import contextlib

import pytest
import torch

from model.nn import network
from model.nn.ops import scan_cpu

pytestmark = pytest.mark.skipif(not scan_cpu.available(), reason="no C compiler for the CPU kernel")


def module_grads(monkeypatch, kernel: bool, *, bf16: bool = False, G: int = 2, with_r: bool = True,
                 channel_major: bool = False, scan_path: str = "auto"):
    """One MambaModule forward + backward on fixed inputs: (y, r_new, gradients by name, kernel used)."""
    torch.manual_seed(0)
    cfg = network.named_config("mmd_tiny", bidirectional=G == 2, scan_path=scan_path)
    mod = network.MambaModule(24, 8, G, cfg)
    gen = torch.Generator().manual_seed(1)
    shape = (2, 24, 13) if channel_major else (2, 13, 24)
    h, r = (torch.randn(*shape, generator=gen).requires_grad_() for _ in range(2))
    emb = torch.randn(2, 1, 8, generator=gen).requires_grad_()
    view = (lambda t: t.transpose(1, 2)) if channel_major else (lambda t: t)  # the spatial modules' views
    calls = []
    real = scan_cpu.module_pre_train
    monkeypatch.setattr(scan_cpu, "module_pre_train", lambda *a: calls.append(1) or real(*a))
    if not kernel:
        monkeypatch.setattr(scan_cpu, "module_pre_usable", lambda *a: False)
    with torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext():
        y, r_new = mod(view(h), view(r) if with_r else None, emb)
    ((y.float() ** 2).mean() + (0.3 * r_new.float()).sin().mean()).backward()
    monkeypatch.undo()
    grads = {"h": h.grad, "emb": emb.grad, **{n: p.grad for n, p in mod.named_parameters()}}
    if with_r:
        grads["r"] = r.grad
    return y.detach().float(), r_new.detach().float(), grads, bool(calls)


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("G", [1, 2])
@pytest.mark.parametrize("with_r", [True, False])
@pytest.mark.parametrize("channel_major", [False, True])
def test_kernel_trains_as_the_torch_ops(bf16, G, with_r, channel_major, monkeypatch):
    y, r, g, used = module_grads(monkeypatch, True, bf16=bf16, G=G, with_r=with_r, channel_major=channel_major)
    y_t, r_t, g_t, used_t = module_grads(monkeypatch, False, bf16=bf16, G=G, with_r=with_r,
                                         channel_major=channel_major)
    assert used and not used_t
    torch.testing.assert_close(y, y_t, rtol=1e-5, atol=1e-5 * y_t.abs().max().item())
    torch.testing.assert_close(r, r_t, rtol=1e-5, atol=1e-6 * r_t.abs().max().item())
    for name, want in g_t.items():
        torch.testing.assert_close(g[name].float(), want.float(), rtol=1e-4, atol=1e-5 * want.abs().max().item(),
                                   msg=lambda m, n=name: f"{n}: {m}")


@pytest.mark.parametrize("scan_path", ["torch", "reference"])
def test_torch_scan_paths_keep_the_torch_ops(scan_path, monkeypatch):
    assert not module_grads(monkeypatch, True, scan_path=scan_path)[3]


def test_the_unfused_reference_keeps_the_torch_ops(monkeypatch):
    calls = []
    real = scan_cpu.module_pre_train
    monkeypatch.setattr(scan_cpu, "module_pre_train", lambda *a: calls.append(1) or real(*a))
    mod = network.MambaModule(16, 8, 2, network.named_config("mmd_tiny"))
    with network.fused_kernels(mod, False):
        y, r = mod(torch.randn(1, 6, 16, requires_grad=True), None, torch.randn(1, 1, 8))
    (y.sum() + r.sum()).backward()
    assert not calls
