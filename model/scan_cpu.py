"""The compiled CPU selective scan: scan_kernel.c built once with the system C compiler, called via ctypes.

Why C and not torch ops: the recurrence is a chain of tiny dependent steps; in eager torch each
step is a few small kernels (measured: a 96-step scan spent most of its time in per-op overhead and
in memory traffic for (L, B, E, N) intermediates). In C the state of a block of channels stays in
cache for the whole sequence. When no compiler is available (e.g. inside a user's Blender), callers
fall back to the pure-torch path; the result is the same to float rounding.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import torch

Tensor = torch.Tensor

_SOURCE = Path(__file__).with_name("scan_kernel.c")
_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_failed: str | None = None
MAX_STATE = 64
_EB = 32  # channels per work item, as in scan_kernel.c


def _cache_dir() -> Path:
    env = os.environ.get("MMD_KERNEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mmd_blender" / "kernels"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def load() -> ctypes.CDLL | None:
    """Build (once per source version and machine) and load the kernel; None if that is impossible."""
    global _lib, _failed
    if _lib is not None or _failed is not None:
        return _lib
    with _lock:
        if _lib is not None or _failed is not None:
            return _lib
        if os.environ.get("MMD_DISABLE_KERNEL"):
            _failed = "disabled by MMD_DISABLE_KERNEL"
            return None
        cc = _compiler()
        if cc is None or sys.platform == "win32":
            _failed = "no C compiler found"
            return None
        src = _SOURCE.read_bytes()
        flags = ["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp", "-shared", "-fPIC"]
        key = hashlib.sha256(src + " ".join(flags).encode() + os.uname().machine.encode()).hexdigest()[:16]
        target = _cache_dir() / f"scan_{key}.so"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                out = Path(tmp) / "scan.so"
                proc = subprocess.run([cc, *flags, str(_SOURCE), "-o", str(out), "-lm"],
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    _failed = f"compiling {_SOURCE.name} failed: {proc.stderr.strip().splitlines()[-1:]}"
                    return None
                os.replace(out, target)  # atomic: concurrent builders never see half a file
        try:
            lib = ctypes.CDLL(str(target))
        except OSError as exc:
            _failed = f"loading {target} failed: {exc}"
            return None
        p, n = ctypes.c_void_p, ctypes.c_long
        lib.scan_forward.argtypes = [p] * 6 + [n] * 4
        lib.scan_backward.argtypes = [p] * 13 + [n] * 4
        lib.scan_forward.restype = lib.scan_backward.restype = None
        _lib = lib
        return lib


def available() -> bool:
    return load() is not None


def unavailable_reason() -> str | None:
    load()
    return _failed


def _ptr(t: Tensor) -> ctypes.c_void_p:
    return ctypes.c_void_p(t.data_ptr())


class KernelScan(torch.autograd.Function):
    """y = scan(x, delta, A, Bm, Cm) on CPU float32 with the compiled kernel."""

    @staticmethod
    def forward(ctx, x: Tensor, delta: Tensor, A: Tensor, Bm: Tensor, Cm: Tensor) -> Tensor:
        lib = load()
        x, delta, A, Bm, Cm = (t.contiguous() for t in (x, delta, A, Bm, Cm))
        B, L, E = x.shape
        N = A.shape[-1]
        y = torch.empty_like(x)
        lib.scan_forward(_ptr(x), _ptr(delta), _ptr(A), _ptr(Bm), _ptr(Cm), _ptr(y), B, L, E, N)
        ctx.save_for_backward(x, delta, A, Bm, Cm)
        return y

    @staticmethod
    def backward(ctx, gy: Tensor):
        lib = load()
        x, delta, A, Bm, Cm = ctx.saved_tensors
        gy = gy.contiguous()
        B, L, E = x.shape
        N = A.shape[-1]
        gx, gd = torch.empty_like(x), torch.empty_like(x)
        gA = torch.empty_like(A)
        gB, gC = torch.empty_like(Bm), torch.empty_like(Cm)
        nblk = (E + _EB - 1) // _EB
        partial = torch.empty(2, B * nblk, L, N)
        lib.scan_backward(_ptr(x), _ptr(delta), _ptr(A), _ptr(Bm), _ptr(Cm), _ptr(gy),
                          _ptr(gx), _ptr(gd), _ptr(gA), _ptr(gB), _ptr(gC), _ptr(partial[0]), _ptr(partial[1]),
                          B, L, E, N)
        return gx, gd, gA, gB, gC


def usable_for(x: Tensor, A: Tensor) -> bool:
    return (x.device.type == "cpu" and x.dtype == torch.float32 and A.shape[-1] <= MAX_STATE
            and available())
