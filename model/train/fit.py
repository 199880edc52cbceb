"""Under- or overfitting? Validation MPJPE of a run's checkpoint on fixed training and validation windows.

    python -m model.train.fit RUN_DIR [RUN_DIR ...] [--windows 128] [--threads 2] [--per-dataset]

The same metric as the training log's "val MPJPE" (model.train.loop.window_metrics: 5-step sampler, fixed
noise, root from the head) on 128 fixed windows of each split of the run's datasets, for the raw weights.
Training windows as good as validation ones mean the model underfits: more steps or capacity help, more
regularisation does not. With --per-dataset, also each dataset's own windows (Bandai-1 is a small share of
the frames and can underfit while Bandai-2 does not).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..nn.diffusion import Diffusion
from .loop import dataset_windows, load_run, metric_windows, window_metrics


def fit_report(run_dir: str | Path, windows: int = 128, per_dataset: bool = False) -> dict:
    """{"step": n, "train": metrics, "val": metrics} of a run folder's latest checkpoint (raw weights); with
    per_dataset also {"datasets": {name: {"train": ..., "val": ...}}} for each dataset that has windows."""
    from ..corpus.dataset import read_splits
    r = load_run(run_dir)
    metrics = lambda batches: window_metrics(r.model, Diffusion(), batches, r.mean, r.std, "cpu")  # noqa: E731
    out: dict = {"run": str(run_dir), "step": r.step}
    for split in ("train", "val"):
        out[split] = metrics(metric_windows(r.args["data"], read_splits(split, r.datasets), r.config.window, windows))
    if per_dataset:
        each = {s: dataset_windows(r.args["data"], s, r.datasets, r.config.window, windows) for s in ("train", "val")}
        out["datasets"] = {d: {s: metrics(each[s][d]) for s in each} for d in r.datasets
                           if all(d in each[s] for s in each)}
    return out


def _line(label: str, r: dict) -> str:
    return (f"{label}: MPJPE train {r['train']['mpjpe']:.2f} / val {r['val']['mpjpe']:.2f} cm, "
            f"MPJRE {r['train']['mpjre']:.2f} / {r['val']['mpjre']:.2f} deg, "
            f"jitter {r['train']['jitter']:.2f} / {r['val']['jitter']:.2f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--per-dataset", action="store_true", help="also each dataset's own windows")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    for run in args.runs:
        r = fit_report(run, args.windows, args.per_dataset)
        print(_line(f"{run} (step {r['step']})", r))
        for d, rd in r.get("datasets", {}).items():
            print(_line(f"  {d}", rd))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
