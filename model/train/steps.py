"""Where the sampler's error goes: the MPJPE of each step's x0 prediction on fixed windows, and what it was fed.

    python -m model.train.steps WEIGHTS [--data CACHE] [--split val] [--windows 128] [--temperature T] [--json OUT]

The training log's metric (model.train.loop.window_metrics: fixed windows, fixed noise, root from the head)
for the x0 the model predicts at each of the K sampler steps, at the file's own temperature unless given.
Beside it the rms of the x_t each step was fed and the rms the forward process gives at that t, the input
training showed the model (at temperature 0 the sampler starts from zeros and feeds noiseless posterior
means: inputs unlike training's, which ``model.train --chain`` trains on).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from ..errors import InputError
from ..nn.diffusion import Diffusion
from ..nn.weights import load_weights
from .loop import metric_windows, window_metrics


def step_report(weights: str | Path, data: str | Path, split: str = "val", datasets=("bandai2", "bandai1"),
                windows: int = 128, temperature: float | None = None) -> dict:
    """{"temperature", "mpjpe" (the result), "steps": [{"t", "mpjpe", "x_rms", "forward_rms"}, ...]}."""
    from ..corpus.dataset import read_splits
    ck = load_weights(weights)
    model = ck.model.float()
    temp = ck.config.temperature if temperature is None else temperature
    batches = metric_windows(data, read_splits(split, list(datasets)), ck.config.window, windows)
    m = window_metrics(model, Diffusion(), batches, ck.mean, ck.std, "cpu", steps=ck.config.steps,
                       temperature=temp, per_step=True)
    return {"weights": str(weights), "temperature": temp, **m}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights", metavar="WEIGHTS")
    ap.add_argument("--data", default=str(Path.home() / ".cache/mmd-data/cache"), help="the Bandai cache")
    ap.add_argument("--datasets", default="bandai2,bandai1")
    ap.add_argument("--split", default="val", choices=("train", "val"))
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--temperature", type=float, default=None, help="the sampler's noise scale (default: the file's)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, metavar="OUT")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        r = step_report(args.weights, args.data, args.split, args.datasets.split(","), args.windows, args.temperature)
    except (InputError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{args.weights}: temperature {r['temperature']:g}, MPJPE {r['mpjpe']:.3f} cm on {args.windows} "
          f"{args.split} windows")
    for s in r["steps"]:
        print(f"  t {s['t']:>3}: x0 MPJPE {s['mpjpe']:.3f} cm; fed x_t rms {s['x_rms']:.3f} "
              f"(the forward process: {s['forward_rms']:.3f})")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
