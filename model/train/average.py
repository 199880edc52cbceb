"""A uniform weight average (a "model soup") of exported weights files that continued one parent checkpoint.

    python -m model.train.average ~/.cache/mmd-runs/s26/select/control.safetensors \
        ~/.cache/mmd-runs/s26/select/lr48e5.safetensors --parent assets/mmd_weights.safetensors \
        --out ~/.cache/mmd-runs/s26/select/soup.safetensors

Why: an A/B's two arms both continue the bundle, and only one of them ships, so half of a session's training
is thrown away. Arms fine-tuned from one parent usually sit in one basin, where the mean of their weights is
often at least as good as either (Wortsman et al. 2022, "Model soups"). Whether it is here is for
``model.train.select`` to say: the average is one more candidate scored by the same rule.

Every ingredient must have the same config, normalisation and data; with ``--parent``, each must continue it
(the parent's training segments are a prefix of the ingredient's). The provenance counts the parent's steps
and CPU time once and every ingredient's own continuation on top (``steps``, ``train_minutes``,
``cpu_hours``: the training behind the file), and lists the ingredients; its ``segments`` are the parent's plus
one for the average, so a later run can ``--init`` from it and a later average take it as ``--parent``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from ..errors import WeightsError
from ..nn.weights import Checkpoint, load_weights, save_weights
from .loop import RECIPE_KEYS

TOTALS = ("steps", "train_minutes", "cpu_hours")
PROVENANCE = ("data", "licence", "licence_note", "threads")  # the same in every ingredient, copied once
NESTED = ("ingredients", "parent")  # an ingredient that is itself an average: its provenance stays with it


def check_compatible(first: Checkpoint, other: Checkpoint, path: Path) -> None:
    """Same network, same normalisation, same training data: else a WeightsError naming ``path``."""
    if other.config != first.config:
        a, b = first.config.to_dict(), other.config.to_dict()
        diff = sorted(k for k in a if a[k] != b.get(k))
        raise WeightsError(f"a different config from the first file ({', '.join(diff)})", path=path, field="config")
    if not (torch.equal(other.mean, first.mean) and torch.equal(other.std, first.std)):
        raise WeightsError("a different pose normalisation from the first file (norm.mean / norm.std)", path=path)
    if other.meta.get("data") != first.meta.get("data"):
        raise WeightsError("trained on different data from the first file", path=path, field="meta.data")


def check_continues(parent: dict, meta: dict, path: Path) -> None:
    """The ingredient trained on from the parent: its segments start with all of the parent's."""
    ps, s = parent.get("segments"), meta.get("segments")
    if not ps or not s or s[:len(ps)] != ps or meta.get("steps", 0) < parent.get("steps", 0):
        raise WeightsError("not a continuation of --parent (its training segments do not start with the parent's)",
                           path=path, field="meta.segments")


def soup_meta(metas: list[dict], names: list[str], parent: dict | None) -> dict:
    """Provenance of the average: the training behind it (the parent once, each ingredient's own part on top),
    the recipe keys the ingredients share, and each ingredient's figures with the keys where they differ."""
    base = {k: (parent or {}).get(k, 0) for k in TOTALS}
    totals = {k: base[k] + sum(m.get(k, 0) - base[k] for m in metas) for k in TOTALS}
    totals["train_minutes"] = round(totals["train_minutes"], 1)
    totals["cpu_hours"] = round(totals["cpu_hours"], 2)
    skip = set(TOTALS) | set(PROVENANCE) | {"segments", "weights", "val_mpjpe_raw", "val_mpjpe_ema"}
    shared = {k: v for k, v in metas[0].items()
              if k not in skip and k not in NESTED and all(m.get(k) == v for m in metas[1:])}
    differ = sorted({k for m in metas for k in m} - skip - set(shared))  # e.g. the A/B's lever: lr, batch
    out = {**{k: metas[0][k] for k in PROVENANCE if k in metas[0]}, **totals, **shared,
           "weights": f"uniform average of {len(metas)}",
           "ingredients": [{"file": n, **{k: m.get(k) for k in (*TOTALS, *differ, "weights")}}
                           for n, m in zip(names, metas)]}
    if parent is not None:
        out["parent"] = {k: parent.get(k) for k in TOTALS}
    out["segments"] = soup_segments(metas, parent, out)
    return out


