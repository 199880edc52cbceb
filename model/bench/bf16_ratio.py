"""Is bf16 autocast worth it on this CPU? One training step and one matmul, float32 against bf16, side by side.

    python -m model.bench.bf16_ratio [--config mmd_mid] [--threads 1] [--rounds 2] [--json F]

Why: `model.train --bf16` trains in float32 on a CPU without bf16 matmul hardware
(`nn.ops.cpu_features`); this measures what that decision is worth here. One process, the two paths
alternating step by step (`bench.bench_train` without its unfused path: batch 32, the window frame, the FK
losses), the first round dropped as warm-up.
"""
from __future__ import annotations

import argparse
import json

import torch

from ..nn.network import named_config
from ..nn.ops import cpu_features
from .bench import bench_train


def measure(config: str, rounds: int, matmul_seconds: float = 1.0) -> dict:
    """bench_train's fp32 and bf16 paths for one config (one warm-up round), and one matmul in each dtype."""
    row = bench_train([(config, named_config(config, canonical=True))], batch=32, repeats=rounds, warmup=1,
                      paths=("fp32", "bf16"))[0]
    step = {"fp32": row["fp32_s_per_step"], "bf16": row["bf16_s_per_step"]}
    mm = {k: cpu_features.matmul_gflops(d, seconds=matmul_seconds) for k, d in (("fp32", torch.float32), ("bf16", torch.bfloat16))}
    return {"cpu": cpu_features.cpu_info()[0], "native_bf16_matmul": cpu_features.native_bf16_matmul(),
            "config": config, "threads": torch.get_num_threads(), "step_s": step,
            "step_ratio_bf16_over_fp32": step["bf16"] / step["fp32"], "matmul256_gflops": mm,
            "grad_cosine_bf16_vs_fp32": row["grad_cosine_bf16_vs_fp32"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.bench.bf16_ratio", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="mmd_mid")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = measure(args.config, args.rounds)
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
