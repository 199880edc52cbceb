"""The fused inference scan of scan_kernel.c at a git revision beside today's, in one process.

    OMP_NUM_THREADS=1 python -m model.bench.kernel_ab --rev 35ba973

Why: kernel changes are judged side by side (this machine's timings swing with any other process), and
the old kernel is only a source file in git. The revision's source is compiled with scan_cpu's flags into
a temporary folder and loaded next to the current build; both run mamba_scan_fused on the same inputs,
interleaved, for the model's shapes (batch-1 window, training batch, spatial and wide stages).
"""
from __future__ import annotations

import argparse
import ctypes
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from ..nn.ops import scan_cpu

SHAPES = [(2, 1, 96, 256, 16, 8), (2, 32, 96, 256, 16, 8), (2, 32, 128, 192, 16, 6), (2, 8, 96, 1024, 16, 32)]


def build_at(rev: str, folder: Path) -> ctypes.CDLL:
    src = folder / "old_kernel.c"
    src.write_bytes(subprocess.run(["git", "show", f"{rev}:model/nn/ops/scan_kernel.c"], check=True,
                                   capture_output=True, cwd=Path(__file__).resolve().parents[2]).stdout)
    flags = ["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp", "-fPIC"]
    subprocess.run(["cc", *flags, "-c", str(src), "-o", str(folder / "old.o")], check=True)
    subprocess.run(["cc", "-shared", "-fopenmp", str(folder / "old.o"), "-o", str(folder / "old.so"), "-lm"], check=True)
    lib = ctypes.CDLL(str(folder / "old.so"))
    lib.mamba_scan_fused.argtypes = scan_cpu.load().mamba_scan_fused.argtypes
    lib.mamba_scan_fused.restype = None
    return lib


def compare(old: ctypes.CDLL, repeats: int) -> list[dict]:
    new = scan_cpu.load()
    rows = []
    for G, B, L, E, N, R in SHAPES:
        for dtype in (torch.float32, torch.bfloat16):
            g = torch.Generator().manual_seed(0)
            x = torch.randn(G, B, L, E, generator=g).to(dtype)
            dbc = torch.randn(G, B, L, R + 2 * N, generator=g).to(dtype)
            W, bias = torch.randn(G, R, E, generator=g) * 0.3, torch.randn(G, 1, E, generator=g) - 2
            A, D = -torch.rand(G, E, N, generator=g) * 3, torch.randn(G, E, generator=g)
            xz = torch.randn(G, B, L, 2 * E, generator=g).to(dtype)
            best, out = {}, {}
            for _ in range(repeats):
                for name, lib in (("old", old), ("new", new)):
                    y = torch.empty(G, B, L, E, dtype=dtype)
                    t0 = time.perf_counter()
                    lib.mamba_scan_fused(x.data_ptr(), dbc.data_ptr(), dbc.shape[-1], R, W.data_ptr(), bias.data_ptr(),
                                         A.data_ptr(), D.data_ptr(), xz[..., E:].data_ptr(), 2 * E, y.data_ptr(),
                                         B * L * E, L * E, E, G, B, L, E, N, 1, int(dtype == torch.bfloat16))
                    best[name] = min(best.get(name, float("inf")), time.perf_counter() - t0)
                    out[name] = y.float()
            rows.append({"shape": (G, B, L, E, N, R), "dtype": str(dtype).replace("torch.", ""),
                         "old_ms": best["old"] * 1e3, "new_ms": best["new"] * 1e3, "speedup": best["old"] / best["new"],
                         "max_abs_diff": float((out["old"] - out["new"]).abs().max())})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", required=True, help="git revision whose scan_kernel.c is the baseline")
    ap.add_argument("--repeats", type=int, default=15, help="interleaved runs per shape (the best is kept)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = compare(build_at(a.rev, Path(tmp)), a.repeats)
    print(f"mamba_scan_fused, {a.rev} vs working tree, best of {a.repeats}, {torch.get_num_threads()} thread(s)")
    for r in rows:
        print(f"{str(r['shape']):28s} {r['dtype']:9s} old {r['old_ms']:7.2f} ms  new {r['new_ms']:7.2f} ms  "
              f"x{r['speedup']:.2f}  max diff {r['max_abs_diff']:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
