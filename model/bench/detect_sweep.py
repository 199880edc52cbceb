"""How often auto-detection reads a recording right: synthetic recordings of many Bandai takes.

    python -m model.bench.detect_sweep [--cache ~/.cache/mmd-data/cache] [--split train val] [--every 20]

Each take's head and wrist joints are written as a device recording (``write_device_recording``: CSV, 72 Hz,
no header) in each of the given conventions with each of the given device offsets, read back with
``load_tracking(convention="auto", offsets="auto")``, and the guesses compared with what was written. A wrong
guess with confidence >= 0.7 is a silent one (no warning reaches the user). Training and validation takes
only: detection has nothing trained, but its cues were tuned on what this prints.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from ..body.motion import Motion
from ..tracking import recording
from ..tracking.synth import motion_transforms

WARN_BELOW = 0.7  # recording.load_tracking warns below this convention confidence


def sweep(motions: Sequence[tuple[str, Motion]], conventions: Sequence[str], offsets: Sequence[str],
          progress: bool = True) -> dict[tuple[str, str], dict]:
    """Per (convention, offsets): takes, wrong conventions / offsets, silent wrong conventions, warnings
    and up to three examples of a wrong convention (take, how)."""
    from tqdm import tqdm

    out = {(c, o): {"takes": 0, "convention_wrong": 0, "silent": 0, "offsets_wrong": 0, "warned": 0,
                    "examples": []} for c in conventions for o in offsets}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "recording.csv"
        for name, motion in tqdm(motions, desc="detect", unit="take", disable=not progress, file=sys.stderr):
            m = motion_transforms(motion)
            for (conv, off), row in out.items():
                recording.write_device_recording(m[:, 0], m[:, 1], m[:, 2], path, "csv", convention=conv,
                                                 rate_hz=72.0, offsets=off, metadata=False)
                info = recording.load_tracking(path, offsets="auto").info
                conf = float(info.get("convention_confidence", 1.0))
                row["takes"] += 1
                row["offsets_wrong"] += info["offsets"] != off
                row["warned"] += conf < WARN_BELOW
                if info["convention"] != conv:
                    row["convention_wrong"] += 1
                    row["silent"] += conf >= WARN_BELOW
                    if len(row["examples"]) < 3:
                        row["examples"].append((name, info["convention_how"]))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default="~/.cache/mmd-data/cache", help="dataset cache (python -m model.corpus.dataset)")
    ap.add_argument("--split", nargs="+", default=["train", "val"], choices=["train", "val"])
    ap.add_argument("--datasets", default="bandai2,bandai1")
    ap.add_argument("--every", type=int, default=20, help="every Nth take of the splits")
    ap.add_argument("--conventions", nargs="+", default=["unity", "openxr"])
    ap.add_argument("--offsets", nargs="+", default=["quest", "none"])
    args = ap.parse_args(argv)
    from ..corpus import dataset

    stems = [s for split in args.split for s in dataset.read_splits(split, args.datasets.split(","))][::max(1, args.every)]
    motions = [(m.source or str(i), m) for i, m in enumerate(dataset.load_split_motions(Path(args.cache).expanduser(), stems))]
    res = sweep(motions, args.conventions, args.offsets)
    print("| written as | takes | convention wrong | of them silent (confidence >= 0.7) | offsets wrong | warned |")
    print("|---|---|---|---|---|---|")
    for (conv, off), r in res.items():
        print(f"| {conv}, {off} | {r['takes']} | {r['convention_wrong']} | {r['silent']} | {r['offsets_wrong']} | {r['warned']} |")
    for (conv, off), r in res.items():
        for name, how in r["examples"]:
            print(f"wrong ({conv}, {off}): {Path(name).stem}: {how}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
