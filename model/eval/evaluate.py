"""Benchmark evaluation: ground-truth takes -> synthetic tracking input -> reconstruction -> Table 1.

    python -m model.eval --weights W --data PATHS... [--json OUT] [--steps K] [--seed S]
                             [--device cpu] [--joint-map MAP] [--split test]
    python -m model.eval --baseline mean_pose --baseline nearest --data bandai:test \
                             --per-joint-png out/per_joint.png

``--data`` takes AMASS .npz files, BVH files, folders of them, or ``bandai:SPLIT`` (``bandai`` alone
uses ``--split``) for the cached Bandai split. Several ``--weights`` / ``--baseline`` are evaluated
side by side on the same takes. For each take the protocol input is synthesised from the ground truth
(``features.sparse_from_motion`` with the male rest joints) and the reconstruction is scored with
``model.metrics`` (definitions there). Takes that fail to load or reconstruct are reported and
skipped. ``--json`` writes the result dict (keys :data:`model.metrics.RESULT_KEYS`) for one method,
or ``{method: result dict}`` for several.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from ..errors import InputError, OptionError
from ..body import features
from . import groups, metrics
from ..body import skeleton
from ..body.motion import Motion

Tensor = torch.Tensor


class Method(Protocol):
    """Anything that reconstructs a body from sparse input: ``Reconstructor`` or a baseline."""

    fps: float

    def run(self, sparse: Tensor, **kwargs: Any) -> Any: ...


@dataclass
class TakeRef:
    """One ground-truth take to evaluate, loaded lazily so a bad file only fails itself."""

    name: str
    load: Callable[[], Motion]


@dataclass
class EvalResult:
    """Averaged metrics plus the detail behind them."""

    metrics: dict[str, float]
    per_joint_pe: np.ndarray  # (22,) cm: per-sequence per-joint mean, averaged over sequences
    per_sequence: list[tuple[str, dict[str, float]]] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)


def _rest() -> Tensor:
    return skeleton.rest_joints("male", dtype=torch.float64)


def _check_pair(recon: Any, gt: Motion) -> None:
    n = gt.num_frames
    if tuple(recon.local_rot.shape) != (n, skeleton.NUM_JOINTS, 3, 3) or tuple(recon.trans.shape) != (n, 3):
        raise InputError(f"{gt.source or 'take'}: reconstruction has {tuple(recon.local_rot.shape)} rotations / "
                         f"{tuple(recon.trans.shape)} translations for {n} ground-truth frames")
    fps = getattr(recon, "fps", gt.fps)
    if abs(float(fps) - float(gt.fps)) > 1e-6:
        raise InputError(f"{gt.source or 'take'}: reconstruction at {fps} fps, ground truth at {gt.fps} fps")


def _positions(recon: Any, gt: Motion, rest: Tensor) -> tuple[Tensor, Tensor]:
    # a performer-scaled skeleton (Motion.scale, model/cleanup/calibrate.py) scales the rest joints
    pred_pos, _ = skeleton.forward_kinematics(recon.local_rot.detach().cpu().double(),
                                              recon.trans.detach().cpu().double(),
                                              rest * float(getattr(recon, "scale", 1.0)))
    gt_pos, _ = skeleton.forward_kinematics(gt.local_rot.double(), gt.trans.double(),
                                            rest * float(getattr(gt, "scale", 1.0)))
    return pred_pos, gt_pos


def evaluate_motion(recon: Any, gt_motion: Motion, rest: Tensor | None = None) -> dict[str, float]:
    """Table-1 metrics of one take (``n_sequences`` = 1).

    ``recon`` is anything with ``local_rot`` (N, 22, 3, 3) and ``trans`` (N, 3) (a
    ``Reconstruction`` or baseline ``Prediction``); both bodies go through forward kinematics with
    the male rest joints (the protocol) unless ``rest`` is given; fps is the ground truth's.
    """
    _check_pair(recon, gt_motion)
    rest = _rest() if rest is None else rest.double()
    pred_pos, gt_pos = _positions(recon, gt_motion, rest)
    return metrics.sequence_metrics(pred_pos, gt_pos, recon.local_rot.detach().cpu(), gt_motion.local_rot,
                                    gt_motion.fps)


def joint_errors(recon: Any, gt_motion: Motion, rest: Tensor | None = None) -> np.ndarray:
    """(N, 22) per-frame per-joint position error in cm (for viewport heatmaps)."""
    _check_pair(recon, gt_motion)
    rest = _rest() if rest is None else rest.double()
    return metrics.per_joint_position_error(*_positions(recon, gt_motion, rest))


def sparse_input(gt_motion: Motion, rest: Tensor | None = None) -> Tensor:
    """The protocol's (N, 54) tracking input synthesised from a ground-truth take (male rest joints)."""
    rest = skeleton.rest_joints("male") if rest is None else rest
    return features.sparse_from_motion(gt_motion.local_rot.float(), gt_motion.trans.float(), rest.float())


