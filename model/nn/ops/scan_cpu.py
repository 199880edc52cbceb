"""The compiled CPU selective scan: scan_kernel.c built once with the system C compiler, called via ctypes.

Why C and not torch ops: the recurrence is a chain of tiny dependent steps; in eager torch each
step is a few small kernels (measured: a 96-step scan spent most of its time in per-op overhead and
in memory traffic for (L, B, E, N) intermediates). In C the state of a block of channels stays in
cache for the whole sequence. When no compiler is available (e.g. inside a user's Blender), callers
fall back to the pure-torch path; the result is the same to float rounding.

Besides the scan with its backward (KernelScan), the training conv + SiLU with its backward
(KernelConvSiLU, via conv_silu_train) and the training fused scan with its backward (KernelMambaScan, via
scan_train: dt_proj + softplus, scan, D skip, SiLU(z) gate), the library holds the no-grad inference kernels that
network.py's fast path runs for a whole Mamba module: module_pre (residual + RMSNorm of every
direction), conv_silu (depthwise causal conv + SiLU) and scan_fused (dt_proj + softplus, scan, D skip,
SiLU(z) gate), float32 or bfloat16 in and out.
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
_KMAX = 16  # conv taps of the training conv kernels (KMAX in scan_kernel.c)
_RMAX = 32  # dt_proj rank of the training fused scan (RMAX in scan_kernel.c)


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
        flags = ["-O3", "-march=native", "-ffast-math", "-fopenmp", "-fPIC"]
        if os.uname().machine in ("x86_64", "AMD64"):
            flags.insert(2, "-mprefer-vector-width=512")  # an x86 option; where AVX-512 exists, use all of it
        # Compile with -ffast-math but link without it: linking with it adds crtfastmath.o, whose
        # constructor turns on flush-to-zero / denormals-are-zero for the whole process on load.
        link = ["-shared", "-fopenmp"]
        key = hashlib.sha256(src + " ".join(flags + link).encode() + os.uname().machine.encode()).hexdigest()[:16]
        target = _cache_dir() / f"scan_{key}.so"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                obj, out = Path(tmp) / "scan.o", Path(tmp) / "scan.so"
                steps = ([cc, *flags, "-c", str(_SOURCE), "-o", str(obj)], [cc, *link, str(obj), "-o", str(out), "-lm"])
                for cmd in steps:
                    proc = subprocess.run(cmd, capture_output=True, text=True)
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
        lib.mamba_conv_silu.argtypes = [p, n, p, p, p] + [n] * 7
        lib.mamba_scan_fused.argtypes = [p, p, n, n, p, p, p, p, p, n, p] + [n] * 10
        lib.mamba_module_pre.argtypes = [p, n, n, n, p, n, n, n, p, p, ctypes.c_float, p, p] + [n] * 6 + [p, p, n]
        lib.mamba_module_pre_bwd.argtypes = [p, p, p, p, p, n, p, p, p, p, p] + [n] * 5
        lib.mamba_conv_silu_fwd_train.argtypes = [p, n, p, p, p, p] + [n] * 6
        lib.mamba_conv_silu_bwd.argtypes = [p, n] + [p] * 4 + [n] + [p] * 3 + [n] * 7
        lib.mamba_scan_train_fwd.argtypes = [p, p, n, n, p, p, p, p, p, n, p] + [n] * 6
        lib.mamba_scan_train_bwd.argtypes = [p, p, n, n, p, p, p, p, p, n, p, p, p, n] + [p] * 8 + [n] * 6
        for fn in (lib.scan_forward, lib.scan_backward, lib.mamba_conv_silu, lib.mamba_scan_fused,
                   lib.mamba_module_pre, lib.mamba_conv_silu_fwd_train, lib.mamba_conv_silu_bwd,
                   lib.mamba_scan_train_fwd, lib.mamba_scan_train_bwd, lib.mamba_module_pre_bwd):
            fn.restype = None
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


def _rows(x: Tensor) -> tuple[Tensor, int]:
    """(x, row stride) for a (G, B, L, W) tensor as the conv kernels read it: channels contiguous, rows
    a fixed stride apart, each sample L rows (a contiguous tensor or a column slice of one qualifies
    as it is); anything else as a contiguous copy."""
    G, B, L, W = x.shape
    sx = x.stride(2)
    want = (B * L * sx, L * sx, sx, 1)
    if sx >= W and all(n == 1 or s == w for n, s, w in zip(x.shape, x.stride(), want)):
        return x, sx
    return x.contiguous(), W


class KernelConvSiLU(torch.autograd.Function):
    """y = SiLU(depthwise causal conv(x) + bias) for x = src[..., :E] on CPU float32 with the compiled
    kernel: the training twin of conv_silu. src (G, B, L, W >= E), e.g. the whole in_proj output xz,
    read in place through its row stride (see _rows); weight (G*E, K); bias (G*E,) -> y (G, B, L, E).

    Why: the torch path permutes x to (B, G*E, L), pads it and permutes the result back (copies each
    way, forward and backward) around a conv whose backward is a general convolution_backward, and
    autograd zero-fills a (G, B, L, 2E) gradient for the slice xz[..., :E]. Here x is read in place
    and one backward pass writes the gradient of all of src (zeros past column E). The
    pre-activation is recomputed in backward from the saved src instead of stored: for float32, src
    is xz itself, whose memory autograd keeps for SiLU(z) anyway, so no (G, B, L, E) tensor is kept.
    """

    @staticmethod
    def forward(ctx, src: Tensor, E: int, weight: Tensor, bias: Tensor) -> Tensor:
        G, B, L, _ = src.shape
        src, sx = _rows(src)
        w, b = weight.contiguous(), bias.contiguous()
        y = torch.empty(G, B, L, E)
        load().mamba_conv_silu_fwd_train(_ptr(src), sx, _ptr(w), _ptr(b), _ptr(y), None, G, B, L, E, w.shape[1], 0)
        ctx.save_for_backward(src, w, b)
        ctx.sx, ctx.E = sx, E
        return y

    @staticmethod
    def backward(ctx, gy: Tensor):
        src, w, b = ctx.saved_tensors
        G, B, L, W = src.shape
        E, K = ctx.E, w.shape[1]
        gy = gy.contiguous()
        gsrc, gw, gb = torch.empty(G, B, L, W), torch.empty_like(w), torch.empty_like(b)
        part = torch.empty(G * B, E, K + 1)  # per-sample sums of gw, gbias: reduced in a fixed order
        load().mamba_conv_silu_bwd(_ptr(src), ctx.sx, _ptr(w), _ptr(b), _ptr(gy), _ptr(gsrc), W, _ptr(gw), _ptr(gb),
                                   _ptr(part), G, B, L, E, K, 1, 0)
        return gsrc, None, gw, gb


def _scan_train_fwd(x: Tensor, dbc: Tensor, R: int, W: Tensor, dtb: Tensor, A: Tensor, D: Tensor,
                    xz: Tensor) -> tuple[Tensor, tuple]:
    """One mamba_scan_train_fwd call: (y, the tensors _scan_train_bwd needs). dbc and xz are read in
    bfloat16 when both are (bf16 autocast), else in float32; y comes out in that dtype."""
    G, B, L, E = x.shape
    N = A.shape[-1]
    dtype = dbc.dtype if dbc.dtype == xz.dtype and dbc.dtype in _IO_DTYPES else torch.float32
    x = _io(x, torch.float32)
    dbc, xz = _io(dbc, dtype), _io(xz, dtype)
    W32, b32, A32, D32 = (_io(t, torch.float32) for t in (W, dtb.reshape(G, E), A, D))
    y = torch.empty(G, B, L, E, dtype=dtype)
    load().mamba_scan_train_fwd(_ptr(x), _ptr(dbc), dbc.shape[-1], R, _ptr(W32), _ptr(b32), _ptr(A32), _ptr(D32),
                                _ptr(xz[..., E:]), 2 * E, _ptr(y), G, B, L, E, N, int(dtype == torch.bfloat16))
    return y, (x, dbc, W32, b32, A32, D32, xz)


def _scan_train_bwd(saved, R: int, gy: Tensor) -> tuple[Tensor, ...]:
    """One mamba_scan_train_bwd call: (gx, gdbc, gW, gdtb (G, E), gA, gD, gxz) with gxz (G, B, L, 2E) holding
    z's gradient in its second half (the first half zeroed, for the conv's gradient to go there)."""
    x, dbc, W, dtb, A, D, xz = saved
    G, B, L, E = x.shape
    N, P = A.shape[-1], dbc.shape[-1]
    gy = _io(gy, dbc.dtype)
    gx, gxz, gdbc = torch.empty_like(x), torch.empty(G, B, L, 2 * E), torch.empty(G, B, L, P)
    gW, gdtb, gA, gD = torch.empty_like(W), torch.empty_like(dtb), torch.empty_like(A), torch.empty_like(D)
    nblk = (E + _EB - 1) // _EB
    part, wpart, apart = torch.empty(G * B * nblk, L, P), torch.empty(G * B, E, R + 2), torch.empty(G * B, E, N)
    load().mamba_scan_train_bwd(_ptr(x), _ptr(dbc), P, R, _ptr(W), _ptr(dtb), _ptr(A), _ptr(D), _ptr(xz[..., E:]),
                                2 * E, _ptr(gy), _ptr(gx), _ptr(gxz[..., E:]), 2 * E, _ptr(gdbc), _ptr(gW),
                                _ptr(gdtb), _ptr(gA), _ptr(gD), _ptr(part), _ptr(wpart), _ptr(apart),
                                G, B, L, E, N, int(dbc.dtype == torch.bfloat16))
    return gx, gdbc, gW, gdtb, gA, gD, gxz


class KernelMambaScan(torch.autograd.Function):
    """y = (scan(x, delta, A, B, C) + D x) * SiLU(z), delta = softplus(dt_in W + dtb), on the CPU with the
    compiled kernels: the training twin of scan_fused (everything of a Mamba mixer between x_proj and
    out_proj), float32 arithmetic, forwards in time for every group.

    x (G, B, L, E) float32; dbc (G, B, L, R + 2N): x_proj's output (dt_in, B, C); W (G, R, E), dtb
    (G, 1, E): dt_proj; A (G, E, N); D (G, E); xz (G, B, L, 2E): in_proj's output, z = its second half,
    read in place. dbc and xz are float32 or both bfloat16 (bf16 autocast). -> y (G, B, L, E) float32, or
    bfloat16 with bfloat16 dbc and xz (out_proj's bf16 matmul would round it so anyway).
    Why: see mamba_scan_train_fwd in scan_kernel.c (the unfused torch ops are the reference).
    The backward returns xz's gradient with zeros in the first half (the conv's part comes separately).
    """

    @staticmethod
    def forward(ctx, x: Tensor, dbc: Tensor, R: int, W: Tensor, dtb: Tensor, A: Tensor, D: Tensor,
                xz: Tensor) -> Tensor:
        y, saved = _scan_train_fwd(x, dbc, R, W, dtb, A, D, xz)
        ctx.save_for_backward(*saved)
        ctx.R, ctx.dtb_shape = R, dtb.shape
        return y

    @staticmethod
    def backward(ctx, gy: Tensor):
        gx, gdbc, gW, gdtb, gA, gD, gxz = _scan_train_bwd(ctx.saved_tensors, ctx.R, gy)
        return gx, gdbc, None, gW, gdtb.reshape(ctx.dtb_shape), gA, gD, gxz


class KernelMambaInner(torch.autograd.Function):
    """Everything of a Mamba mixer between in_proj and out_proj in one autograd node (what mamba_ssm's
    mamba_inner_fn is on CUDA): x = SiLU(conv(xz[..., :E])), dbc = x W_x (x_proj, a torch bmm in
    ``mm_dtype``: bfloat16 under bf16 autocast), then KernelMambaScan's y. Float32 arithmetic in the
    kernels; the same values as KernelConvSiLU -> x_proj -> KernelMambaScan through autograd: bit for bit in
    float32, to float rounding (1e-8) with a bfloat16 xz, which the conv reads as it is (no float32 copy)
    while writing x in float32 for the scan and in bfloat16 for the x_proj matmul.

    xz (G, B, L, 2E) float32 or bfloat16; conv_w (G*E, K), conv_b (G*E,); Wx (G, E, R + 2N); W, dtb, A, D
    as KernelMambaScan -> y (G, B, L, E) as KernelMambaScan's.
    Why: autograd between the three pieces zero-fills a (G, B, L, 2E) gradient per half of xz and sums the
    two, casts x's two gradients and adds them; here the scan's and the conv's backward kernels write
    their halves of one xz gradient buffer and x_proj's input gradient is added straight into the scan's.
    """

    @staticmethod
    def forward(ctx, xz: Tensor, E: int, conv_w: Tensor, conv_b: Tensor, Wx: Tensor, R: int, W: Tensor, dtb: Tensor,
                A: Tensor, D: Tensor, mm_dtype: torch.dtype) -> Tensor:
        G, B, L, _ = xz.shape
        K, P = conv_w.shape[-1], Wx.shape[-1]
        src, sx = _rows(xz if xz.dtype in _IO_DTYPES else xz[..., :E].float())  # x read in place
        cw, cb = conv_w.contiguous(), conv_b.contiguous()
        x = torch.empty(G, B, L, E)
        xm = torch.empty(G, B, L, E, dtype=torch.bfloat16) if mm_dtype == torch.bfloat16 else None
        load().mamba_conv_silu_fwd_train(_ptr(src), sx, _ptr(cw), _ptr(cb), _ptr(x), None if xm is None else _ptr(xm),
                                         G, B, L, E, K, int(src.dtype == torch.bfloat16))
        xm, Wm = x.to(mm_dtype) if xm is None else xm, Wx.to(mm_dtype)  # (the conv wrote x in bf16 as well)
        dbc = torch.bmm(xm.view(G, B * L, E), Wm).view(G, B, L, P)
        y, saved = _scan_train_fwd(x, dbc, R, W, dtb, A, D, xz)
        ctx.save_for_backward(src, cw, cb, xm, Wm, *saved)
        ctx.sx, ctx.R, ctx.dtb_shape = sx, R, dtb.shape
        return y

    @staticmethod
    def backward(ctx, gy: Tensor):
        src, cw, cb, xm, Wm, *saved = ctx.saved_tensors
        G, B, L, E = xm.shape
        P, K = saved[1].shape[-1], cw.shape[-1]
        gx, gdbc, gW, gdtb, gA, gD, gxz = _scan_train_bwd(saved, ctx.R, gy)  # gxz: z's half written
        gm = gdbc.to(Wm.dtype).view(G, B * L, P)                 # x_proj's backward, as autograd's bmm
        gx += torch.bmm(gm, Wm.transpose(1, 2)).view(G, B, L, E)
        gWx = torch.bmm(xm.view(G, B * L, E).transpose(1, 2), gm).float()
        gcw, gcb = torch.empty_like(cw), torch.empty_like(cb)
        cpart = torch.empty(G * B, E, K + 1)
        load().mamba_conv_silu_bwd(_ptr(src), ctx.sx, _ptr(cw), _ptr(cb), _ptr(gx), _ptr(gxz), 2 * E, _ptr(gcw),
                                   _ptr(gcb), _ptr(cpart), G, B, L, E, K, 0, int(src.dtype == torch.bfloat16))
        return gxz, None, gcw, gcb, gWx, None, gW, gdtb.reshape(ctx.dtb_shape), gA, gD, None


def inner_train_usable(xz: Tensor, conv_w: Tensor, conv_b: Tensor, R: int, N: int) -> bool:
    """mamba_inner_train can run: conv_silu_train and scan_train both can (xz float32, or any float dtype
    under CPU autocast)."""
    return conv_train_usable(xz, conv_w, conv_b) and R <= _RMAX and N <= MAX_STATE


def mamba_inner_train(xz: Tensor, E: int, conv_w: Tensor, conv_b: Tensor, Wx: Tensor, R: int, dt_weight: Tensor,
                      dt_bias: Tensor, A: Tensor, D: Tensor) -> Tensor:
    """(scan(x, softplus(dt_proj(dt_in)), A, B, C) + D x) * SiLU(z) with x = SiLU(conv(xz[..., :E])) and
    (dt_in, B, C) = x_proj(x), autograd through KernelMambaInner; conv_w (G*E, 1, K). Check
    inner_train_usable first."""
    mm = cpu_autocast_dtype() or torch.float32
    return KernelMambaInner.apply(xz, E, conv_w.reshape(conv_w.shape[0], -1), conv_b, Wx, R, dt_weight, dt_bias,
                                  A, D, mm)


def scan_train_usable(x: Tensor, dbc: Tensor, xz: Tensor, R: int, N: int) -> bool:
    """scan_train can run: CPU, x float32, dbc and xz float32 (or any float dtype under CPU autocast),
    dt_proj rank and state size supported, kernel built."""
    ok_act = all(t.dtype == torch.float32 or (t.is_floating_point() and cpu_autocast_dtype() is not None)
                 for t in (dbc, xz))
    return (x.device.type == "cpu" and x.dtype == torch.float32 and ok_act and R <= _RMAX and N <= MAX_STATE
            and available())


def scan_train(x: Tensor, dbc: Tensor, R: int, dt_weight: Tensor, dt_bias: Tensor, A: Tensor, D: Tensor,
               xz: Tensor) -> Tensor:
    """(scan(x, softplus(dt_proj(dt_in)), A, B, C) + D x) * SiLU(z) with autograd through KernelMambaScan;
    the arguments as scan_fused's (reverse_from = G: every group forwards in time). Check scan_train_usable."""
    return KernelMambaScan.apply(x, dbc, R, dt_weight, dt_bias, A, D, xz)


