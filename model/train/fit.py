"""Under- or overfitting? Validation MPJPE of a run's checkpoint on fixed training and validation windows.

    python -m model.train.fit RUN_DIR [RUN_DIR ...] [--windows 128] [--threads 2]

The same metric as the training log's "val MPJPE" (model.train.loop.window_metrics: 5-step sampler, fixed
noise, root from the head) on 128 fixed windows of each split of the run's datasets, for the raw weights.
Training windows as good as validation ones mean the model underfits: more steps or capacity help, more
regularisation does not.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..nn.diffusion import Diffusion
from .loop import load_run, metric_windows, window_metrics


def fit_report(run_dir: str | Path, windows: int = 128) -> dict:
    """{"step": n, "train": metrics, "val": metrics} of a run folder's latest checkpoint (raw weights)."""
    from ..corpus.dataset import read_splits
    r = load_run(run_dir)
    out: dict = {"run": str(run_dir), "step": r.step}
    for split in ("train", "val"):
        batches = metric_windows(r.args["data"], read_splits(split, r.datasets), r.config.window, windows)
        out[split] = window_metrics(r.model, Diffusion(), batches, r.mean, r.std, "cpu")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    for run in args.runs:
        r = fit_report(run, args.windows)
        print(f"{run} (step {r['step']}): MPJPE train {r['train']['mpjpe']:.2f} / val {r['val']['mpjpe']:.2f} cm, "
              f"MPJRE {r['train']['mpjre']:.2f} / {r['val']['mpjre']:.2f} deg, "
              f"jitter {r['train']['jitter']:.2f} / {r['val']['jitter']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
