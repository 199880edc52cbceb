"""The selective scan of Mamba (S6), behind one function with three paths.

    h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * x_t        (per channel e and state n)
    y_t = <C_t, h_t> + D * x_t

Shapes (batch-first, time-major inside a sample, the layout our linear layers produce):
    x, delta : (B, L, E)      A : (E, N) or (B, E, N)   (per-sample A lets the two directions of a
    Bm, Cm   : (B, L, N)      D : (E,) or (B, E)          bidirectional module share one call)
    returns y: (B, L, E)

Paths:
- "reference": a plain per-step loop under autograd. Slow; kept as the ground truth for tests.
- "kernel" (CPU default): scan_kernel.c compiled at first use (model/scan_cpu.py): the state of a
  block of channels stays in cache for the whole sequence; analytic reverse-scan backward.
- "torch": pure torch on any device: one fused multiply-add per step with no autograd graph, the
  exp and the products with B and C as a few large batched ops, analytic reverse-scan backward in a
  custom autograd.Function. The fallback where no C compiler exists (e.g. a user's Blender).
- "cuda": the mamba_ssm kernel, used only when it is installed and the tensors are on a GPU.
"fast" picks "kernel" when it is usable for the tensors, else "torch".
"""
from __future__ import annotations

import importlib.util
from functools import lru_cache

import torch

from . import scan_cpu

Tensor = torch.Tensor

PATHS = ("reference", "torch", "kernel", "cuda")


def selective_scan(x: Tensor, delta: Tensor, A: Tensor, Bm: Tensor, Cm: Tensor, D: Tensor | None = None,
                   path: str = "auto") -> Tensor:
    """Run the S6 scan; ``path`` is one of PATHS, "fast" or "auto" (cuda kernel when usable, else fast)."""
    if path == "auto":
        path = "cuda" if (x.is_cuda and mamba_ssm_available()) else "fast"
    if path == "fast":
        if x.device.type == "cpu" and x.dtype != torch.float32:  # bf16 autocast: the scan itself stays fp32
            y = selective_scan(*(t.float() for t in (x, delta, A, Bm, Cm)), D=None if D is None else D.float(),
                               path="fast")
            return y.to(x.dtype)
        path = "kernel" if scan_cpu.usable_for(x, A) else "torch"
    if path == "kernel":
        y = scan_cpu.KernelScan.apply(x, delta, _per_sample(A, x.shape[0]), Bm, Cm)
    elif path == "torch":
        y = _TorchScan.apply(x, delta, _per_sample(A, x.shape[0]), Bm, Cm)
    elif path == "reference":
        y = selective_scan_reference(x, delta, A, Bm, Cm)
    elif path == "cuda":
        y = _cuda_scan(x, delta, A, Bm, Cm)
    else:
        raise ValueError(f"unknown scan path {path!r}; choose from {PATHS} or 'auto'")
    if D is not None:
        y = y + x * (D if D.dim() == 1 else D.unsqueeze(1))
    return y


def _per_sample(A: Tensor, batch: int) -> Tensor:
    return A.unsqueeze(0).expand(batch, *A.shape) if A.dim() == 2 else A


def selective_scan_reference(x: Tensor, delta: Tensor, A: Tensor, Bm: Tensor, Cm: Tensor) -> Tensor:
    """Sequential definition, one step at a time (no D term)."""
    A = _per_sample(A, x.shape[0])                       # (B, E, N)
    h = x.new_zeros(x.shape[0], x.shape[2], A.shape[-1])  # (B, E, N)
    ys = []
    for t in range(x.shape[1]):
        d = delta[:, t].unsqueeze(-1)                     # (B, E, 1)
        h = torch.exp(d * A) * h + d * x[:, t].unsqueeze(-1) * Bm[:, t].unsqueeze(1)
        ys.append((h * Cm[:, t].unsqueeze(1)).sum(-1))
    return torch.stack(ys, dim=1)


