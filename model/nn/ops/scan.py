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
- "torch": pure torch on any device, no per-step autograd graph, analytic reverse-scan backward in a
  custom autograd.Function. CPU forward: time in cache-sized chunks, per chunk the exp and the
  products with B and C as one op each and one in-place multiply-add per step (_scan_time_chunks);
  elsewhere, and in the backward, whole-sequence tensors with the recurrence in about 2 sqrt(L) ops
  (_chunked_scan). The fallback where no C compiler exists (e.g. a user's Blender on Windows).
- "cuda": the mamba_ssm kernel, used only when it is installed and the tensors are on a GPU.
"fast" picks "kernel" when it is usable for the tensors, else "torch".
"""
from __future__ import annotations

import functools
import importlib.util
import math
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
        if x.device.type == "cpu" and any(t.dtype != torch.float32 for t in (x, delta, Bm, Cm)):
            # bf16 autocast: the scan itself stays fp32 (delta / B / C can be bf16 while x is fp32)
            y = selective_scan(*(t.float() for t in (x, delta, A, Bm, Cm)), D=None if D is None else D.float(),
                               path="fast")
            return y.to(x.dtype)
        path = "kernel" if scan_cpu.usable_for(x, A) else "torch"
    if path == "kernel":
        y = scan_cpu.KernelScan.apply(x, delta, _per_sample(A, x.shape[0]), Bm, Cm)
    elif path == "torch":
        # in float32 with autocast off on any device (under bf16 autocast delta / B / C arrive in bf16, and the
        # matmuls inside would drop to bf16), as the compiled kernels do; autograd casts the gradients back
        ins = [x, delta, _per_sample(A, x.shape[0]), Bm, Cm]
        dt = functools.reduce(torch.promote_types, [t.dtype for t in ins], torch.float32)  # float32 or wider
        ins = [t.to(dt) for t in ins]
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in ins)
        with torch.autocast(x.device.type, enabled=False):
            y = _TorchScan.apply(*ins, grad).to(x.dtype)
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
    """Forward recurrence and analytic reverse-scan backward, both chunked in time without a per-step graph."""

    @staticmethod
    def forward(ctx, x: Tensor, delta: Tensor, A: Tensor, Bm: Tensor, Cm: Tensor, keep: bool) -> Tensor:
        """keep: autograd will call backward (the states are kept for it; not under no_grad)."""
        if x.device.type == "cpu":
            y, hs = _scan_time_chunks(x, delta, A, Bm, Cm, keep_states=keep)
        else:
            dA = torch.exp(delta.unsqueeze(-1) * A.unsqueeze(1))              # (B, L, E, N)
            dBx = (delta * x).unsqueeze(-1) * Bm.unsqueeze(2)                 # (B, L, E, N)
            hs = _chunked_scan(dA, dBx)                                       # (B, L, E, N), overwrites dBx
            y = torch.matmul(hs, Cm.unsqueeze(-1)).squeeze(-1)                # (B, L, E) = sum_n h C
        if keep:
            ctx.save_for_backward(x, delta, A, Bm, Cm, hs)
        return y

    @staticmethod
    def backward(ctx, gy: Tensor):
        x, delta, A, Bm, Cm, hs = ctx.saved_tensors
        gy = gy.contiguous()
        gC = torch.matmul(gy.unsqueeze(-2), hs).squeeze(-2)                   # (B, L, N)
        # dh_t = gy_t C_t + dA_{t+1} dh_{t+1}: a forward scan over the time-flipped sequence, built from
        # flipped (B, L, E) inputs so only the result is flipped at full (B, L, E, N) size
        d_next = torch.cat([delta[:, 1:], torch.zeros_like(delta[:, :1])], dim=1).flip(1)  # delta_{t+1}, flipped
        a_rev = torch.exp(d_next.unsqueeze(-1) * A.unsqueeze(1))
        a_rev[:, 0] = 0.0                                                     # nothing after the last step
        b_rev = gy.flip(1).unsqueeze(-1) * Cm.flip(1).unsqueeze(2)
        gh = _chunked_scan(a_rev, b_rev).flip(1)                              # (B, L, E, N)
        dA = torch.exp(delta.unsqueeze(-1) * A.unsqueeze(1))
        # through h_t = dA_t h_{t-1} + dBx_t; d/d(delta*A) of exp is gh * h_{t-1} * dA
        g_ddA = dA.mul_(gh)
        g_ddA[:, 1:].mul_(hs[:, :-1])
        g_ddA[:, 0] = 0.0
        ghB = torch.matmul(gh, Bm.unsqueeze(-1)).squeeze(-1)                 # (B, L, E) = sum_n gh B
        g_delta = (g_ddA * A.unsqueeze(1)).sum(-1) + ghB * x                 # A is per sample (B, E, N)
        g_x = ghB * delta
        g_A = torch.einsum("ble,blen->ben", delta, g_ddA)                     # (B, E, N)
        g_B = torch.matmul((delta * x).unsqueeze(-2), gh).squeeze(-2)         # (B, L, N)
        return g_x, g_delta, g_A, g_B, gC, None


# The CPU forward walks time in chunks whose (B, K, E, N) tensors hold about this many values
# (512 KB, cache-resident): per chunk the decays exp(delta A) and the inputs delta x B are computed in
# one op each and y = <h, C> in one matmul; inside it one in-place multiply-add per step.
CHUNK_VALUES = 1 << 17


def _scan_time_chunks(x: Tensor, delta: Tensor, A: Tensor, Bm: Tensor, Cm: Tensor,
                   keep_states: bool) -> tuple[Tensor, Tensor | None]:
    """The recurrence in cache-sized time chunks, one multiply-add per step (no graph).

    Returns y (B, L, E) and, with keep_states, every state (B, L, E, N) for the backward.
    """
    B, L, E = x.shape
    N = A.shape[-1]
    K = max(1, min(L, CHUNK_VALUES // max(1, B * E * N)))
    dx = delta * x
    y = torch.empty(B, L, E, dtype=x.dtype, device=x.device)
    hs = torch.empty(B, L, E, N, dtype=x.dtype, device=x.device) if keep_states else None
    buf = None if keep_states else torch.empty(B, K, E, N, dtype=x.dtype, device=x.device)
    a = torch.empty(B, K, E, N, dtype=x.dtype, device=x.device)
    At = A.unsqueeze(1)                                    # (B, 1, E, N)
    carry = None
    for t0 in range(0, L, K):
        k = min(K, L - t0)
        h = hs[:, t0:t0 + k] if hs is not None else buf[:, :k]
        ak = a[:, :k]
        torch.mul(delta[:, t0:t0 + k].unsqueeze(-1), At, out=ak)
        ak.exp_()
        torch.mul(dx[:, t0:t0 + k].unsqueeze(-1), Bm[:, t0:t0 + k].unsqueeze(2), out=h)  # inputs first
        if carry is not None:
            h[:, 0].addcmul_(ak[:, 0], carry)
        for j in range(1, k):
            h[:, j].addcmul_(ak[:, j], h[:, j - 1])
        y[:, t0:t0 + k] = torch.matmul(h, Cm[:, t0:t0 + k].unsqueeze(-1)).squeeze(-1)
        carry = h[:, k - 1] if hs is not None else h[:, k - 1].clone()
    return y, hs


def _chunked_scan(a: Tensor, b: Tensor, chunk: int | None = None) -> Tensor:
    """h_t = a_t * h_{t-1} + b_t along dim 1 of (B, L, ...) tensors (h_{-1} = 0), in b's memory.

    Time is cut into chunks of K ~ sqrt(L) steps: a K-step recurrence runs in all chunks at once, a
    second one carries each chunk's last state into the next, and one broadcast multiply-add adds the
    carried state times the chunk's running product of a. About 2 sqrt(L) small ops instead of L.
    """
    B, L = b.shape[:2]
    K = chunk or max(1, math.isqrt(L - 1) + 1 if L > 1 else 1)
    nC = -(-L // K)
    if nC * K != L:  # pad with a = 1, b = 0 (the state passes through unchanged)
        pad = nC * K - L
        a = torch.cat([a, a.new_ones((B, pad) + a.shape[2:])], dim=1)
        b = torch.cat([b, b.new_zeros((B, pad) + b.shape[2:])], dim=1)
    a = a.contiguous()
    b = b.contiguous()
    av = a.view(B, nC, K, *a.shape[2:])
    h = b.view(B, nC, K, *b.shape[2:])
    for k in range(1, K):                         # local recurrences, every chunk at once
        h[:, :, k].addcmul_(av[:, :, k], h[:, :, k - 1])
    if nC > 1:
        P = torch.cumprod(av, dim=2)              # product of a from the chunk's start to k
        carry = h[:, :, K - 1].clone()            # (B, nC, ...) last local state of each chunk
        for j in range(1, nC):                    # true last state of chunk j
            carry[:, j].addcmul_(P[:, j, K - 1], carry[:, j - 1])
        h[:, 1:].addcmul_(P[:, 1:], carry[:, :-1].unsqueeze(2))
    out = h.view(B, nC * K, *b.shape[2:])
    return out[:, :L] if nC * K != L else out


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