def reconstruct(method: Method, gt_motion: Motion, *, steps: int | None = None, seed: int = 0,
                **run_kwargs: Any) -> Any:
    """Run ``method`` on the sparse input of ``gt_motion`` (which must be at the method's fps)."""
    if abs(float(method.fps) - float(gt_motion.fps)) > 1e-6:
        raise InputError(f"{gt_motion.source or 'take'} is at {gt_motion.fps} fps, the method wants {method.fps}")
    kwargs = {k: v for k, v in run_kwargs.items() if v is not None}
    with torch.no_grad():
        return method.run(sparse_input(gt_motion), steps=steps, seed=seed, **kwargs)


def evaluate_takes(method: Method, takes: Iterable[TakeRef], *, steps: int | None = None, seed: int = 0,
                   progress: bool = True, desc: str = "evaluate", log: Callable[[str], None] | None = None,
                   cleanup: Any = None, **run_kwargs: Any) -> EvalResult:
    """Reconstruct and score every take; failures are logged and skipped.

    ``cleanup`` (model.cleanup.CleanupOptions) scores the result after the add-on's cleanup, pinned to the
    take's own tracking (floor z = 0, SMPL size: the ground truth's), instead of the method's raw output."""
    takes = list(takes)
    per_seq: list[tuple[str, dict[str, float]]] = []
    per_joint: list[np.ndarray] = []
    failures: list[tuple[str, str]] = []
    bar = _progress(takes, desc, progress)
    say = log or (bar.write if hasattr(bar, "write") else (lambda s: print(s, file=sys.stderr)))
    for take in bar:
        try:
            gt = take.load()
            recon = reconstruct(method, gt, steps=steps, seed=seed, **run_kwargs)
            if cleanup is not None:
                from ..cleanup.clean import clean_motion, targets_from_sparse
                recon = clean_motion(recon, targets_from_sparse(sparse_input(gt)), cleanup)[0]
            m = evaluate_motion(recon, gt)
            pj = joint_errors(recon, gt).mean(axis=0)
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # a bad take must not stop the benchmark
            failures.append((take.name, f"{type(exc).__name__}: {exc}"))
            say(f"skipped {take.name}: {type(exc).__name__}: {exc}")
            continue
        per_seq.append((take.name, m))
        per_joint.append(pj)
    avg = metrics.average_metrics([m for _, m in per_seq])
    pj_mean = np.mean(per_joint, axis=0) if per_joint else np.full(skeleton.NUM_JOINTS, np.nan)
    return EvalResult(avg, pj_mean, per_seq, failures)


def _progress(items: Sequence[Any], desc: str, enabled: bool) -> Any:
    if not enabled:
        return items
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency, but the metrics must not need it
        return items
    return tqdm(items, desc=desc, unit="take", file=sys.stderr)


# ----------------------------------------------------------------------------------------------- data

