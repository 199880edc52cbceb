"""Benchmarks: the selective scan, the denoisers, the machine's compute limit, Blender end to end, memory.

    python -m model.bench [--device cpu|cuda] [--json OUT.json] [--plot OUT.png] [--quick] [--hour]

Everything runs in one process (the Blender and memory parts in fresh subprocesses) so ratios between
rows are measured under the same conditions. Each timing is warm-up runs followed by repeated runs;
tables report the median (and the process CPU time per run, which on a loaded machine shows how much
of the wall time this process actually got: ``cpu_ms / (wall_ms * threads)`` is its CPU share).

Sections (``--only`` / ``--skip`` pick them):

- ``scan``: reference vs every fast scan path at each (batch, length, channels) shape the default model
  calls it with (both directions fused: scan batch 2*B), forward (no grad) and forward+backward.
- ``model``: the default config and the bundled (or ``mmd_small``) one: batch-1 latency of one window
  with ``--steps`` sampling steps, and offline throughput of a recording long enough for exactly
  ``batch`` overlapping windows (poses/s = output frames / wall time, i.e. window overlap, blending and
  forward kinematics included), fp32 and bf16 autocast.
- ``agrol``: the AGRoL-style MLP denoiser (window 196) on the same work.
- ``peak``: achieved GFLOP/s of a large fp32 and bf16 matmul on the same threads, the model's FLOPs
  (counted, see ``count_flops``) and the fraction of the limit the throughput runs reach.
- (the end-to-end Blender stage, recording -> keyed armature, lives with the add-on:
  ``python -m mmd_blender.dev.bench_blender``; ``python build.py bench`` runs both)
- ``train``: seconds per training step of model.train's own step, fused kernels against the unfused
  step, in fp32, and in bf16 autocast where the CPU has bf16 hardware (``default_train_paths``).
- ``memory``: peak RSS of a fresh process reconstructing a 1-hour recording (216,000 frames). Without
  ``--hour`` it uses a tiny model and 1 sampling step (the recording-sized buffers dominate; takes
  seconds); ``--hour`` uses the default config at ``--steps`` (minutes on a CPU).

``model`` also reports how far bf16 moves a reconstruction of the bundled sample recording from fp32
(joint angles and positions). ``--quick`` shrinks every shape and uses 1 thread (tests, smoke runs);
its numbers are not meaningful speeds.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from ..body import features
from ..nn.ops import scan
from ..nn.ops import cpu_features, scan_cpu
from ..nn import network
from ..nn.network import MambaLayer, ModelConfig, build_denoiser, count_parameters, named_config
from ..nn.weights import read_info
from ..paths import PACKAGE_DIR

ROOT = PACKAGE_DIR.parent
SECTIONS = ("scan", "model", "agrol", "peak", "train", "memory")
RESULT_TAG = "MMD_BENCH_RESULT "
HOUR_FRAMES = 216_000
# Explicit FLOP count of the selective scan (FlopCounterMode cannot see inside the C kernel), per
# (token, channel, state): delta*A, exp (counted as 1), a*h, dx*B, +, C*h, + = 7; per (token, channel):
# delta*x and the D skip (mul + add) = 3. SiLU / softplus / norms elsewhere are not counted, so the
# model's FLOPs are a slight undercount and the reported fractions of the limit are lower bounds.
SCAN_FLOPS_PER_STATE = 7
SCAN_FLOPS_PER_CHANNEL = 3


# ----------------------------------------------------------------------------------------------- timing

@dataclass
class Timing:
    """Wall-clock median / min over the repeats (ms), median process CPU time per run (ms), repeats."""

    median_ms: float
    min_ms: float
    cpu_ms: float
    repeats: int


def synchronize(device: str) -> None:
    """Wait for queued GPU work (no-op on the CPU)."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_fn(fn: Callable[[], Any], device: str = "cpu", warmup: int = 1, repeats: int = 5,
            budget_s: float = math.inf, min_repeats: int = 2) -> Timing:
    """Median wall time of fn() after warm-up; stops early (after min_repeats) once budget_s is spent."""
    for _ in range(warmup):
        fn()
    synchronize(device)
    walls: list[float] = []
    cpus: list[float] = []
    start = time.perf_counter()
    min_repeats = min(min_repeats, max(repeats, 1))
    for i in range(max(repeats, 1)):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        synchronize(device)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        if i + 1 >= min_repeats and time.perf_counter() - start > budget_s:
            break
    return Timing(statistics.median(walls) * 1e3, min(walls) * 1e3, statistics.median(cpus) * 1e3, len(walls))


