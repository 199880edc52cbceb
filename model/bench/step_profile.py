"""Where a training step's time goes, and variants of a config timed interleaved in one process.

    OMP_NUM_THREADS=1 python -m model.bench.step_profile [--config mmd_mid] [--vary d_state=8] [--rounds 4] [--json F]

Why: choosing what to speed up needs the split of one step by operator (torch.profiler, self time), and a
switch that should shorten the step (a smaller state, a narrower layer) is judged by alternating the two
networks' steps in one process, so any other load on the machine falls on both alike. The step is the
loop's own (`train.loop.train_step`: batch 32, the config's window, FK losses, float32, 1 thread).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from ..nn.diffusion import Diffusion
from ..nn.network import build_denoiser, config_overrides, named_config
from ..train.loop import fk_loss, make_optimizer, train_step


def _setup(name: str, overrides: dict, batch: int):
    torch.manual_seed(0)
    cfg = named_config(name, canonical=True, **overrides)
    model = build_denoiser(cfg)
    x0 = torch.randn(batch, cfg.window, 132, generator=torch.Generator().manual_seed(5))
    sparse = torch.randn(batch, cfg.window, 54, generator=torch.Generator().manual_seed(6))
    aux = fk_loss(torch.zeros(132), torch.ones(132), 1.0, 0.1)
    opt, g = make_optimizer(model, 1e-4), torch.Generator().manual_seed(0)
    return lambda: train_step(model, opt, Diffusion(), x0, sparse, g, aux=aux)


def profile_step(name: str, batch: int = 32, rows: int = 12) -> tuple[list[dict], list[dict]]:
    """Over two steps (after one warm-up): the operators with the most self time (name, share, ms per step),
    and the batched matmuls (the grouped in/out projections) by shape with their GFLOP/s, slowest first."""
    step, profiled = _setup(name, {}, batch), 2
    step()
    with torch.profiler.profile(record_shapes=True) as prof:
        for _ in range(profiled):
            step()

    def ms_per_step(e) -> float:  # profiler times are microseconds over all profiled steps
        return e.self_cpu_time_total / profiled / 1e3

    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events)
    ops = [{"op": e.key, "share": e.self_cpu_time_total / total, "ms_per_step": ms_per_step(e)} for e in events[:rows]]
    bmm = []
    for e in prof.key_averages(group_by_input_shape=True):
        if e.key == "aten::bmm" and e.self_cpu_time_total > 0 and len(e.input_shapes) >= 2:
            (g, m, k), (_, _, n) = e.input_shapes[0], e.input_shapes[1]
            flops = 2 * g * m * k * n * e.count
            bmm.append({"shape": f"{g}x{m}x{k} @ {k}x{n}", "ms_per_step": ms_per_step(e),
                        "gflops": flops / (e.self_cpu_time_total * 1e-6) / 1e9})
    return ops, sorted(bmm, key=lambda r: -r["ms_per_step"])[:rows]


def time_variants(name: str, variants: dict[str, dict], rounds: int = 4, batch: int = 32) -> dict[str, float]:
    """Median seconds per step of each variant of `name`, the variants' steps alternating (first round: warm-up)."""
    steps = {label: _setup(name, over, batch) for label, over in variants.items()}
    times: dict[str, list[float]] = {label: [] for label in steps}
    for r in range(rounds + 1):
        for label, step in steps.items():
            t0 = time.perf_counter()
            step()
            if r:
                times[label].append(time.perf_counter() - t0)
    return {label: statistics.median(v) for label, v in times.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.bench.step_profile", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="mmd_mid")
    ap.add_argument("--vary", nargs="*", default=[], metavar="KEY=VALUE", help="a variant timed beside the config")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    variants = {args.config: {}}
    for kv in args.vary:  # each KEY=VALUE is a variant of its own
        try:
            variants[kv] = config_overrides([kv])
        except ValueError as e:
            ap.error(f"--vary {e}")
    ops, bmm = profile_step(args.config, args.batch)
    for o in ops:
        print(f"{o['op']:<40} {o['share']:6.1%} {o['ms_per_step']:9.1f} ms/step")
    for b in bmm:
        print(f"bmm {b['shape']:<36} {b['ms_per_step']:9.1f} ms/step {b['gflops']:7.1f} GFLOP/s")
    times = time_variants(args.config, variants, args.rounds, args.batch)
    base = times[args.config]
    for label, s in times.items():
        print(f"{label}: {s:.3f} s/step ({s / base:.3f}x {args.config})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": args.config, "batch": args.batch, "ops": ops, "bmm": bmm, "seconds_per_step": times}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
