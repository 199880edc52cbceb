"""How fast each style performs an action: mean wrist speed of a take over its action's mean, by style.

    python -m model.corpus.tempo_stats [--cache ~/.cache/mmd-data/cache] [--dataset bandai1]

What range ``model.train --speed`` should cover: if styles spread an action's speed over 0.3-2x, re-timing by
0.8-1.25x shows the model little of it. Speed folds tempo and amplitude together (a sad wave is slower and
smaller), so it bounds the tempo spread from above. Every split of the dataset is read; nothing is trained or
tuned on it.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import dataset

FPS = 60.0


def wrist_speed(sparse: np.ndarray, fps: float = FPS) -> float:
    """Mean speed (m/s) of the two wrists over a take's frames, from the features' position velocities."""
    vel = sparse[:, 48:54].reshape(-1, 2, 3)  # left, right wrist: p(t) - p(t-1)
    return float(np.linalg.norm(vel, axis=-1).mean() * fps)


def style_ratios(takes: Sequence[tuple[str, float]]) -> dict[str, list[float]]:
    """(stem, speed) pairs -> {style: each of its takes' speed over the mean speed of the take's action}."""
    by_action: dict[str, list[float]] = defaultdict(list)
    named = []
    for stem, v in takes:
        content, style, _ = dataset.parse_take_name(stem)
        by_action[content].append(v)
        named.append((content, style, v))
    out: dict[str, list[float]] = defaultdict(list)
    for content, style, v in named:
        out[style].append(v / float(np.mean(by_action[content])))
    return dict(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.corpus.tempo_stats", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("~/.cache/mmd-data/cache"))
    ap.add_argument("--dataset", default="bandai1", choices=sorted(dataset.DATASETS))
    args = ap.parse_args(argv)
    root = args.cache.expanduser()
    stems = [s for split in ("train", "val", "test") for s in dataset.read_split(split, dataset=args.dataset)
             if (root / "takes" / f"{s}.npz").is_file()]
    if not stems:
        print(f"{root}: no cached take of {args.dataset}", file=sys.stderr)
        return 1
    ratios = style_ratios([(s, wrist_speed(dataset.load_take(root, s)["sparse"])) for s in stems])
    print(f"{args.dataset}: wrist speed over its action's mean, by style ({len(stems)} takes)")
    for style, r in sorted(ratios.items(), key=lambda kv: float(np.mean(kv[1]))):
        print(f"  {style:15s} {np.mean(r):.2f}  ({len(r)} takes, {min(r):.2f}-{max(r):.2f})")
    every = np.concatenate([np.asarray(r) for r in ratios.values()])
    q = np.quantile(every, [0.05, 0.25, 0.5, 0.75, 0.95])
    print("  all takes, 5 / 25 / 50 / 75 / 95 %: " + " / ".join(f"{x:.2f}" for x in q))
    return 0


if __name__ == "__main__":
    sys.exit(main())
