"""The fuzz suite: every reader and the weights loader fed generated bad input (hypothesis, fixed seed and
example budget: deterministic and fast), plus the hand-made corpus of bad inputs as regression cases.
``fuzz_support`` (seeds, mutations, the outcome check) is importable from the test modules here."""
from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