def file_takes(paths: Sequence[str | Path], *, joint_map: Any = None, fps: float = 60.0) -> list[TakeRef]:
    """Takes for AMASS .npz / BVH files and folders (through ``model.motion_io``)."""
    from ..mocap import io as motion_io

    files = motion_io.iter_motion_files([Path(p) for p in paths])
    return [TakeRef(str(f), (lambda f=f: motion_io.load_motion(f, joint_map=joint_map, fps=fps))) for f in files]


DEFAULT_CACHE = Path("~/.cache/mmd-data/cache")  # python -m model.corpus.dataset --cache default


def split_takes(split: str, *, cache: str | Path | None = None, fps: float = 60.0,
                dataset_name: str = "bandai2") -> list[TakeRef]:
    """Takes of a Bandai split (of Bandai-2 or Bandai-1) from the ``model.corpus`` cache, each loaded only
    when evaluated."""
    from ..corpus import dataset

    root = Path(cache or DEFAULT_CACHE).expanduser()
    if not (root / "takes").is_dir():
        raise FileNotFoundError(f"{root}: no Bandai cache (build it with python -m model.corpus.dataset --cache {root})")

    def load(stem: str) -> Motion:
        found = dataset.load_split_motions(root, [stem])
        if not found:
            raise FileNotFoundError(f"{stem}: not in the cache {root}")
        m = found[0]
        if abs(m.fps - fps) > 1e-9:
            from ..mocap.resample import resample_motion
            m = resample_motion(m, fps)
        return m

    prefix = "bandai" if dataset_name == "bandai2" else dataset_name
    return [TakeRef(f"{prefix}:{stem}", (lambda s=stem: load(s)))
            for stem in dataset.read_split(split, dataset=dataset_name)]


def resolve_data(specs: Sequence[str], *, split: str = "test", joint_map: Any = None,
                 fps: float = 60.0, cache: str | Path | None = None) -> list[TakeRef]:
    """``--data`` values -> takes: ``bandai[:SPLIT]`` (= ``bandai2[:SPLIT]``, Bandai-2) or ``bandai1[:SPLIT]``
    for a cached split, anything else a file/folder."""
    takes: list[TakeRef] = []
    paths: list[str] = []
    for spec in specs:
        name, _, sub = spec.partition(":")
        if name in ("bandai", "bandai2", "bandai1"):
            takes += split_takes(sub or split, cache=cache, fps=fps,
                                 dataset_name="bandai1" if name == "bandai1" else "bandai2")
        else:
            paths.append(spec)
    if paths:
        takes += file_takes(paths, joint_map=joint_map, fps=fps)
    return takes


def evaluate_files(method: Method | str | Path | None, paths: Sequence[str | Path], *, joint_map: Any = None,
                   steps: int | None = None, seed: int = 0, device: str = "cpu", split: str = "test",
                   cache: str | Path | None = None, progress: bool = True, **run_kwargs: Any) -> dict[str, float]:
    """Table-1 metrics over files / folders / ``bandai:SPLIT``. ``method`` is a loaded method, or weights
    for ``Reconstructor`` (None: its default weights)."""
    if method is None or isinstance(method, (str, Path)):
        method = load_reconstructor(method, device)
    takes = resolve_data([str(p) for p in paths], split=split, joint_map=joint_map, fps=method.fps, cache=cache)
    return evaluate_takes(method, takes, steps=steps, seed=seed, progress=progress, **run_kwargs).metrics


def load_reconstructor(weights: str | Path | None, device: str = "cpu") -> Method:
    from ..nn.inference import Reconstructor

    return Reconstructor(weights=None if weights is None else str(weights), device=device)


