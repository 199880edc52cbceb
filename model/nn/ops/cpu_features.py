"""What this CPU can do fast: its feature flags, and whether bf16 matmuls run natively.

Why: bf16 autocast is a win only where the CPU multiplies bf16 in hardware (AVX512-BF16 or AMX: Intel
Cooper Lake and Sapphire Rapids Xeons and later, AMD Zen 4 and later). Elsewhere it is emulated, and the
training step is nearly an order of magnitude slower than in float32 (session 11, an AMD EPYC with AVX2
only, one thread, `python -m model.bench.bf16_ratio`: an `mmd_mid` step 31.2 s under bf16 autocast against
3.97 s in float32 (7.9x), a 256^3 matmul 1.27 against 65.0 GFLOP/s). `model.train --bf16` asks this module
before turning autocast on.
"""
from __future__ import annotations

import contextlib
import functools
import time
from pathlib import Path

import torch

BF16_FLAGS = ("avx512_bf16", "amx_bf16")   # /proc/cpuinfo names of the native bf16 matmul instructions
REPORTED_FLAGS = ("avx2", "avx512f", *BF16_FLAGS, "amx_tile")


@functools.lru_cache(maxsize=1)
def cpu_info(cpuinfo: str = "/proc/cpuinfo") -> tuple[str, frozenset[str]]:
    """(model name, flags) from /proc/cpuinfo; ("", empty) where there is none (macOS, Windows)."""
    name, flags = "", frozenset()
    with contextlib.suppress(OSError):
        for line in Path(cpuinfo).read_text().splitlines():
            if line.startswith("model name") and not name:
                name = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = frozenset(line.split(":", 1)[1].split())
            if name and flags:
                break
    return name, flags


def matmul_gflops(dtype: torch.dtype, n: int = 256, seconds: float = 1.0) -> float:
    """Achieved GFLOP/s of repeated n x n matmuls in dtype on the current threads, for about `seconds`."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b  # warm-up: first-call dispatch and packing
    count, t0 = 0, time.perf_counter()
    while count == 0 or time.perf_counter() - t0 < seconds:
        a @ b
        count += 1
    return 2 * n ** 3 * count / (time.perf_counter() - t0) / 1e9


def _probe_bf16_faster(seconds: float = 0.05) -> bool:
    """Where the flags cannot be read: are bf16 matmuls measurably faster than float32 here?"""
    return matmul_gflops(torch.bfloat16, seconds=seconds) > matmul_gflops(torch.float32, seconds=seconds)


@functools.lru_cache(maxsize=1)
def native_bf16_matmul() -> bool:
    """True when this CPU multiplies bf16 in hardware (flags), or, without readable flags, measurably faster."""
    _, flags = cpu_info()
    if flags:
        return any(f in flags for f in BF16_FLAGS)
    return _probe_bf16_faster()


def bf16_fallback_note(device: str, native: bool | None = None) -> str | None:
    """Why bf16 autocast should not run on `device` (one line), or None when it should.

    `native`: whether the CPU multiplies bf16 in hardware; None asks native_bf16_matmul (tests pass it)."""
    if not device.startswith("cpu") or (native_bf16_matmul() if native is None else native):
        return None
    name = cpu_info()[0] or "this CPU"
    return (f"--bf16: {name} has no native bf16 matmul ({' / '.join(BF16_FLAGS)}), where bf16 autocast runs an "
            f"order of magnitude slower than float32; training in float32 instead")
