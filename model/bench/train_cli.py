"""Seconds per step of `python -m model.train` itself: the marginal time of a long against a short run.

    python -m model.bench.train_cli --data ~/.cache/mmd-data/cache --configs mmd_small,mmd --threads 2 \\
        [--steps 6,30] [--rounds 2] [--json docs/results/bench_train_cli.json]

Why: the issue's targets are for training through the CLI, which adds window sampling, the model frame,
normalisation and the EMA to `train.loop.train_step` (what `python -m model.bench --only train` times). Each
run is a fresh process with the shipped recipe's flags (window frame, bf16, FK losses, batch 32) and no
validation or checkpoint inside the loop; the loop's own wall time ("trained N steps in S s") of an N1-step
and an N2-step run, taken in alternating rounds, gives (S2 - S1) / (N2 - N1): start-up, the first, slower
steps and the export after the loop cancel out.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LOOP_LINE = re.compile(r"trained (\d+) steps in ([0-9.]+) s")
NEVER = str(10 ** 9)


def loop_seconds(config: str, data: str, steps: int, threads: int, out: Path, extra: list[str] | None = None) -> float:
    """Wall seconds of `model.train`'s loop for `steps` steps of `config` (a fresh run folder each time)."""
    cmd = [sys.executable, "-m", "model.train", "--config", config, "--set", "canonical=true", "--data", data,
           "--out", str(out), "--steps", str(steps), "--batch", "32", "--bf16", "--fk-pos", "1", "--fk-vel", "0.1",
           "--threads", str(threads), "--val-every", NEVER, "--val-minutes", NEVER, "--ckpt-every", NEVER,
           "--val-windows", "32", *(extra or [])]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads),
           "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    found = LOOP_LINE.findall(res.stdout)
    if res.returncode != 0 or not found:
        tail = " | ".join((res.stderr or res.stdout).strip().splitlines()[-4:])
        raise RuntimeError(f"model.train --config {config} --steps {steps} failed ({res.returncode}): {tail}")
    n, s = found[-1]
    if int(n) != steps:
        raise RuntimeError(f"model.train ran {n} steps, asked for {steps}")
    return float(s)


def measure(configs: list[str], data: str, short: int, long: int, threads: int, rounds: int,
            extra: list[str] | None = None) -> dict[str, dict]:
    """Per config: the median over rounds of the marginal seconds per step, and every round's loop times."""
    if not 0 < short < long:
        raise ValueError(f"--steps wants two step counts, the first smaller: got {short}, {long}")
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in configs:
            rows = []
            for r in range(rounds):
                a = loop_seconds(name, data, short, threads, Path(tmp) / f"{name}_{r}_a", extra)
                b = loop_seconds(name, data, long, threads, Path(tmp) / f"{name}_{r}_b", extra)
                rows.append({"short_s": a, "long_s": b, "marginal_s_per_step": (b - a) / (long - short)})
            out[name] = {"s_per_step": statistics.median(r["marginal_s_per_step"] for r in rows),
                         "steps": [short, long], "threads": threads, "rounds": rows}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="dataset cache folder (python -m model.corpus.dataset)")
    ap.add_argument("--configs", default="mmd_small,mmd")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", default="6,30", help="the short and the long run's step counts")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        short, long = (int(v) for v in args.steps.split(","))
        res = measure([c for c in args.configs.split(",") if c], args.data, short, long, args.threads, args.rounds)
    except ValueError as e:
        ap.error(str(e))
    for name, r in res.items():
        print(f"{name}: {r['s_per_step']:.3f} s per model.train step (batch 32, {args.threads} threads, "
              f"{long} vs {short} steps, median of {args.rounds})")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