def cpu_autocast_dtype() -> torch.dtype | None:
    """The CPU autocast dtype while CPU autocast is on, else None."""
    try:
        on, dtype = torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")
    except (TypeError, AttributeError):  # torch < 2.4
        on, dtype = torch.is_autocast_cpu_enabled(), torch.get_autocast_cpu_dtype()
    return dtype if on else None


def conv_train_usable(xz: Tensor, weight: Tensor, bias: Tensor) -> bool:
    """conv_silu_train can run: CPU, float32 weight and bias, at most KMAX taps, xz float32 (or any float
    dtype under CPU autocast: it is cast to float32 inside), kernel built."""
    return (xz.device.type == "cpu" and weight.shape[-1] <= _KMAX
            and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in (weight, bias))
            and (xz.dtype == torch.float32 or (xz.is_floating_point() and cpu_autocast_dtype() is not None))
            and available())


def conv_silu_train(xz: Tensor, E: int, weight: Tensor, bias: Tensor) -> Tensor:
    """SiLU(depthwise causal conv) of x = xz[..., :E] with autograd, (G, B, L, 2E) -> (G, B, L, E) float32:
    F.conv1d over time with left pad K-1, weight (G*E, 1, K), bias (G*E,), through KernelConvSiLU.

    A non-float32 xz (bf16 under CPU autocast) has its x cast to float32 first; autograd takes the
    gradient back through the cast. Check conv_train_usable first.
    """
    w = weight.reshape(weight.shape[0], -1)                      # (G*E, K)
    if xz.dtype == torch.float32:
        return KernelConvSiLU.apply(xz, E, w, bias)              # x read in place; the gradient is xz's
    return KernelConvSiLU.apply(xz[..., :E].float(), E, w, bias)


