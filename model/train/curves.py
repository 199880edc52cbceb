"""Time-to-accuracy curves of training runs: validation MPJPE against wall-clock minutes.

    python -m model.train.curves LABEL=RUN_DIR_OR_LOG ... -o docs/time_to_accuracy.png [--json OUT]

Each RUN is a training run folder (its checkpoint's history), a training log (the "val MPJPE" lines
`model.train` prints) or an earlier `--json` of this tool, whose entry named LABEL keeps its points: a
figure can be redrawn, with new runs added, on a machine that no longer has the old runs. Prints, per
curve, the first minute at which validation MPJPE reached 6, 5 and 4 cm (None: not within the run).
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

THRESHOLDS_CM = (6.0, 5.0, 4.0)
_LINE = re.compile(r"step (\d+) \(([\d.]+) min\): val MPJPE ([\d.]+) cm, MPJRE ([\d.]+) deg, jitter ([\d.]+)"
                   r"(?: \(temperature ([\d.]+)\))?")


def read_curve(path: str | Path, label: str | None = None) -> list[dict]:
    """[{step, minutes, mpjpe, mpjre, jitter, temperature}] from a run folder's checkpoint, a training log or,
    by its label, an entry of an earlier summary json (the sampler's temperature: 1 unless the run was given
    another with --val-temperature)."""
    p = Path(path).expanduser()
    if p.suffix == ".json":
        entry = json.loads(p.read_text()).get(label or "")
        if not entry or "points" not in entry:
            raise ValueError(f"{p}: no curve points under the label {label!r} (summaries keep them since session 11)")
        return entry["points"]
    if p.is_dir():
        from .loop import checkpoint_meta
        history = json.loads(checkpoint_meta(p / "checkpoint.safetensors")["history"])
        return [{"step": h["step"], "minutes": h["time"] / 60, "mpjpe": h["val_mpjpe"], "mpjre": h["val_mpjre"],
                 "jitter": h["val_jitter"], "temperature": h.get("val_temperature", 1.0)}
                for h in history if "val_mpjpe" in h]
    text = p.read_text(errors="replace").replace("\r", "\n")
    return [{"step": int(m[1]), "minutes": float(m[2]), "mpjpe": float(m[3]), "mpjre": float(m[4]),
             "jitter": float(m[5]), "temperature": float(m[6] or 1.0)} for m in _LINE.finditer(text)]


def minutes_to(curve: list[dict], cm: float) -> float | None:
    """First logged minute with validation MPJPE <= cm."""
    return next((round(c["minutes"], 1) for c in curve if c["mpjpe"] <= cm), None)


def plot(curves: dict[str, list[dict]], out: str | Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = (len(curves) + 1) // 2
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8 + 0.22 * rows), dpi=120)
    colours = plt.get_cmap("tab20")
    for i, (label, c) in enumerate(curves.items()):  # 20 distinct colours, every other line dashed
        t = [x["minutes"] for x in c]
        style = dict(color=colours(i % 20), ls="-" if i % 2 == 0 else "--", marker="o", ms=2.5, lw=1.3, label=label)
        axes[0].plot(t, [x["mpjpe"] for x in c], **style)
        axes[1].plot(t, [x["jitter"] for x in c], **style)
    for cm in THRESHOLDS_CM:
        axes[0].axhline(cm, color="grey", lw=0.6, ls=":")
    axes[0].set_ylabel("validation MPJPE [cm]")
    axes[1].set_ylabel("validation jitter [10^2 m/s^3]")
    for ax in axes:
        ax.set_xlabel("wall-clock minutes (one CPU thread per run)")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7.5, frameon=False)  # below, off the curves
    fig.tight_layout(rect=(0, 0.06 * rows / 2 + 0.04, 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.train.curves", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", metavar="LABEL=PATH")
    ap.add_argument("-o", "--out", default="docs/time_to_accuracy.png")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    curves, sources = {}, {}
    for spec in args.runs:
        label, _, path = spec.rpartition("=")
        label = label or Path(path).name
        try:
            curves[label] = read_curve(path, label)
        except ValueError as e:
            ap.error(str(e))
        p = Path(path).expanduser()
        sources[label] = json.loads(p.read_text())[label]["source"] if p.suffix == ".json" else p.name
    summary = {}
    for label, c in curves.items():
        last = c[-1] if c else {}
        summary[label] = {"source": sources[label]}  # the run folder or log under ~/.cache/mmd-runs
        summary[label].update({f"minutes_to_{cm:g}cm": minutes_to(c, cm) for cm in THRESHOLDS_CM})
        summary[label].update(best_mpjpe=min((x["mpjpe"] for x in c), default=None), last=last, points=c)
        print(f"{label}: " + ", ".join(f"{cm:g} cm at {summary[label][f'minutes_to_{cm:g}cm']} min" for cm in THRESHOLDS_CM)
              + f"; best {summary[label]['best_mpjpe']} cm; last {last.get('mpjpe')} cm at {last.get('minutes', 0):.0f} min, step {last.get('step')}")
    print(f"wrote {plot(curves, args.out)}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
