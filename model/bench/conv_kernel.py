"""Training conv + SiLU kernel vs the torch reference, side by side in one process, 1 thread, interleaved.

Run: OMP_NUM_THREADS=1 python -m model.bench.conv_kernel [steps] [conv_reps]
(1) seconds per model.train.loop.train_step, mmd_small, batch 32, random x0 (32, 96, 132) and sparse
    (32, 96, 54), fp32, no FK aux: kernel on vs off (off = scan_cpu.conv_train_usable patched to False,
    so _forward_plain runs its torch code); the order of the two alternates every repeat.
(2) the conv + SiLU alone, forward + backward (gradients to xz, weight, bias), at mmd_small's stage-1
    temporal (G 2, B 32, L 96, E 128) and spatial (L 64, E 192) shapes.
Ratios are torch / kernel of medians (the machine is loaded: absolute times mean little).
"""
import contextlib
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F

from ..nn.diffusion import Diffusion
from ..nn.network import build_denoiser, named_config
from ..nn.ops import scan_cpu
from ..train.loop import train_step

torch.set_num_threads(1)
assert os.environ.get("OMP_NUM_THREADS") == "1", "run with OMP_NUM_THREADS=1"
assert scan_cpu.available(), scan_cpu.unavailable_reason()
STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 20
CONV_REPS = int(sys.argv[2]) if len(sys.argv) > 2 else 15
_usable = scan_cpu.conv_train_usable


@contextlib.contextmanager
def kernel(on: bool):
    scan_cpu.conv_train_usable = _usable if on else (lambda *a: False)
    try:
        yield
    finally:
        scan_cpu.conv_train_usable = _usable


def train_bench():
    cfg = named_config("mmd_small")
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(32, cfg.window, 132, generator=g)
    sparse = torch.randn(32, cfg.window, 54, generator=g)
    diffusion = Diffusion()
    runs = {}
    for mode in ("kernel", "torch"):
        torch.manual_seed(0)
        model = build_denoiser(cfg).train()
        runs[mode] = (model, torch.optim.AdamW(model.parameters(), lr=1e-4))
    walls = {m: [] for m in runs}
    losses = {m: [] for m in runs}
    for i in range(1 + STEPS):  # step 0: warm-up
        order = ("kernel", "torch") if i % 2 == 0 else ("torch", "kernel")
        for mode in order:
            model, opt = runs[mode]
            with kernel(mode == "kernel"):
                t0 = time.perf_counter()
                lv = train_step(model, opt, diffusion, x0, sparse, torch.Generator().manual_seed(i))
                dt = time.perf_counter() - t0
            losses[mode].append(lv)
            if i:
                walls[mode].append(dt)
    k, t = statistics.median(walls["kernel"]), statistics.median(walls["torch"])
    print(f"train_step mmd_small batch 32, {STEPS} interleaved steps: kernel {k:.3f} s, torch {t:.3f} s, "
          f"torch/kernel {t / k:.3f} (step time -{100 * (1 - k / t):.1f} %)")
    pairs = sorted(a / b for a, b in zip(walls["torch"], walls["kernel"]))
    print(f"  paired torch/kernel per repeat: median {statistics.median(pairs):.3f}, "
          f"quartiles {pairs[len(pairs) // 4]:.3f} .. {pairs[(3 * len(pairs)) // 4]:.3f}")
    print("  per-step kernel:", " ".join(f"{v:.3f}" for v in walls["kernel"]))
    print("  per-step torch: ", " ".join(f"{v:.3f}" for v in walls["torch"]))
    print("  losses kernel:", " ".join(f"{v:.5f}" for v in losses["kernel"]))
    print("  losses torch: ", " ".join(f"{v:.5f}" for v in losses["torch"]))


def reference(xz, E, weight, bias):  # MambaLayer._forward_plain's torch code
    G, B, L, _ = xz.shape
    x = xz[..., :E].permute(1, 0, 3, 2).reshape(B, G * E, L)
    x = F.conv1d(F.pad(x, (weight.shape[-1] - 1, 0)), weight, bias, groups=G * E)
    return F.silu(x).reshape(B, G, E, L).permute(1, 0, 3, 2)


def conv_bench(G, B, L, E, K=4, inner=5):
    g = torch.Generator().manual_seed(0)
    xz = torch.randn(G, B, L, 2 * E, generator=g, requires_grad=True)
    w = (torch.randn(G * E, 1, K, generator=g) / 2).requires_grad_()
    b = torch.randn(G * E, generator=g, requires_grad=True)
    gy = torch.randn(G, B, L, E, generator=g)
    fns = {"kernel": lambda: scan_cpu.conv_silu_train(xz, E, w, b), "torch": lambda: reference(xz, E, w, b)}
    walls = {m: [] for m in fns}
    for i in range(1 + CONV_REPS):
        for mode in (("kernel", "torch") if i % 2 == 0 else ("torch", "kernel")):
            t0 = time.perf_counter()
            for _ in range(inner):
                torch.autograd.grad(fns[mode](), (xz, w, b), gy)
            if i:
                walls[mode].append((time.perf_counter() - t0) / inner)
    k, t = statistics.median(walls["kernel"]), statistics.median(walls["torch"])
    pairs = sorted(a / b for a, b in zip(walls["torch"], walls["kernel"]))
    print(f"conv+SiLU fwd+bwd (G {G}, B {B}, L {L}, E {E}, K {K}): kernel {1e3 * k:.2f} ms, torch {1e3 * t:.2f} ms, "
          f"torch/kernel {t / k:.2f} (paired median {statistics.median(pairs):.2f})")


if __name__ == "__main__":
    t0 = time.perf_counter()
    conv_bench(2, 32, 96, 128)
    conv_bench(2, 32, 64, 192)
    train_bench()
    print(f"total {time.perf_counter() - t0:.0f} s")
