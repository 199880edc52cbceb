"""The reliability probe behind the README table: the hand-made bad inputs (test_bad_inputs.py) and the
fuzz suite (test_fuzz_readers.py) run SCALE times its CI budget, outcomes counted per reader.

    python tests/fuzz/probe.py [--scale 3]

Prints one row per reader: inputs tried, loaded clean, loaded with a repair warning, clean one-line
errors, crashes (anything that is not an InputError, or a result that fails the checks).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=1.0, help="multiply the fuzz suite's example budget")
    args = ap.parse_args(argv)
    os.environ["MMD_FUZZ_SCALE"] = str(args.scale)
    sys.path[:0] = [str(HERE), str(HERE.parent), str(HERE.parents[1])]
    import pytest

    import fuzz_support as F

    t0 = time.perf_counter()
    rc = pytest.main(["-q", "-p", "no:cacheprovider", str(HERE / "test_bad_inputs.py"),
                      str(HERE / "test_fuzz_readers.py")])
    tally = dict(F.TALLY)
    readers = sorted({r for r, _, _ in tally})
    kinds = ("ok", "warned", "error", "crash")
    print("\n| reader | hand-made | generated | loaded | repaired (warning) | clean errors | crashes |")
    print("|---|---|---|---|---|---|---|")
    totals = [0] * 6
    for r in readers:
        hand = sum(tally.get((r, "corpus", k), 0) for k in kinds)
        gen = sum(tally.get((r, "fuzz", k), 0) for k in kinds)
        row = [hand, gen] + [sum(tally.get((r, s, k), 0) for s in ("corpus", "fuzz")) for k in kinds]
        totals = [a + b for a, b in zip(totals, row)]
        print(f"| {r} | " + " | ".join(f"{v:,}" for v in row) + " |")
    print("| total | " + " | ".join(f"{v:,}" for v in totals) + " |")
    print(f"({time.perf_counter() - t0:.0f} s, fuzz scale {args.scale:g}, pytest exit {rc})")
    return int(rc)


if __name__ == "__main__":
    raise SystemExit(main())