_IO_DTYPES = (torch.float32, torch.bfloat16)


def _io(t: Tensor, dtype: torch.dtype) -> Tensor:
    """t in the kernels' I/O dtype, dense (the kernels read raw memory)."""
    t = t if t.dtype == dtype else t.to(dtype)
    return t if t.is_contiguous() else t.contiguous()


def conv_silu(xz: Tensor, E: int, weight: Tensor, bias: Tensor, reverse_from: int) -> Tensor:
    """SiLU(depthwise causal conv) of x = xz[..., :E] for (G, B, L, 2E) in_proj output -> (G, B, L, E).

    weight (G*E, 1, K), bias (G*E,); groups >= reverse_from are convolved as time-reversed sequences.
    The output has xz's dtype when that is float32 or bfloat16 (else float32).
    """
    G, B, L, W = xz.shape
    dtype = xz.dtype if xz.dtype in _IO_DTYPES else torch.float32
    xz = _io(xz, dtype)
    w = _io(weight.reshape(G * E, -1), torch.float32)
    out = torch.empty(G, B, L, E, dtype=dtype)
    load().mamba_conv_silu(_ptr(xz), W, _ptr(w), _ptr(_io(bias, torch.float32)), _ptr(out), G, B, L, E, w.shape[1],
                           reverse_from, int(dtype == torch.bfloat16))
    return out


