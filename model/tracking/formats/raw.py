"""What a reader returns (``RawRecording``: per device the samples as the file wrote them) and the
helpers every reader shares: one-line errors naming file and line, opening a text file."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ...errors import TrackingFormatError
from ...textfile import TextFile, open_text

DEVICES: tuple[str, ...] = ("head", "left", "right")


def _err(path: str, msg: str, line: int | None = None) -> TrackingFormatError:
    return TrackingFormatError(msg, path=path, line=line)


def _short(value: Any, n: int = 40) -> str:
    s = repr(value)
    return s if len(s) <= n else s[: n - 3] + "..."


def _list_names(names: Sequence[str], n: int = 24) -> str:
    shown = ", ".join(names[:n])
    return shown + (f", ... (+{len(names) - n} more)" if len(names) > n else "")


@dataclass
class RawDevice:
    """Samples of one device as stored in the file (file axes, units and time base)."""

    times: np.ndarray  # (M,) float64, file time units (NaN where missing)
    pos: np.ndarray  # (M, 3)
    quat: np.ndarray  # (M, 4) wxyz, not necessarily normalised
    valid: np.ndarray  # (M,) bool: explicit validity flags from the file (finiteness is checked later)
    lines: np.ndarray  # (M,) int: file line (or frame number) of each sample


@dataclass
class RawRecording:
    """What a reader found: devices, how time is given, and hints for auto-detection."""

    path: str
    fmt: str
    devices: dict[str, RawDevice]
    time_key: str = ""  # column/key holding time ("" = none, samples are frames)
    time_units: str | None = None  # fixed by the format (BVH: "s") or by the time column's name
    meta: dict[str, str] = field(default_factory=dict)  # our writers' metadata header, if present
    default_convention: str = "openxr"  # what to assume when the data cannot tell handedness
    warnings: list[str] = field(default_factory=list)


def _parse_meta(line: str) -> dict[str, str]:
    """Our writers' header: ``# mmd-tracking: key=value key=value``."""
    m = re.match(r"\s*#\s*mmd-tracking:?\s*(.*)$", line)
    if not m:
        return {}
    return dict(kv.split("=", 1) for kv in m.group(1).split() if "=" in kv)


_MISSING = {"", "nan", "-nan", "null", "none", "na", "n/a", "-", "?", "nil", "undefined"}


def _open(path: str, what: str) -> TextFile:
    p = Path(path)
    if not p.is_file():
        raise _err(path, "file not found")
    return open_text(path, TrackingFormatError, what)
