"""Which arm of an A/B to ship: every run's checkpoint exported and scored on whole validation splits.

    python -m model.train.select ~/.cache/mmd-runs/s25/control ~/.cache/mmd-runs/s25/lr24e5 \
        assets/mmd_weights.safetensors --set temperature=0.0 overlap=32 --out ~/.cache/mmd-runs/s25/select --jobs 2

A candidate is a run folder (its latest checkpoint is exported, raw or EMA as ``export_checkpoint`` picks, to
``--out/NAME.safetensors`` + ``.json``, the pair that goes to ``assets/``) or a weights file (scored as it is,
e.g. the bundle the arms started from). The rule, fixed before each comparison: **the lowest
mean MPJPE over the ``--data`` splits** (default Bandai-2 and Bandai-1 validation, every take), 5 steps, seed
0. The 128 fixed windows a training log prints are too few to separate arms 0.01-0.05 cm apart.

Writes ``--out/NAME_DATASET_SPLIT.json`` per candidate and split (the metrics with the ``seen`` and ``style``
groups, as ``model.evaluate --group seen --group style --json``) and ``--out/select.json`` (the table, the
rule and the winner).
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

RULE = "lowest mean MPJPE over the data splits (5 steps, seed 0)"
DEFAULT_DATA = ("bandai:val", "bandai1:val")
GROUPS = ("seen", "style")


@dataclass(frozen=True)
class Candidate:
    """One arm: a run folder to export, or a weights file to score as it is."""

    name: str
    source: Path

    @property
    def is_run(self) -> bool:
        return self.source.is_dir()


def candidates(paths: list[str]) -> list[Candidate]:
    """Named by the folder or the file stem; a repeated name gets a numbered suffix. A path that is neither a
    run folder (with ``checkpoint.safetensors``) nor a ``.safetensors`` file is a ValueError naming it."""
    out: list[Candidate] = []
    for p in paths:
        src = Path(p).expanduser()
        if src.is_dir() and not (src / "checkpoint.safetensors").is_file():
            raise ValueError(f"{src}: a run folder without checkpoint.safetensors")
        if not src.is_dir() and not (src.is_file() and src.suffix == ".safetensors"):
            raise ValueError(f"{src}: neither a run folder nor a .safetensors weights file")
        name, k = src.stem if src.is_file() else src.name, 2
        base = name
        while any(c.name == name for c in out):
            name, k = f"{base}_{k}", k + 1
        out.append(Candidate(name, src))
    return out


def split_label(spec: str) -> str:
    """'bandai1:val' -> 'bandai1_val', 'bandai:val' -> 'bandai_val' (the names of the committed eval JSONs)."""
    name, _, split = spec.partition(":")
    return f"{Path(name).stem}_{split}" if split else Path(name).stem


def score(weights: Path, data: list[str], *, cache: str | None = None, steps: int = 5, seed: int = 0,
          progress: bool = True, desc: str = "") -> dict[str, dict]:
    """{split spec: metrics + groups} of one weights file (each split an equal-weight mean over its takes)."""
    from ..eval import evaluate, groups

    method = evaluate.load_reconstructor(weights)
    seen = groups.training_pairs()
    out = {}
    for spec in data:
        takes = evaluate.resolve_data([spec], fps=method.fps, cache=cache)
        if not takes:
            raise ValueError(f"--data {spec}: no takes")
        r = evaluate.evaluate_takes(method, takes, steps=steps, seed=seed, progress=progress,
                                    desc=f"{desc} {spec}".strip())
        res = evaluate.result_json(r.metrics)
        res["groups"] = evaluate.grouped_json({k: groups.group_metrics(r.per_sequence, k, seen) for k in GROUPS})
        out[spec] = res
    return out


def judge(cand: Candidate, out: Path, data: list[str], settings: dict, dtype: str, cache: str | None,
          steps: int, seed: int, threads: int | None, progress: bool) -> dict:
    """Export (a run) and score one candidate; its per-split JSONs go to ``out``."""
    import torch

    from ..nn.weights import read_info
    from .loop import export_checkpoint

    if threads:
        torch.set_num_threads(threads)
    weights = cand.source
    if cand.is_run:
        weights = export_checkpoint(cand.source, out / f"{cand.name}.safetensors", getattr(torch, dtype), settings)
    per_split = score(weights, data, cache=cache, steps=steps, seed=seed, progress=progress, desc=cand.name)
    for spec, res in per_split.items():
        (out / f"{cand.name}_{split_label(spec)}.json").write_text(json.dumps(res, indent=2) + "\n")
    meta = read_info(weights).get("meta", {})
    keep = ("steps", "train_minutes", "cpu_hours", "weights", "val_mpjpe_raw", "val_mpjpe_ema")
    mpjpe = {spec: res["mpjpe"] for spec, res in per_split.items()}
    return {"source": str(cand.source), "weights": str(weights), "mpjpe": mpjpe,
            "mean_mpjpe": sum(mpjpe.values()) / len(mpjpe), "meta": {k: meta[k] for k in keep if k in meta}}


def winner(table: dict[str, dict]) -> str:
    """The rule: the candidate with the lowest mean MPJPE (the first listed on a tie)."""
    return min(table, key=lambda n: table[n]["mean_mpjpe"])


def format_table(table: dict[str, dict], data: list[str]) -> str:
    best = winner(table)
    head = ["candidate", *map(split_label, data), "mean", "steps", "CPU-h", "weights"]
    rows = [head]
    for n, r in table.items():
        m = r["meta"]
        rows.append([n + (" *" if n == best else ""), *(f"{r['mpjpe'][s]:.3f}" for s in data), f"{r['mean_mpjpe']:.3f}",
                     f"{m.get('steps', '-')}", f"{m.get('cpu_hours', '-')}", str(m.get("weights", "-"))])
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines) + f"\n* the rule: {RULE}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model.train.select", description=__doc__.split("\n\n")[0])
    p.add_argument("candidates", nargs="+", metavar="RUN_OR_WEIGHTS",
                   help="run folders (exported from their checkpoint) or .safetensors files (scored as they are)")
    p.add_argument("--out", required=True, metavar="DIR", help="exports, per-split JSONs and select.json go here")
    p.add_argument("--data", nargs="+", default=list(DEFAULT_DATA), metavar="SPEC",
                   help="splits to score (model.evaluate's --data specs; default: %(default)s)")
    p.add_argument("--cache", default=None, metavar="DIR", help="the Bandai cache (default ~/.cache/mmd-data/cache)")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="sampling settings stored in each export (e.g. temperature=0.0 overlap=32)")
    p.add_argument("--export-dtype", choices=("float32", "float16"), default="float16")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads per candidate (default 1)")
    p.add_argument("--jobs", type=int, default=1, help="candidates scored at once, each in its own process")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from ..nn.network import SAMPLING_SETTINGS, config_overrides

    try:
        settings = config_overrides(args.set)
        cands = candidates(args.candidates)
    except ValueError as e:
        ap.error(str(e))
    bad = sorted(set(settings) - set(SAMPLING_SETTINGS))
    if bad:
        ap.error(f"--set takes only the sampling settings {', '.join(SAMPLING_SETTINGS)}, got {', '.join(bad)}")
    out = Path(args.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    job = dict(out=out, data=args.data, settings=settings, dtype=args.export_dtype, cache=args.cache,
               steps=args.steps, seed=args.seed, threads=args.threads)
    table: dict[str, dict] = {}
    try:
        if args.jobs > 1 and len(cands) > 1:  # one process a candidate: torch threads do not share a core well
            with ProcessPoolExecutor(min(args.jobs, len(cands)), mp_context=get_context("spawn")) as pool:
                futures = {c.name: pool.submit(judge, c, progress=False, **job) for c in cands}
                for name, f in futures.items():
                    table[name] = f.result()
                    print(f"{name}: mean MPJPE {table[name]['mean_mpjpe']:.3f} cm", file=sys.stderr)
        else:
            for c in cands:
                table[c.name] = judge(c, progress=not args.no_progress, **job)
    except (ValueError, FileNotFoundError) as e:  # a bad weights file, a missing cache or split
        print(f"error: {e}", file=sys.stderr)
        return 1
    best = winner(table)
    print(format_table(table, args.data))
    (out / "select.json").write_text(json.dumps({"rule": RULE, "data": args.data, "settings": settings,
                                                 "candidates": table, "winner": best}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