def scan_fused(x: Tensor, dbc: Tensor, R: int, dt_weight: Tensor, dt_bias: Tensor, A: Tensor, D: Tensor, xz: Tensor,
               reverse_from: int, side_by_side: bool = False) -> Tensor:
    """(scan(x, delta, A, B, C) + D x) * SiLU(z), delta = softplus(dt_proj(dt_in)), for a whole (G, B, L, E)
    Mamba mixer between its x_proj and out_proj, no grad.

    x: (G, B, L, E); dbc: (G, B, L, R + 2N) x_proj output (dt_in, B, C); dt_weight (G, R, E) and
    dt_bias (G, 1, E): dt_proj; A: (G, E, N); D: (G, E); xz: (G, B, L, 2E) in_proj output holding z
    in its second half. Returns (G, B, L, E), or with ``side_by_side`` (B, L, G*E) (each row holds every
    direction's channels, so one matmul applies all the out_proj maps and sums them). Activations are
    read and y written in x's dtype (float32 or bfloat16); arithmetic is float32.
    """
    G, B, L, E = x.shape
    N = A.shape[-1]
    dtype = x.dtype if x.dtype in _IO_DTYPES else torch.float32
    x, dbc, xz = (_io(t, dtype) for t in (x, dbc, xz))
    A, D, W, bias = (_io(t, torch.float32) for t in (A, D, dt_weight, dt_bias))
    if side_by_side:
        y = torch.empty(B, L, G * E, dtype=dtype)
        strides = (E, L * G * E, G * E)
    else:
        y = torch.empty(G, B, L, E, dtype=dtype)
        strides = (B * L * E, L * E, E)
    zv = xz[..., E:]
    load().mamba_scan_fused(_ptr(x), _ptr(dbc), dbc.shape[-1], R, _ptr(W), _ptr(bias), _ptr(A), _ptr(D), _ptr(zv),
                            xz.shape[-1], _ptr(y), *strides, G, B, L, E, N, reverse_from,
                            int(dtype == torch.bfloat16))
    return y