class _TorchScan(torch.autograd.Function):
    """Forward recurrence and analytic reverse-scan backward, both without a per-step graph."""

    @staticmethod
    def forward(ctx, x: Tensor, delta: Tensor, A: Tensor, Bm: Tensor, Cm: Tensor) -> Tensor:
        # time-major copies so each step touches one contiguous (B, E, N) block
        dt = delta.transpose(0, 1)                               # (L, B, E)
        dA = torch.exp(dt.unsqueeze(-1) * A.unsqueeze(0))        # (L, B, E, N)
        dBx = (dt * x.transpose(0, 1)).unsqueeze(-1) * Bm.transpose(0, 1).unsqueeze(2)  # (L, B, E, N)
        hs = _recurrence(dA, dBx)                                # (L, B, E, N)
        C = Cm.transpose(0, 1)                                   # (L, B, N)
        y = torch.matmul(hs, C.unsqueeze(-1)).squeeze(-1)        # (L, B, E)
        ctx.save_for_backward(x, delta, A, Bm, C, dA, hs)
        return y.transpose(0, 1)

    @staticmethod
    def backward(ctx, gy: Tensor):
        x, delta, A, Bm, C, dA, hs = ctx.saved_tensors
        gy = gy.transpose(0, 1)                                  # (L, B, E)
        gC = torch.matmul(gy.unsqueeze(-2), hs).squeeze(-2)      # (L, B, N)
        # dh_t = gy_t C_t + dA_{t+1} dh_{t+1}, run backwards in time
        gh = _recurrence(dA, gy.unsqueeze(-1) * C.unsqueeze(-2), reverse=True)  # (L, B, E, N)
        # through h_t = dA_t h_{t-1} + dBx_t
        h_prev = torch.cat([torch.zeros_like(hs[:1]), hs[:-1]], dim=0)
        g_ddA = gh * h_prev * dA                                 # d/d(delta*A) of exp
        dt = delta.transpose(0, 1)
        xt = x.transpose(0, 1)
        Bt = Bm.transpose(0, 1)
        ghB = torch.matmul(gh, Bt.unsqueeze(-1)).squeeze(-1)     # (L, B, E) = sum_n gh * B
        g_delta = (g_ddA * A.unsqueeze(0)).sum(-1) + ghB * xt
        g_x = ghB * dt
        g_A = (g_ddA * dt.unsqueeze(-1)).sum(0)                  # (B, E, N)
        g_B = torch.matmul((dt * xt).unsqueeze(-2), gh).squeeze(-2)  # (L, B, N)
        return (g_x.transpose(0, 1), g_delta.transpose(0, 1), g_A, g_B.transpose(0, 1), gC.transpose(0, 1))


def _recurrence(a: Tensor, b: Tensor, reverse: bool = False) -> Tensor:
    """h_t = a_t * h_{t-1} + b_t over dim 0 (or h_t = a_{t+1} * h_{t+1} + b_t when reverse)."""
    h = torch.empty_like(b)
    L = b.shape[0]
    if not reverse:
        h[0] = b[0]
        for t in range(1, L):
            torch.addcmul(b[t], a[t], h[t - 1], out=h[t])
    else:
        h[L - 1] = b[L - 1]
        for t in range(L - 2, -1, -1):
            torch.addcmul(b[t], a[t + 1], h[t + 1], out=h[t])
    return h


@lru_cache(maxsize=1)
def mamba_ssm_available() -> bool:
    """True when the mamba_ssm CUDA kernels can be imported (never imported on CPU-only runs)."""
    if not torch.cuda.is_available() or importlib.util.find_spec("mamba_ssm") is None:
        return False
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn  # noqa: F401
    except Exception:  # a broken build is the same as no build
        return False
    return True


def _cuda_scan(x: Tensor, delta: Tensor, A: Tensor, Bm: Tensor, Cm: Tensor) -> Tensor:
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn

    def one(xs, ds, a, bs, cs):
        y = selective_scan_fn(xs.transpose(1, 2).contiguous(), ds.transpose(1, 2).contiguous(), a.contiguous(),
                              bs.transpose(1, 2).contiguous(), cs.transpose(1, 2).contiguous())
        return y.transpose(1, 2)

    if A.dim() == 2:
        return one(x, delta, A, Bm, Cm)
    # per-sample A (fused directions): the kernel takes one A, so run each distinct block
    groups = _constant_runs(A)
    return torch.cat([one(x[s:e], delta[s:e], A[s], Bm[s:e], Cm[s:e]) for s, e in groups], dim=0)


def _constant_runs(A: Tensor) -> list[tuple[int, int]]:
    runs, start = [], 0
    for i in range(1, A.shape[0] + 1):
        if i == A.shape[0] or not torch.equal(A[i], A[start]):
            runs.append((start, i))
            start = i
    return runs