def machine_info(device: str) -> dict[str, Any]:
    """CPU model, cores, torch version and threads, compiled-kernel and CUDA status."""
    name, have = cpu_features.cpu_info()
    cpu = name or platform.processor() or platform.machine()
    flags = [f for f in cpu_features.REPORTED_FLAGS if f in have]
    info: dict[str, Any] = {
        "cpu": cpu, "cpu_flags": flags, "logical_cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "python": platform.python_version(), "torch": torch.__version__, "threads": torch.get_num_threads(),
        "platform": platform.platform(), "device": device,
        "scan_kernel": scan_cpu.available(), "scan_kernel_note": scan_cpu.unavailable_reason(),
        "mamba_ssm": scan.mamba_ssm_available(), "cuda_available": torch.cuda.is_available(),
    }
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def load_info() -> dict[str, Any]:
    """The 1/5/15-minute load averages and the `uptime` line: how busy the machine was."""
    la = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    text = ""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        text = subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    return {"loadavg": [round(x, 2) for x in la], "uptime": text,
            "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


# ------------------------------------------------------------------------------------------------ scan

def scan_shapes(cfg: ModelConfig, batch: int) -> list[dict[str, Any]]:
    """Every (scan batch, length, channels, state) the config's Mamba modules run, with their roles."""
    G = 2 if cfg.bidirectional else 1
    D, T, N = cfg.latent, cfg.window, cfg.d_state
    out = []
    for k, stage in enumerate(("E1/D2", "E2/D1", "M")):
        width, frames = D * 2 ** k, T // 2 ** k
        out.append(dict(module=f"temporal {stage}", B=G * batch, L=frames, E=cfg.expand * width, N=N))
        if cfg.spatial:
            out.append(dict(module=f"spatial {stage}", B=G * batch, L=width, E=cfg.expand * frames, N=N))
    return out


def scan_inputs(B: int, L: int, E: int, N: int, device: str, seed: int = 0) -> list[torch.Tensor]:
    """Inputs like the model's: per-sample A (the fused directions), delta = softplus(.)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, L, E, generator=g)
    delta = torch.nn.functional.softplus(torch.randn(B, L, E, generator=g) - 2)
    A = -torch.exp(torch.randn(B, E, N, generator=g) * 0.5)
    Bm, Cm = torch.randn(B, L, N, generator=g), torch.randn(B, L, N, generator=g)
    D = torch.randn(E, generator=g)
    return [t.to(device) for t in (x, delta, A, Bm, Cm, D)]


def scan_paths(device: str) -> list[str]:
    """The fast paths that can run here (plus 'reference' first)."""
    paths = ["reference", "torch"]
    if device == "cpu" and scan_cpu.available():
        paths.append("kernel")
    if device.startswith("cuda") and scan.mamba_ssm_available():
        paths.append("cuda")
    return paths


def bench_scan(cfg: ModelConfig, batches: list[int], device: str, repeats: int,
               budget_s: float) -> list[dict[str, Any]]:
    """Forward (no grad) and forward+backward of every scan path at every model shape."""
    rows = []
    fused = device == "cpu" and hasattr(scan_cpu, "scan_fused") and scan_cpu.available()
    for batch in batches:
        for shp in scan_shapes(cfg, batch):
            B, L, E, N = shp["B"], shp["L"], shp["E"], shp["N"]
            base = scan_inputs(B, L, E, N, device)
            gy = torch.randn(B, L, E, generator=torch.Generator().manual_seed(1)).to(device)
            ref_fwd = ref_bwd = 1.0
            for path in scan_paths(device):
                reps = max(2, repeats // 3) if path == "reference" else repeats

                def fwd(path: str = path) -> None:
                    with torch.no_grad():
                        scan.selective_scan(*base, path=path)

                args = [t.clone().requires_grad_() for t in base]

                def fwd_bwd(path: str = path, args: list[torch.Tensor] = args) -> None:
                    for a in args:
                        a.grad = None
                    scan.selective_scan(*args, path=path).backward(gy)

                tf = time_fn(fwd, device, warmup=1, repeats=reps, budget_s=budget_s)
                tb = time_fn(fwd_bwd, device, warmup=1, repeats=reps, budget_s=budget_s)
                if path == "reference":
                    ref_fwd, ref_bwd = tf.median_ms, tb.median_ms
                rows.append(dict(shp, batch=batch, path=path, fwd_ms=tf.median_ms, fwd_cpu_ms=tf.cpu_ms,
                                 fwd_bwd_ms=tb.median_ms, fwd_bwd_cpu_ms=tb.cpu_ms, repeats=tf.repeats,
                                 fwd_speedup=ref_fwd / tf.median_ms, fwd_bwd_speedup=ref_bwd / tb.median_ms))
            if fused:
                rows.append(_fused_row(shp, batch, base, ref_fwd, repeats, budget_s))
    return rows


def _fused_row(shp: dict[str, Any], batch: int, base: list[torch.Tensor], ref_fwd: float, repeats: int,
               budget_s: float) -> dict[str, Any]:
    """The inference kernel MambaLayer runs without autograd (dt_proj, softplus, D skip and the SiLU(z) gate
    fused in, both directions in one call): forward only, on the same shape."""
    B, L, E, N = shp["B"], shp["L"], shp["E"], shp["N"]
    G = 2 if B % 2 == 0 else 1
    R = 8
    g = torch.Generator().manual_seed(2)
    x, _, A, Bm, Cm, D = base
    dbc = torch.cat([torch.randn(B, L, R, generator=g), Bm, Cm], dim=-1).view(G, B // G, L, R + 2 * N)
    xz = torch.randn(G, B // G, L, 2 * E, generator=g)
    Wdt, bdt = torch.randn(G, R, E, generator=g) * 0.1, torch.full((G, 1, E), -2.0)

    def fused_fwd() -> None:
        scan_cpu.scan_fused(x.view(G, B // G, L, E), dbc, R, Wdt, bdt, A[::B // G][:G], D.expand(G, E), xz, 1,
                            side_by_side=True)

    tf = time_fn(fused_fwd, "cpu", warmup=1, repeats=repeats, budget_s=budget_s)
    return dict(shp, batch=batch, path="kernel_fused_inference", fwd_ms=tf.median_ms, fwd_cpu_ms=tf.cpu_ms,
                fwd_bwd_ms=None, fwd_bwd_cpu_ms=None, repeats=tf.repeats, fwd_speedup=ref_fwd / tf.median_ms,
                fwd_bwd_speedup=None)


# ----------------------------------------------------------------------------------------------- model

class Autocast(torch.nn.Module):
    """A denoiser run under bf16 autocast that hands fp32 back (so the sampler's arithmetic stays fp32)."""

    def __init__(self, model: torch.nn.Module, device: str, dtype: torch.dtype = torch.bfloat16):
        super().__init__()
        self.model, self.device_type, self.dtype = model, device.split(":")[0], dtype

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        with torch.autocast(self.device_type, dtype=self.dtype):
            return self.model(x_t, t, sparse).float()


def autocast_cache_scope(device: str, dtype: str) -> contextlib.AbstractContextManager:
    """Around a whole sampling run with the Autocast wrapper: an outer (disabled) autocast region keeps
    autocast's cache of bf16 weight copies alive across the denoiser calls, so the 16 M weights are
    cast once per run instead of once per step (everything outside the wrapper stays fp32)."""
    if dtype != "bf16":
        return contextlib.nullcontext()
    return torch.autocast(device.split(":")[0], enabled=False)


BUNDLED_WEIGHTS = ROOT / "assets" / "mmd_weights.safetensors"
SAMPLE_RECORDING = ROOT / "assets" / "sample_vr_recording.csv"


def bundled_config() -> tuple[str, ModelConfig, str, Path | None]:
    """(name, config, where it came from, weights) of what the extension ships, else mmd_small (random).
    The config is the weights file's own metadata, not the JSON copy beside it."""
    if BUNDLED_WEIGHTS.is_file():
        with contextlib.suppress(ValueError, KeyError, OSError):
            info = read_info(BUNDLED_WEIGHTS)
            return ("bundled", ModelConfig.from_dict(info["config"]), str(BUNDLED_WEIGHTS.relative_to(ROOT)),
                    BUNDLED_WEIGHTS)
    return "mmd_small", named_config("mmd_small"), "named_config('mmd_small') (no assets/mmd_weights.safetensors)", None


def _reconstructor(cfg: ModelConfig, device: str, weights: Path | None = None):
    from ..nn.inference import Reconstructor

    if weights is not None and weights.is_file():
        return Reconstructor(weights, device=device)
    return Reconstructor.random(cfg.to_dict(), seed=0, device=device)


def recording_frames(cfg: ModelConfig, windows: int) -> int:
    """Frames of a recording that Reconstructor.run cuts into exactly ``windows`` windows (default overlap)."""
    return cfg.window + (windows - 1) * (cfg.window - cfg.default_overlap())


@dataclass
class ModelRun:
    """One (config, dtype) measurement."""

    config: str
    dtype: str
    latency_ms: float
    latency_cpu_ms: float
    batches: list[dict[str, Any]]

    @property
    def poses_per_s(self) -> float:
        return max(b["poses_per_s"] for b in self.batches)


def bench_denoiser(name: str, cfg: ModelConfig, device: str, dtype: str, batches: list[int], steps: int,
                   repeats: int, budget_s: float, weights: Path | None = None) -> ModelRun:
    """Batch-1 window latency and offline throughput of one config under fp32 or bf16 autocast."""
    rec = _reconstructor(cfg, device, weights)
    if dtype == "bf16":
        rec.model = Autocast(rec.model, device)
    T = cfg.window
    g = torch.Generator().manual_seed(0)
    win = (torch.randn(1, T, features.SPARSE_DIM, generator=g) * 0.1).to(device)
    noise = torch.randn(steps, 1, T, features.POSE_DIM, generator=g).to(device)
    def window() -> None:
        with autocast_cache_scope(device, dtype):
            rec.diffusion.sample(rec.model, win, features.POSE_DIM, steps=steps, noise=noise)

    lat = time_fn(window, device, warmup=1, repeats=repeats, budget_s=budget_s)
    rows = []
    for b in batches:
        n = recording_frames(cfg, b)
        sparse = torch.randn(n, features.SPARSE_DIM, generator=g) * 0.1

        def offline(sparse: torch.Tensor = sparse, b: int = b) -> None:
            with autocast_cache_scope(device, dtype):
                rec.run(sparse, steps=steps, seed=0, batch_windows=b)

        t = time_fn(offline, device, warmup=1, repeats=repeats, budget_s=budget_s)
        rows.append(dict(batch=b, frames=n, ms=t.median_ms, cpu_ms=t.cpu_ms, repeats=t.repeats,
                         poses_per_s=n / (t.median_ms / 1e3), window_poses_per_s=b * T / (t.median_ms / 1e3),
                         poses_per_cpu_s=n / (t.cpu_ms / 1e3)))
    return ModelRun(name, dtype, lat.median_ms, lat.cpu_ms, rows)


def bf16_error(cfg: ModelConfig, device: str, steps: int, weights: Path | None = None,
               frames: int = 600) -> dict[str, Any]:
    """How far bf16 autocast moves a reconstruction from fp32: same model, input, seed and noise.

    The input is the bundled sample recording (else random); reported as joint-rotation angles (deg)
    and joint positions (mm) of the reconstructed bodies, and the largest 6D difference.
    """
    rec = _reconstructor(cfg, device, weights)
    source = "random"
    sparse = torch.randn(frames, features.SPARSE_DIM, generator=torch.Generator().manual_seed(3)) * 0.1
    if SAMPLE_RECORDING.is_file():
        with contextlib.suppress(Exception):
            from ..tracking.recording import load_tracking

            sparse = load_tracking(SAMPLE_RECORDING).to_sparse()[:frames]
            source = SAMPLE_RECORDING.name
    a = rec.run(sparse, steps=steps, seed=0)
    fp32_model = rec.model
    rec.model = Autocast(fp32_model, device)
    try:
        with autocast_cache_scope(device, "bf16"):
            b = rec.run(sparse, steps=steps, seed=0)
    finally:
        rec.model = fp32_model
    rel = a.local_rot.transpose(-1, -2) @ b.local_rot
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    ang = torch.rad2deg(torch.acos(cos))
    mm = (a.joints - b.joints).norm(dim=-1) * 1000
    return {"input": source, "frames": int(sparse.shape[0]), "weights": str(weights.name) if weights else "random",
            "rot_mean_deg": ang.mean().item(), "rot_max_deg": ang.max().item(),
            "joint_mean_mm": mm.mean().item(), "joint_max_mm": mm.max().item()}


@contextlib.contextmanager
def _plain_torch(model: torch.nn.Module) -> Iterator[None]:
    """Plain-torch MambaLayer forward (every matmul/conv visible to FlopCounterMode)."""
    with network.fused_kernels(model, False):
        yield


def count_flops(cfg: ModelConfig) -> dict[str, float]:
    """FLOPs of one denoiser forward on one window (batch 1): counted matmul/conv + explicit scan count."""
    from torch.utils.flop_counter import FlopCounterMode

    model = build_denoiser(cfg).eval()
    T = cfg.window
    scan_flops = 0.0

    def hook(mod: torch.nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        nonlocal scan_flops
        G, B, L, _ = args[0].shape
        scan_flops += G * B * L * mod.E * (mod.N * SCAN_FLOPS_PER_STATE + SCAN_FLOPS_PER_CHANNEL)

    handles = [m.register_forward_pre_hook(hook) for m in model.modules() if isinstance(m, MambaLayer)]
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), _plain_torch(model), counter:
        model(torch.randn(1, T, features.POSE_DIM), torch.tensor([400]), torch.randn(1, T, features.SPARSE_DIM))
    for h in handles:
        h.remove()
    by_op = {str(k): float(v) for k, v in counter.get_flop_counts().get("Global", {}).items()}
    mm = float(counter.get_total_flops())
    return {"params": count_parameters(model), "window": T, "matmul_conv_flops_per_window": mm,
            "scan_flops_per_window": scan_flops, "flops_per_window": mm + scan_flops,
            "flops_per_pose_per_step": (mm + scan_flops) / T, "by_op": by_op}


def bench_matmul(n: int, dtype: torch.dtype, device: str, repeats: int) -> dict[str, float]:
    """Achieved GFLOP/s of an n x n x n matmul: the machine's practical compute limit on these threads."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=g).to(device, dtype)
    b = torch.randn(n, n, generator=g).to(device, dtype)
    t = time_fn(lambda: torch.mm(a, b), device, warmup=2, repeats=repeats)
    flops = 2.0 * n ** 3
    return {"n": n, "dtype": str(dtype).replace("torch.", ""), "ms": t.median_ms, "gflops": flops / t.median_ms / 1e6,
            "gflops_per_cpu_s": flops / max(t.cpu_ms, 1e-9) / 1e6}


# --------------------------------------------------------------------------------------------- CUDA

def cuda_graph_latency(cfg: ModelConfig, steps: int, repeats: int, dtype: str) -> dict[str, Any]:
    """Batch-1 window latency with the whole sampling loop captured once as a CUDA graph and replayed."""
    rec = _reconstructor(cfg, "cuda")
    model = Autocast(rec.model, "cuda") if dtype == "bf16" else rec.model
    T = cfg.window
    win = torch.randn(1, T, features.SPARSE_DIM, device="cuda") * 0.1
    noise = torch.randn(steps, 1, T, features.POSE_DIM, device="cuda")

    def sample() -> torch.Tensor:
        return rec.diffusion.sample(model, win, features.POSE_DIM, steps=steps, noise=noise)

    try:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):  # warm-up outside the graph (allocator, kernel selection)
                sample()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = sample()
        eager = time_fn(sample, "cuda", warmup=1, repeats=repeats)
        replay = time_fn(graph.replay, "cuda", warmup=1, repeats=repeats)
        same = torch.allclose(out, sample(), atol=1e-4, rtol=1e-3)
        return {"dtype": dtype, "eager_ms": eager.median_ms, "graph_ms": replay.median_ms,
                "speedup": eager.median_ms / replay.median_ms, "graph_matches_eager": bool(same)}
    except Exception as ex:  # capture fails for ops that synchronise; eager is the fallback
        return {"dtype": dtype, "error": f"CUDA graph capture failed, eager only: {type(ex).__name__}: {ex}"}


# ---------------------------------------------------------------------------------------------- train

TRAIN_PATHS = {"fp32": (False, True), "fp32_unfused": (False, False),   # path: (bf16, fused)
               "bf16": (True, True), "bf16_unfused": (True, False)}
BF16_TRAIN_PATHS = ("fp32", "bf16", "bf16_unfused")
FP32_TRAIN_PATHS = ("fp32", "fp32_unfused")


def default_train_paths(device: str, native_bf16: bool | None = None) -> tuple[str, ...]:
    """The paths worth timing here: fp32, and what model.train runs against its unfused step.

    Where `model.train --bf16` falls back to fp32 (cpu_features.bf16_fallback_note: a CPU without bf16
    hardware, where autocast is emulated, ~8x slower; session 13, an AMD EPYC: the section had not finished
    after 10 minutes), the fused fp32 step is timed against the unfused fp32 step instead.
    `native_bf16`: None asks the CPU (tests pass it).
    """
    return FP32_TRAIN_PATHS if cpu_features.bf16_fallback_note(device, native_bf16) else BF16_TRAIN_PATHS


def bench_train(configs: list[tuple[str, ModelConfig]], batch: int, repeats: int, warmup: int = 2,
                device: str = "cpu", paths: tuple[str, ...] | None = None) -> list[dict[str, Any]]:
    """Seconds per optimiser step of ``model.train``'s own step (train_step: sampler timesteps, FK losses,
    AdamW, clipping) at ``batch`` windows, interleaved step by step so every path sees the same machine
    load. ``paths`` (keys of TRAIN_PATHS, fp32 always among them; default: default_train_paths): fp32 and
    bf16 autocast with the fused training kernels (what model.train runs on the CPU), and either dtype with
    the fused kernels off (network.fused_kernels: dt_proj / softplus / gate as torch ops around the
    compiled scan); with bf16, also how far one bf16 step's gradient is from fp32's."""
    from ..nn.diffusion import Diffusion
    from ..train.loop import fk_loss, make_optimizer, train_step

    if paths is None:
        paths = default_train_paths(device)
    if "fp32" not in paths:
        raise ValueError(f"bench_train times every path against fp32: got {paths}")
    paths = {p: TRAIN_PATHS[p] for p in paths}
    rows = []
    for name, cfg in configs:
        g = torch.Generator().manual_seed(0)
        x0 = torch.randn(batch, cfg.window, features.POSE_DIM, generator=g, device="cpu").to(device)
        sparse = torch.randn(batch, cfg.window, features.SPARSE_DIM, generator=g, device="cpu").to(device)
        mean = torch.zeros(features.POSE_DIM, device=device)
        std = torch.ones(features.POSE_DIM, device=device)
        aux = fk_loss(mean, std, 1.0, 0.1)
        diffusion = Diffusion()
        runs = {}
        for path in paths:
            torch.manual_seed(0)
            model = build_denoiser(cfg).to(device).train()
            runs[path] = (model, make_optimizer(model, lr=1e-4))
        walls: dict[str, list[float]] = {p: [] for p in paths}
        for i in range(warmup + repeats):
            for path, (model, opt) in runs.items():
                bf16, fused = paths[path]
                gen = torch.Generator().manual_seed(i)
                with network.fused_kernels(model, fused):
                    synchronize(device)
                    t0 = time.perf_counter()
                    train_step(model, opt, diffusion, x0, sparse, gen, aux=aux, bf16=bf16)
                    synchronize(device)
                if i >= warmup:
                    walls[path].append(time.perf_counter() - t0)
        s_per_step = {p: statistics.median(walls[p]) for p in paths}
        fp = s_per_step["fp32"]
        row = {"config": name, "batch": batch, "repeats": repeats, "fp32_s_per_step": fp}
        if "fp32_unfused" in s_per_step:
            row.update(fp32_unfused_s_per_step=s_per_step["fp32_unfused"], speedup_fused_fp32=s_per_step["fp32_unfused"] / fp)
        if "bf16" in s_per_step:
            bf = s_per_step["bf16"]
            row.update(bf16_s_per_step=bf, speedup_bf16=fp / bf, **_bf16_gradient_check(cfg, diffusion, x0, sparse, aux, device))
            if "bf16_unfused" in s_per_step:
                row.update(bf16_unfused_s_per_step=s_per_step["bf16_unfused"], speedup_fused=s_per_step["bf16_unfused"] / bf)
        else:
            row["bf16_note"] = "not timed: no bf16 hardware, model.train trains in fp32 here"
        rows.append(row)
    return rows


def _bf16_gradient_check(cfg: ModelConfig, diffusion, x0: torch.Tensor, sparse: torch.Tensor, aux, device: str) -> dict[str, float]:
    """One loss + gradient of identical weights and noise in fp32 and under bf16 autocast: their cosine."""
    grad = {}
    for path in ("fp32", "bf16"):
        torch.manual_seed(0)
        model = build_denoiser(cfg).to(device).train()
        ctx = torch.autocast(device.split(":")[0], dtype=torch.bfloat16) if path == "bf16" else contextlib.nullcontext()
        with ctx:
            loss = diffusion.training_loss(model, x0, sparse, generator=torch.Generator().manual_seed(7),
                                           timesteps="sampler", aux=aux)
        loss.backward()
        grad[path] = (float(loss.detach()), torch.cat([p.grad.flatten().float() for p in model.parameters()]))
    cos = float(torch.nn.functional.cosine_similarity(grad["fp32"][1], grad["bf16"][1], dim=0))
    return {"grad_cosine_bf16_vs_fp32": cos, "loss_fp32": grad["fp32"][0], "loss_bf16": grad["bf16"][0]}


# ---------------------------------------------------------------------------------- subprocess workers

def _run_worker(kind: str, params: dict[str, Any], timeout: float) -> dict[str, Any]:
    """Run ``python -m model.bench --worker kind`` in a fresh process; its tagged JSON line is the result."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    cmd = [sys.executable, "-m", "model.bench", "--worker", kind, "--worker-params", json.dumps(params)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"status": "failed", "message": f"{kind} worker timed out after {timeout:.0f} s"}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT_TAG):
            out = json.loads(line[len(RESULT_TAG):])
            out["process_s"] = time.perf_counter() - t0
            return out
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
    return {"status": "failed", "message": f"{kind} worker exited {proc.returncode}: {' | '.join(tail)}"}


def _emit(result: dict[str, Any]) -> None:
    print(RESULT_TAG + json.dumps(result), flush=True)


def peak_rss_mb() -> float:
    """This process's peak resident set (MB): VmHWM on Linux (it starts afresh at exec, whereas ru_maxrss
    carries over the RSS the parent had when it forked us), else ru_maxrss."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2 ** 20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KB elsewhere


def memory_worker(params: dict[str, Any]) -> dict[str, Any]:
    """Peak RSS of reconstructing a long recording (runs in a fresh subprocess)."""
    torch.set_num_threads(int(params["threads"]))
    cfg = ModelConfig.from_dict(params["config_dict"])
    device = params.get("device", "cpu")
    rec = _reconstructor(cfg, device)
    base_mb = peak_rss_mb()
    n = int(params["frames"])
    sparse = torch.zeros(n, features.SPARSE_DIM)
    t = time.perf_counter()
    out = rec.run(sparse, steps=params["steps"], batch_windows=params["batch_windows"])
    wall = time.perf_counter() - t
    assert out.local_rot.shape[0] == n
    peak_mb = peak_rss_mb()
    out = {"status": "ok", "frames": n, "steps": params["steps"], "batch_windows": params["batch_windows"],
           "config": params["config"], "device": device, "peak_rss_mb": peak_mb, "rss_after_model_load_mb": base_mb,
           "seconds": wall, "poses_per_s": n / wall}
    if device.startswith("cuda"):
        out["peak_cuda_allocated_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    return out


# ------------------------------------------------------------------------------------------- reporting

def table(rows: list[dict[str, Any]], cols: list[tuple[str, str, str]]) -> str:
    """Rows as a fixed-width text table; cols are (key, header, format)."""
    cells = [[h for _, h, _ in cols]]
    for r in rows:
        cells.append(["-" if r.get(k) is None else format(r[k], f) for k, _, f in cols])
    widths = [max(len(c[i]) for c in cells) for i in range(len(cols))]
    lines = ["  ".join(c[i].rjust(widths[i]) for i in range(len(cols))) for c in cells]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def write_plot(results: dict[str, Any], path: Path) -> None:
    """Throughput (poses/s) vs batch size for every measured (config, dtype), log-log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, runs in results.get("throughput", {}).items():
        for dtype, run in runs.items():
            xs = [b["batch"] for b in run["batches"]]
            ys = [b["poses_per_s"] for b in run["batches"]]
            ax.plot(xs, ys, marker="o", linestyle="-" if dtype == "fp32" else "--", label=f"{name} {dtype}")
    target = results.get("targets", {}).get("poses_per_s")
    if target:
        ax.axhline(target, color="grey", linewidth=0.8, linestyle=":", label=f"target {target:g} poses/s")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("windows per batch")
    ax.set_ylabel("offline throughput (poses/s)")
    m, ld = results["machine"], results["load"]["start"]["loadavg"]
    ax.set_title(f"{m['cpu'][:40]}, {m['threads']} threads, load {ld[0]:.1f}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ main

def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m model.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--json", type=Path, default=None, help="write all results here (default out/bench.json)")
    p.add_argument("--plot", type=Path, default=None, help="throughput-vs-batch PNG (default: beside the JSON)")
    p.add_argument("--quick", action="store_true", help="tiny shapes: checks the harness, not speeds")
    p.add_argument("--hour", action="store_true", help="memory of a 1-hour recording with the default config")
    p.add_argument("--threads", type=int, default=None,
                   help="torch / kernel threads (default: torch's; 1 with --quick)")
    p.add_argument("--steps", type=int, default=5, help="sampling steps (default 5)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per measurement")
    p.add_argument("--batches", default=None, help="comma-separated windows per batch (default 8,32,128)")
    p.add_argument("--only", default=None, help=f"comma-separated sections from {','.join(SECTIONS)}")
    p.add_argument("--skip", default="", help="comma-separated sections to leave out")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--worker-params", default="{}", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker:
        params = json.loads(args.worker_params)
        try:
            _emit({"memory": memory_worker}[args.worker](params))
        except Exception as ex:  # reported by the parent as one line
            _emit({"status": "failed", "message": f"{type(ex).__name__}: {ex}"})
        return 0
    if args.threads or args.quick:  # quick: 1 thread, so a loaded machine cannot stall OpenMP barriers
        torch.set_num_threads(args.threads or 1)
    sections = [s for s in (args.only.split(",") if args.only else SECTIONS) if s and s not in args.skip.split(",")]
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        print(f"unknown section(s) {unknown}; choose from {SECTIONS}", file=sys.stderr)
        return 2

    notes: list[str] = []
    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        msg = (f"CUDA was requested but is not available here (torch {torch.__version__}, "
               f"built with CUDA {torch.version.cuda or 'none'}): no GPU numbers; running the CPU benchmark instead.")
        print("NOTE: " + msg, flush=True)
        notes.append(msg)
        device = "cpu"
    elif device not in ("cpu",) and not device.startswith("cuda"):
        print(f"--device must be cpu or cuda, got {device!r}", file=sys.stderr)
        return 2

    quick = args.quick
    if quick:
        main_name, main_cfg = "mmd", named_config("mmd", latent=16, window=16, blocks=[1, 1, 1, 1, 1])
        second = ("mmd_small", named_config("mmd_small", latent=8, window=16, blocks=[1, 1, 1, 1, 1]), "quick", None)
        agrol_cfg = named_config("agrol", latent=32, mlp_layers=2, window=24)
        batches = [1, 2]
        repeats, budget, mm_n = args.repeats or 1, 0.5, 256
        mem_frames, mem_cfg_name = 1_000, "tiny"
        mem_cfg = named_config("mmd", latent=8, window=16, blocks=[1, 1, 1, 1, 1])
        scan_batches = [1]
    else:
        main_name, main_cfg = "mmd", named_config("mmd")
        second = bundled_config()
        agrol_cfg = named_config("agrol")
        batches = [8, 32, 128]
        repeats, budget, mm_n = args.repeats or 5, 20.0, 2048
        mem_frames = HOUR_FRAMES
        if args.hour:
            mem_cfg_name, mem_cfg = "mmd", main_cfg
        else:
            mem_cfg_name, mem_cfg = "tiny", named_config("mmd", latent=8, window=96, blocks=[1, 1, 1, 1, 1])
        scan_batches = [1, 8]
    if args.batches:
        batches = [int(b) for b in args.batches.split(",") if b]

    results: dict[str, Any] = {
        "version": 1, "quick": quick, "device_requested": args.device, "notes": notes,
        "machine": machine_info(device), "load": {"start": load_info()}, "steps": args.steps,
        "targets": {"poses_per_s": 1000.0, "latency_ms": 250.0, "scan_speedup": 5.0},
        "configs": {}, "throughput": {}, "tables": {},
    }
    ld = results["load"]["start"]
    section_s: dict[str, float] = results.setdefault("section_seconds", {})
    clock = {"name": "", "t": time.perf_counter()}

    out = args.json or (ROOT / "out" / "bench.json")
    out.parent.mkdir(parents=True, exist_ok=True)

    def lap(name: str) -> None:
        """Close the running section's timer (saving what there is so far) and start ``name``'s."""
        if clock["name"]:
            section_s[clock["name"]] = section_s.get(clock["name"], 0.0) + time.perf_counter() - clock["t"]
            out.write_text(json.dumps(results, indent=1) + "\n")  # an interrupted run keeps its finished sections
        clock.update(name=name, t=time.perf_counter())

    print(f"machine: {results['machine']['cpu']} | {results['machine']['usable_cores']} cores | torch "
          f"{torch.__version__} | {torch.get_num_threads()} threads | device {device}")
    print(f"load at start: {ld['loadavg']} ({ld['uptime']})", flush=True)
    if device == "cpu" and not scan_cpu.available():
        print(f"NOTE: compiled scan kernel unavailable ({scan_cpu.unavailable_reason()}); 'fast' = torch path")

    lap("scan")
    if "scan" in sections:
        rows = bench_scan(main_cfg, scan_batches, device, repeats, budget)
        results["tables"]["scan"] = rows
        print("\n== selective scan (ms, median; speed-up vs reference)\n" + table(rows, [
            ("module", "module", "s"), ("B", "B", "d"), ("L", "L", "d"), ("E", "E", "d"), ("path", "path", "s"),
            ("fwd_ms", "fwd ms", ".3f"), ("fwd_speedup", "x", ".1f"), ("fwd_bwd_ms", "fwd+bwd ms", ".3f"),
            ("fwd_bwd_speedup", "x", ".1f")]), flush=True)
        fast = [r for r in rows if r["path"] != "reference"]
        results["scan_summary"] = {
            p: {"min_fwd_speedup": min(r["fwd_speedup"] for r in fast if r["path"] == p),
                "min_fwd_bwd_speedup": min((r["fwd_bwd_speedup"] for r in fast if r["path"] == p
                                            and r["fwd_bwd_speedup"] is not None), default=None)}
            for p in dict.fromkeys(r["path"] for r in fast)}

    lap("model")
    flops: dict[str, dict[str, float]] = {}
    dtypes = (("fp32", torch.float32), ("bf16", torch.bfloat16))
    # the matmul limit is measured before and after the model runs and the better of the two kept, so a
    # burst of load from elsewhere during one of them does not make the fractions exceed 1
    peaks_before = {d: bench_matmul(mm_n, dt, device, repeats) for d, dt in dtypes} if "peak" in sections else {}
    if "peak" in sections or "model" in sections:
        for name, cfg in ((main_name, main_cfg), (second[0], second[1])):
            flops[name] = count_flops(cfg)
        if "agrol" in sections:
            flops["agrol"] = count_flops(agrol_cfg)
    model_runs: list[ModelRun] = []
    if "model" in sections:
        for name, cfg, src, weights in ((main_name, main_cfg, "named_config('mmd'), random weights", None), second):
            entry = results["configs"].setdefault(name, {})
            entry.update(source=src, weights=str(weights.relative_to(ROOT)) if weights else "random",
                         config=cfg.to_dict(), params=flops[name]["params"], flops=flops[name])
            for dtype in ("fp32", "bf16"):
                run = bench_denoiser(name, cfg, device, dtype, batches, args.steps, repeats, budget, weights)
                model_runs.append(run)
                results["throughput"].setdefault(name, {})[dtype] = asdict(run) | {"poses_per_s": run.poses_per_s}
                key = "" if dtype == "fp32" else "_bf16"
                entry[f"poses_per_s{key}"] = run.poses_per_s
                entry[f"latency_ms{key}"] = run.latency_ms
                print(f"\n== {name} ({flops[name]['params'] / 1e6:.2f} M params) {dtype}: batch-1 window "
                      f"({cfg.window} frames, {args.steps} steps) {run.latency_ms:.1f} ms "
                      f"(cpu {run.latency_cpu_ms:.0f} ms)\n" + table(run.batches, [
                          ("batch", "windows/batch", "d"), ("frames", "frames", "d"), ("ms", "ms", ".0f"),
                          ("cpu_ms", "cpu ms", ".0f"), ("poses_per_s", "poses/s", ".0f"),
                          ("window_poses_per_s", "window poses/s", ".0f"),
                          ("poses_per_cpu_s", "poses/cpu-s", ".0f")]), flush=True)
            entry["bf16_vs_fp32"] = bf16_error(cfg, device, args.steps, weights, frames=120 if quick else 600)
            print(f"   bf16 vs fp32 sample difference: {entry['bf16_vs_fp32']}")
    lap("agrol")
    if "agrol" in sections:
        for dtype in ("fp32", "bf16"):
            run = bench_denoiser("agrol", agrol_cfg, device, dtype, batches, args.steps, repeats, budget)
            model_runs.append(run)
            results["throughput"].setdefault("agrol", {})[dtype] = asdict(run) | {"poses_per_s": run.poses_per_s}
            entry = results["configs"].setdefault("agrol", {"config": agrol_cfg.to_dict(),
                                                            "params": count_parameters(build_denoiser(agrol_cfg))})
            entry["poses_per_s" + ("" if dtype == "fp32" else "_bf16")] = run.poses_per_s
            entry["latency_ms" + ("" if dtype == "fp32" else "_bf16")] = run.latency_ms
            print(f"\n== agrol (MLP, window {agrol_cfg.window}) {dtype}: batch-1 window {run.latency_ms:.1f} ms\n"
                  + table(run.batches, [("batch", "windows/batch", "d"), ("frames", "frames", "d"), ("ms", "ms", ".0f"),
                                        ("poses_per_s", "poses/s", ".0f")]), flush=True)
    lap("peak")
    if "peak" in sections:
        peaks = {}
        for d, dt in dtypes:
            after = bench_matmul(mm_n, dt, device, repeats)
            peaks[d] = max(after, peaks_before[d], key=lambda p: p["gflops"])
        frac_rows = []
        for run in model_runs:
            if run.config not in flops:
                continue
            f = flops[run.config]
            for b in run.batches:
                windows = b["batch"]
                achieved = windows * args.steps * f["flops_per_window"] / (b["ms"] / 1e3) / 1e9
                per_cpu = windows * args.steps * f["flops_per_window"] / (b["cpu_ms"] / 1e3) / 1e9
                frac_rows.append(dict(config=run.config, dtype=run.dtype, batch=windows, gflops=achieved,
                                      peak_gflops=peaks[run.dtype]["gflops"],
                                      fraction=achieved / peaks[run.dtype]["gflops"],
                                      fraction_cpu_time=per_cpu / peaks[run.dtype]["gflops_per_cpu_s"]))
        results["peak"] = {"matmul": peaks, "flops": flops, "fraction_of_limit": frac_rows,
                           "method": "FlopCounterMode over the plain-torch forward (matmul, bmm, conv) + "
                                     f"{SCAN_FLOPS_PER_STATE} FLOPs per scan state element and "
                                     f"{SCAN_FLOPS_PER_CHANNEL} per scan channel-step; other elementwise ops "
                                     "uncounted (fractions are lower bounds). fraction: achieved GFLOP/s (wall) / "
                                     "matmul GFLOP/s (wall); fraction_cpu_time: the same per CPU-second of this "
                                     "process, which a loaded machine distorts less"}
        print("\n== compute limit: "
              + ", ".join(f"{d} matmul {p['n']}^3 {p['gflops']:.0f} GFLOP/s" for d, p in peaks.items()))
        for name, f in flops.items():
            print(f"   {name}: {f['flops_per_window'] / 1e9:.3f} GFLOP per window forward "
                  f"({f['scan_flops_per_window'] / f['flops_per_window']:.0%} scan), "
                  f"{f['flops_per_pose_per_step'] / 1e6:.2f} MFLOP per pose per step")
        if frac_rows:
            print(table(frac_rows, [("config", "config", "s"), ("dtype", "dtype", "s"), ("batch", "batch", "d"),
                                    ("gflops", "GFLOP/s", ".1f"), ("peak_gflops", "limit", ".0f"),
                                    ("fraction", "fraction", ".3f"), ("fraction_cpu_time", "per cpu-s", ".3f")]),
                  flush=True)
    if device.startswith("cuda") and "model" in sections:
        results["cuda_graphs"] = [cuda_graph_latency(main_cfg, args.steps, repeats, d) for d in ("fp32", "bf16")]
        print("\n== CUDA graphs (batch-1 window):", results["cuda_graphs"])
    threads = torch.get_num_threads()
    lap("train")
    if "train" in sections:
        train_cfgs = [("mmd_small", second[1] if quick else named_config("mmd_small")), (main_name, main_cfg)]
        # quick: every path on tiny shapes (the harness); else the paths worth timing on this machine
        train_paths = tuple(TRAIN_PATHS) if quick else default_train_paths(device)
        results["train"] = bench_train(train_cfgs, batch=2 if quick else 32, repeats=1 if quick else max(3, repeats),
                                       warmup=1 if quick else 2, device=device, paths=train_paths)
        print(f"\n== train (s per optimiser step, model.train's step, interleaved: {', '.join(train_paths)}; "
              "fused x: the unfused step over the fused one)\n"
              + table(results["train"], [("config", "config", "s"), ("batch", "batch", "d"),
                                         ("fp32_s_per_step", "fp32 s", ".3f"),
                                         ("fp32_unfused_s_per_step", "fp32 unfused s", ".3f"),
                                         ("speedup_fused_fp32", "fp32 fused x", ".2f"),
                                         ("bf16_s_per_step", "bf16 s", ".3f"),
                                         ("bf16_unfused_s_per_step", "bf16 unfused s", ".3f"),
                                         ("speedup_bf16", "bf16 x", ".2f"), ("speedup_fused", "bf16 fused x", ".2f"),
                                         ("grad_cosine_bf16_vs_fp32", "grad cos", ".4f")]), flush=True)
    lap("memory")
    if "memory" in sections:
        params = {"frames": mem_frames, "steps": args.steps if mem_cfg_name == "mmd" else 1, "threads": threads,
                  "device": device,
                  "batch_windows": 16, "config": mem_cfg_name, "config_dict": mem_cfg.to_dict()}
        mem = _run_worker("memory", params, timeout=7200)
        mem["note"] = ("default config, --steps sampling steps" if mem_cfg_name == "mmd" else
                       "tiny model (latent 8, 1 block per stage), 1 step: the recording-sized buffers; "
                       "run with --hour for the default config")
        results["memory"] = mem
        if mem.get("status") == "ok":
            print(f"\n== memory: {mem['frames']} frames, config {mem_cfg_name}, {mem['steps']} steps: peak RSS "
                  f"{mem['peak_rss_mb']:.0f} MB (after model load {mem['rss_after_model_load_mb']:.0f} MB), "
                  f"{mem['seconds']:.1f} s ({mem['poses_per_s']:.0f} poses/s)")
        else:
            print(f"\n== memory: {mem.get('status')}: {mem.get('message')}")

    lap("")
    results["load"]["end"] = load_info()
    print(f"\nload at end: {results['load']['end']['loadavg']}; section seconds: "
          + ", ".join(f"{k} {v:.1f}" for k, v in section_s.items()))
    out.write_text(json.dumps(results, indent=1) + "\n")
    plot = args.plot or out.with_suffix(".png")
    if results["throughput"]:
        write_plot(results, plot)
        results["plot"] = str(plot)
        out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out}" + (f" and {plot}" if results["throughput"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