def module_pre(h: Tensor, r: Tensor | None, e: Tensor, weight: Tensor, eps: float,
               out_dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """MambaModule's pre-norm in one pass: (x, r_out) with rg_g = (h + r) + e_g, x_g = RMSNorm_g(rg_g),
    r_out = sum_g rg_g; h (B, L, d) float32 or bfloat16, r (B, L, d) or None, e (G, B, d), weight (G, d).

    x is (G, B, L, d) in out_dtype (float32 or bfloat16), r_out (B, L, d) float32. Any strides work;
    token-major (channel stride 1) and channel-major (the spatial modules' transposed views) are fast.
    """
    x, r_out, _ = _module_pre(h, r, e, weight, eps, out_dtype, train=False)
    return x, r_out


def _module_pre(h: Tensor, r: Tensor | None, e: Tensor, weight: Tensor, eps: float, out_dtype: torch.dtype,
                train: bool) -> tuple[Tensor, Tensor, tuple]:
    """One mamba_module_pre call: (x, r_out, saved); with ``train`` groups >= 1 of x are time-reversed and
    saved = (s, e, w, rstd) for mamba_module_pre_bwd, else saved = ()."""
    B, L, d = h.shape
    G = weight.shape[0]
    h = h if h.dtype in _IO_DTYPES else h.float()
    r = r if r is None or r.dtype == torch.float32 else r.float()
    rs = r.stride() if r is not None else (0, 0, 1)
    x = torch.empty(G, B, L, d, dtype=out_dtype if out_dtype in _IO_DTYPES else torch.float32)
    r_out = torch.empty(B, L, d)
    s, rstd = (torch.empty(B, L, d), torch.empty(G, B, L)) if train else (None, None)
    e, w = _io(e, torch.float32), _io(weight, torch.float32)
    load().mamba_module_pre(_ptr(h), *h.stride(), None if r is None else _ptr(r), *rs, _ptr(e), _ptr(w), float(eps),
                            _ptr(x), _ptr(r_out), G, B, L, d, int(x.dtype == torch.bfloat16),
                            int(h.dtype == torch.bfloat16), None if s is None else _ptr(s),
                            None if rstd is None else _ptr(rstd), 1 if train else G)
    return x, r_out, (s, e, w, rstd) if train else ()


class KernelModulePre(torch.autograd.Function):
    """module_pre with autograd, for training: (x, r_out) as module_pre's, except that groups g >= 1 of x
    come out time-reversed (the training mixer scans every group forwards, so direction 1 needs its input
    flipped; writing the rows reversed costs nothing). Saves s = h + r (B, L, d) and the rsqrt factors.

    Why: the torch path (two broadcast adds, RMSNorm as pow / mean / rsqrt / two muls, a flip and a stack
    of the groups, the sum of the residual streams, each with its backward) makes about twenty passes over
    (G, B, L, d) tensors and a bf16 cast for in_proj; here one pass forwards and one backwards.
    """

    @staticmethod
    def forward(ctx, h: Tensor, r: Tensor | None, e: Tensor, weight: Tensor, eps: float, out_dtype: torch.dtype):
        x, r_out, saved = _module_pre(h, r, e, weight, eps, out_dtype, train=True)
        ctx.save_for_backward(*saved)
        ctx.has_r = r is not None
        return x, r_out

    @staticmethod
    def backward(ctx, gx: Tensor, g_rout: Tensor):
        s, e, w, rstd = ctx.saved_tensors
        G, B, d = e.shape
        L = s.shape[1]
        gx = gx if gx.dtype in _IO_DTYPES else gx.float()
        gx = gx if gx.is_contiguous() else gx.contiguous()
        g_rout = None if g_rout is None else _io(g_rout, torch.float32)
        gs, ge, gw, wpart = torch.empty(B, L, d), torch.empty(G, B, d), torch.empty(G, d), torch.empty(G, B, d)
        load().mamba_module_pre_bwd(_ptr(s), _ptr(e), _ptr(w), _ptr(rstd), _ptr(gx), int(gx.dtype == torch.bfloat16),
                                    None if g_rout is None else _ptr(g_rout), _ptr(gs), _ptr(ge), _ptr(gw),
                                    _ptr(wpart), G, B, L, d, 1)
        return gs, gs if ctx.has_r else None, ge, gw, None, None


def module_pre_train(h: Tensor, r: Tensor | None, e: Tensor, weight: Tensor, eps: float,
                     out_dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """KernelModulePre: module_pre with autograd, groups g >= 1 of x time-reversed. Check module_pre_usable."""
    return KernelModulePre.apply(h, r, e, weight, eps, out_dtype)


def module_pre_usable(h: Tensor, r: Tensor | None, weight: Tensor) -> bool:
    """module_pre_train can run: CPU float32 / bfloat16 h, float32 r and weight, kernel built."""
    return (h.device.type == "cpu" and h.dtype in _IO_DTYPES and (r is None or r.dtype == torch.float32)
            and weight.dtype == torch.float32 and available())


def fused_usable(x: Tensor, N: int) -> bool:
    """The fused inference kernels can run: CPU float32/bfloat16 tensors, state size supported, kernel built."""
    return x.device.type == "cpu" and x.dtype in _IO_DTYPES and N <= MAX_STATE and available()