def build_baseline(name: str, *, cache: str | Path | None = None, train: Sequence[str] = ("bandai:train",),
                   joint_map: Any = None, fps: float = 60.0, data_cache: str | Path | None = None,
                   log: Callable[[str], None] = print) -> Method:
    """Load a fitted baseline from ``cache`` (.npz) when it exists, else fit it on ``train`` (and save it there)."""
    from . import baselines

    if cache is not None and Path(cache).is_file():
        b = baselines.load_baseline(cache)
        if b.name != name:
            raise OptionError(f"{cache} holds a {b.name} baseline, not {name}")
        return b
    takes = resolve_data(list(train), split="train", joint_map=joint_map, fps=fps, cache=data_cache)

    def motions() -> Iterator[Motion]:
        for t in takes:
            try:
                yield t.load()
            except Exception as exc:
                log(f"baseline {name}: skipped training take {t.name}: {type(exc).__name__}: {exc}")

    log(f"fitting baseline {name} on {len(takes)} training takes")
    b = baselines.fit_baseline(name, motions(), fps=fps)
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        b.save(cache)
    return b


# ----------------------------------------------------------------------------------------------- plot

def plot_per_joint(per_joint: dict[str, np.ndarray], out: str | Path, title: str = "Per-joint position error") -> Path:
    """Grouped bar chart of per-joint mean position error (cm), one colour per method, saved as PNG."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = list(per_joint)
    x = np.arange(skeleton.NUM_JOINTS)
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(12, 4.5), dpi=100)
    try:
        for i, n in enumerate(names):
            vals = np.asarray(per_joint[n], dtype=float)
            ax.bar(x - 0.4 + width * (i + 0.5), vals, width, label=f"{n} (mean {np.nanmean(vals):.2f})")
        ax.set_xticks(x)
        ax.set_xticklabels(skeleton.JOINT_NAMES, rotation=60, ha="right", fontsize=8)
        ax.set_ylabel("mean position error [cm]")
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out)
    finally:
        plt.close(fig)
    return out


# ------------------------------------------------------------------------------------------------ CLI

def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def result_json(result: dict[str, float]) -> dict[str, Any]:
    """Exactly :data:`metrics.RESULT_KEYS`, NaN as null."""
    return {k: _json_value(int(result[k]) if k in ("n_sequences", "n_frames") else float(result[k]))
            for k in metrics.RESULT_KEYS}


def grouped_json(grouped: dict[str, dict[str, dict[str, float]]]) -> dict[str, dict[str, Any]]:
    """{key: {group: metrics}} (``groups.group_metrics`` per key) -> the ``groups`` entry of a result JSON."""
    return {k: {g: result_json(m) for g, m in by.items()} for k, by in grouped.items()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model.eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", action="append", default=[], metavar="W",
                   help="model weights (repeat to compare several); default: the Reconstructor's default weights")
    p.add_argument("--baseline", action="append", default=[], choices=["mean_pose", "nearest"],
                   help="evaluate a trivial baseline (repeatable)")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH",
                   help="AMASS .npz / BVH files, folders, bandai[:SPLIT] (Bandai-2) or bandai1[:SPLIT] (Bandai-1)")
    p.add_argument("--split", default="test", help="split used by a bare --data bandai (default: test)")
    p.add_argument("--json", metavar="OUT", help="write the results as JSON")
    p.add_argument("--per-joint-png", metavar="OUT.png", help="per-joint error bar chart of every method")
    p.add_argument("--steps", type=int, default=None, help="sampling steps (default: the model's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sampler", default=None, help="sampler passed to Reconstructor.run (default: its own)")
    p.add_argument("--overlap", type=int, default=None, help="window overlap passed to Reconstructor.run")
    p.add_argument("--temperature", type=float, default=None,
                   help="sampler noise scale passed to Reconstructor.run (default: the weights' own)")
    p.add_argument("--cleanup", action="store_true",
                   help="score after the add-on's default cleanup (head and hands pinned to the tracking, "
                        "feet planted on z = 0), not the raw output")
    p.add_argument("--device", default="cpu")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help=f"Bandai cache of model.dataset for bandai[:SPLIT] (default: {DEFAULT_CACHE})")
    p.add_argument("--joint-map", default=None, metavar="MAP", help="joint map for BVH files (model.motion_io)")
    p.add_argument("--train-data", nargs="+", default=["bandai:train"], metavar="PATH",
                   help="training takes the baselines are fitted on (default: bandai:train)")
    p.add_argument("--baseline-cache", default=None, metavar="DIR",
                   help="folder for fitted baselines (<name>.npz): loaded when present, written otherwise")
    p.add_argument("--limit", type=int, default=None, help="evaluate only the first N takes")
    p.add_argument("--per-sequence", action="store_true", help="also print every take's MPJPE / jitter")
    p.add_argument("--group", action="append", default=[], choices=list(groups.GROUP_KEYS), metavar="KEY",
                   help="also print means per group of Bandai takes: content (action), style, pair, or seen "
                        "(whether the take's (action, style) pair is in the training split); repeatable; "
                        "--json then carries them under 'groups'")
    p.add_argument("--no-progress", action="store_true")
    return p


def _cleanup_options() -> Any:
    from ..cleanup.clean import CleanupOptions
    return CleanupOptions()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    methods: dict[str, Method] = {}
    for w in args.weights:
        name = Path(w).stem
        while name in methods:
            name += "'"
        methods[name] = load_reconstructor(w, args.device)
    for b in args.baseline:
        cache = Path(args.baseline_cache) / f"{b}.npz" if args.baseline_cache else None
        methods[b] = build_baseline(b, cache=cache, train=args.train_data, joint_map=args.joint_map,
                                    data_cache=args.cache, log=lambda s: print(s, file=sys.stderr))
    if not methods:
        methods["mmd"] = load_reconstructor(None, args.device)

    fps_set = {float(m.fps) for m in methods.values()}
    if len(fps_set) != 1:
        print(f"methods disagree on fps: {sorted(fps_set)}", file=sys.stderr)
        return 2
    takes = resolve_data(args.data, split=args.split, joint_map=args.joint_map, fps=fps_set.pop(), cache=args.cache)
    if args.limit is not None:
        takes = takes[: args.limit]
    if not takes:
        print("no takes found in --data", file=sys.stderr)
        return 1

    results: dict[str, EvalResult] = {}
    for name, method in methods.items():
        results[name] = evaluate_takes(method, takes, steps=args.steps, seed=args.seed,
                                       progress=not args.no_progress, desc=name,
                                       sampler=args.sampler, overlap=args.overlap, temperature=args.temperature,
                                       cleanup=_cleanup_options() if args.cleanup else None)
    print(metrics.format_table({n: r.metrics for n, r in results.items()}))
    for name, r in results.items():
        if r.failures:
            print(f"{name}: {len(r.failures)} take(s) failed:", file=sys.stderr)
            for t, err in r.failures:
                print(f"  {t}: {err}", file=sys.stderr)
        if args.per_sequence:
            for t, m in r.per_sequence:
                print(f"{name}  {t}: MPJPE {m['mpjpe']:.2f} cm  jitter {m['jitter']:.2f}")
    seen = groups.training_pairs() if "seen" in args.group else None
    grouped = {n: {k: groups.group_metrics(r.per_sequence, k, seen) for k in args.group} for n, r in results.items()}
    for name, by_key in grouped.items():
        for k, g in by_key.items():
            print(groups.format_groups(g, k, name if len(results) > 1 else ""))
    if args.json:
        out = {n: result_json(r.metrics) for n, r in results.items()}
        for n in out if args.group else ():
            out[n]["groups"] = grouped_json(grouped[n])
        payload = next(iter(out.values())) if len(out) == 1 else out
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(payload, indent=2) + "\n")
    if args.per_joint_png:
        plot_per_joint({n: r.per_joint_pe for n, r in results.items()}, args.per_joint_png)
    ok = any(r.metrics["n_sequences"] > 0 for r in results.values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