def soup_segments(metas: list[dict], parent: dict | None, soup: dict) -> list[dict]:
    """The training history the average carries on, so that it can be a ``--parent`` or an ``--init`` in turn:
    the part every ingredient shares (the parent's segments, else their common prefix), then one segment up to
    the soup's step count whose recipe is the average: the shared recipe keys and the ingredients."""
    if parent is not None:
        shared = list(parent.get("segments") or [])
    else:
        shared = []
        for segs in zip(*(m.get("segments") or [] for m in metas)):  # up to the shortest list
            if any(s != segs[0] for s in segs[1:]):
                break
            shared.append(segs[0])
    start = shared[-1]["to_step"] if shared else 0
    recipe = {"average": soup["ingredients"], **{k: v for k, v in soup.items() if k in RECIPE_KEYS}}
    return [*shared, {"from_step": start, "to_step": soup["steps"], "recipe": recipe}]


def average(paths: list[Path], parent: Path | None = None) -> tuple[Checkpoint, dict]:
    """The mean of the ingredients' weights (float32) and its provenance."""
    if len(paths) < 2:
        raise ValueError("an average needs two weights files or more")
    cks = [load_weights(p) for p in paths]
    for p, ck in zip(paths[1:], cks[1:]):
        check_compatible(cks[0], ck, p)
    pmeta = None
    if parent is not None:
        pck = load_weights(parent)
        check_compatible(cks[0], pck, parent)
        pmeta = pck.meta
        for p, ck in zip(paths, cks):
            check_continues(pmeta, ck.meta, p)
    states = [ck.model.state_dict() for ck in cks]
    mean_state = {}
    for k, v in states[0].items():
        if v.is_floating_point():
            mean_state[k] = torch.stack([s[k].float() for s in states]).mean(0).to(v.dtype)
        elif all(torch.equal(s[k], v) for s in states[1:]):
            mean_state[k] = v
        else:
            raise WeightsError(f"tensor {k!r} is not floating point and differs between the files", path=paths[1])
    model = cks[0].model
    model.load_state_dict(mean_state)
    meta = soup_meta([ck.meta for ck in cks], [p.name for p in paths], pmeta)
    return Checkpoint(model, cks[0].config, cks[0].mean, cks[0].std, meta), meta


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.train.average", description=__doc__.split("\n\n")[0])
    ap.add_argument("weights", nargs="+", metavar="WEIGHTS", help="exported .safetensors files (two or more)")
    ap.add_argument("--parent", default=None, metavar="WEIGHTS",
                    help="the checkpoint every ingredient continued (its training is counted once)")
    ap.add_argument("--out", required=True, metavar="FILE", help="the averaged .safetensors (+ .json beside it)")
    ap.add_argument("--dtype", choices=("float32", "float16"), default="float16", help="stored dtype (default %(default)s)")
    args = ap.parse_args(argv)
    out = Path(args.out).expanduser()
    paths = [Path(p).expanduser() for p in args.weights]
    if out.suffix != ".safetensors":
        ap.error(f"--out {out}: must end in .safetensors")
    inputs = [p.resolve() for p in paths] + ([Path(args.parent).expanduser().resolve()] if args.parent else [])
    if out.resolve() in inputs:
        ap.error(f"--out {out}: would overwrite an input")
    try:
        ck, meta = average(paths, Path(args.parent).expanduser() if args.parent else None)
    except (ValueError, FileNotFoundError) as e:  # WeightsError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 1
    meta["stored_dtype"] = args.dtype
    save_weights(out, ck.model, ck.config, ck.mean, ck.std, meta, dtype=getattr(torch, args.dtype))
    print(f"{out}: the mean of {len(paths)} ({meta['steps']:,} steps, {meta['cpu_hours']} CPU-hours behind it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
