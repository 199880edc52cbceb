"""Readers and writers for VR tracking files, in the file's own axes, units and time base.

Pure Python + numpy (no torch): importing this must work inside Blender without torch.
model/tracking.py turns what these readers return into a ``Tracking`` (conventions, units, offsets,
resampling); the writers here take arrays that model/tracking.py has already converted back.

Readers return a ``RawRecording``: per device (``head``, ``left``, ``right``) the sample times, positions
and scalar-first (w, x, y, z) quaternions exactly as written in the file, plus explicit validity flags
and the file line of each sample (for error messages). Supported:

- CSV/TSV (delimiter sniffed): *wide* (one row per frame, columns like ``head_pos_x``, ``HeadPosX``,
  ``head.position.x``, ``left_controller_rot_w``, ``controller_right_qx``) and *long* (one row per device
  sample: time, device, px, py, pz, qx, qy, qz, qw), or any layout through an explicit ``mapping``;
- JSON Lines (or one JSON array) of frames: ``{"time": t, "head": {"position": [x,y,z], "rotation":
  [x,y,z,w]}, ...}`` and the OpenVR ``mDeviceToAbsoluteTracking`` 3x4 row-major matrix form;
- BVH whose joints are the tracked devices (``bvh_devices`` / ``devices_bvh``, written by model/mocap/bvh.py).

Every problem with a file raises ``TrackingFormatError`` with one line naming file, line and field.
Reading is header-first and streaming (``model/textfile.py``): binary junk is refused after 8 KB, a
header without tracking columns after its first line, and rows go straight into float64 arrays (about
the file's size in memory). A short or open-quoted last CSV row, or an invalid last JSON line (a logger
killed mid-write), is dropped with a warning; anywhere else it is an error naming the line.
"""
from __future__ import annotations

import csv
import io
import itertools
import json
import math
import re
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

# numpy rotation helpers (matrices act on column vectors; quaternions scalar-first w, x, y, z); also
# public names of this module (tests and tools import them from here)
from ..errors import TrackingFormatError
from ..textfile import TextFile, open_text
from ..mocap import bvh as bvh_mod
from ..geom.rotations_np import matrix_to_euler, matrix_to_quat, quat_to_matrix

DEVICES: tuple[str, ...] = ("head", "left", "right")


def _err(path: str, msg: str, line: int | None = None) -> TrackingFormatError:
    return TrackingFormatError(msg, path=path, line=line)


def _short(value: Any, n: int = 40) -> str:
    s = repr(value)
    return s if len(s) <= n else s[: n - 3] + "..."


def _list_names(names: Sequence[str], n: int = 24) -> str:
    shown = ", ".join(names[:n])
    return shown + (f", ... (+{len(names) - n} more)" if len(names) > n else "")


def matrix_to_euler_zxy(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) degrees (z, x, y) with R = Rz(z) @ Rx(x) @ Ry(y); x in [-90, 90]."""
    return matrix_to_euler(m, "ZXY")


# --------------------------------------------------------------------------------------------------
# raw recording
# --------------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------------
# name recognition, shared by CSV columns, JSON keys and BVH joints
# --------------------------------------------------------------------------------------------------

_HEAD_TOKENS = {"head", "hmd", "headset", "centereye", "camera", "maincamera", "eye", "eyes"}
_LEFT_TOKENS = {"left", "l", "lefthand", "leftcontroller", "lhand", "lcontroller", "ltouch", "lh",
                "lefthandcontroller", "leftwrist", "lwrist"}
_RIGHT_TOKENS = {"right", "r", "righthand", "rightcontroller", "rhand", "rcontroller", "rtouch", "rh",
                 "righthandcontroller", "rightwrist", "rwrist"}
_POS_TOKENS = {"pos", "position", "p", "loc", "location", "translation", "trans", "positions"}
_ROT_TOKENS = {"rot", "rotation", "quat", "quaternion", "q", "orientation", "ori", "orient", "rotations"}
_COMPS = ("x", "y", "z", "w")
_TIME_TOKENS = {"time", "timestamp", "t", "ts", "seconds", "sec", "secs", "elapsed", "stamp"}
_FRAME_TOKENS = {"frame", "frames", "frameindex", "framecount", "framenumber", "index", "idx", "sample"}
_DEVICE_COL_TOKENS = {"device", "name", "tracker", "role", "node", "id", "joint", "object", "source",
                      "target", "part", "bodypart", "label", "type", "controller", "hand", "devicename"}
_UNIT_TOKENS = {"s": "s", "sec": "s", "secs": "s", "seconds": "s", "ms": "ms", "msec": "ms", "millis": "ms",
                "milliseconds": "ms", "us": "us", "usec": "us", "micros": "us", "microseconds": "us",
                "ns": "ns", "nsec": "ns", "nanos": "ns", "nanoseconds": "ns"}


def name_tokens(name: str) -> list[str]:
    """Split a column/key name into lowercase tokens: ``HMDPosX`` -> [hmd, pos, x]."""
    s = re.sub(r"([a-z0-9])([A-Z])", r"\1 \2", str(name))
    s = re.sub(r"([A-Z]+)([A-Z][a-z])", r"\1 \2", s)
    return [t for t in re.split(r"[^A-Za-z0-9]+", s.lower()) if t]


def device_of(tokens: Iterable[str]) -> str | None:
    """Which tracked device a set of name tokens refers to (None if none or ambiguous)."""
    toks = set(tokens)
    found = set()
    if toks & _HEAD_TOKENS:
        found.add("head")
    if toks & _LEFT_TOKENS:
        found.add("left")
    if toks & _RIGHT_TOKENS:
        found.add("right")
    if len(found) == 2 and "head" in found and "camera" in toks:  # "left camera" etc. is not the HMD
        found.discard("head")
    return found.pop() if len(found) == 1 else None


def device_of_value(value: str) -> str | None:
    """Device from a long-layout value: head/hmd, left/left_controller/LeftHand/l, ``/user/hand/left``."""
    return device_of(name_tokens(value))


def _classify_column(name: str) -> tuple[str | None, str | None, str | None]:
    """(device, quantity 'pos'/'rot', component x/y/z/w) of a wide-layout column, None where unknown."""
    toks = name_tokens(name)
    if not toks:
        return None, None, None
    dev = device_of(toks[:-1]) if len(toks) > 1 else None
    last = toks[-1]
    qty = None
    comp = None
    if last in _COMPS:
        comp = last
        rest = toks[:-1]
    elif len(last) >= 2 and last[-1] in _COMPS and last[:-1] in (_POS_TOKENS | _ROT_TOKENS):
        comp = last[-1]
        rest = toks[:-1] + [last[:-1]]
    else:
        return dev, None, None
    rs = set(rest)
    if rs & _ROT_TOKENS:
        qty = "rot"
    elif rs & _POS_TOKENS:
        qty = "pos"
    elif comp == "w":
        qty = "rot"
    else:
        qty = "pos?"  # bare x/y/z: a position unless the device also has rotation x/y/z without a name
    if dev is None:
        dev = device_of(rest)
    return dev, qty, comp


def _is_time_name(name: str) -> int:
    """2 for a time column, 1 for a frame-number column, 0 otherwise."""
    toks = name_tokens(name)
    if not toks or device_of(toks) is not None:
        return 0
    ts = set(toks)
    if ts & _TIME_TOKENS or (len(toks) == 1 and toks[0] in _UNIT_TOKENS and toks[0] != "s"):
        return 2
    if ts & _FRAME_TOKENS:
        return 1
    return 0


def _time_units_from_name(name: str) -> str | None:
    toks = name_tokens(name)
    for t in reversed(toks):
        if t in _UNIT_TOKENS and not (t == "s" and len(toks) == 1):
            return _UNIT_TOKENS[t]
    if set(toks) & _FRAME_TOKENS and not set(toks) & _TIME_TOKENS:
        return "frames"
    return None


# --------------------------------------------------------------------------------------------------
# CSV / TSV
# --------------------------------------------------------------------------------------------------

_MISSING = {"", "nan", "-nan", "null", "none", "na", "n/a", "-", "?", "nil", "undefined"}


def _open(path: str, what: str) -> TextFile:
    p = Path(path)
    if not p.is_file():
        raise _err(path, "file not found")
    return open_text(path, TrackingFormatError, what)


def _content_lines(lines: Iterable[tuple[int, str]], meta: dict[str, str]) -> Iterator[tuple[int, str]]:
    """Lines that are neither blank nor comments (# or //); our metadata header goes into ``meta``."""
    for n, s in lines:
        t = s.lstrip()
        if not t:
            continue
        if t.startswith("#") or t.startswith("//"):
            meta.update(_parse_meta(s))
            continue
        yield n, s


def _sniff_delimiter(header: str) -> str | None:
    counts = {d: header.count(d) for d in (",", "\t", ";", "|")}
    best = max(counts, key=lambda d: counts[d])
    return best if counts[best] > 0 else None  # None = runs of whitespace


def _split_line(s: str, delim: str | None) -> tuple[list[str], str | None]:
    """(cells, problem) of one line: csv quoting within the line; a quote left open is a problem (a tracking
    file never continues a field on the next line), so is a line the csv module refuses."""
    if delim is None:
        return s.split(), None
    if '"' not in s:
        return [c.strip() for c in s.split(delim)], None
    if s.count('"') % 2:
        return [c.strip() for c in s.split(delim)], "unclosed quote (\")"
    try:
        row = next(csv.reader([s], delimiter=delim, skipinitialspace=True))
    except csv.Error as e:
        return [], f"malformed CSV ({e})"
    return [c.strip() for c in row], None


def _number(path: str, cell: str, line: int, col: str, decimal_comma: bool) -> float:
    s = cell.strip().strip('"').strip()
    if s.lower() in _MISSING:
        return math.nan
    if decimal_comma and "," in s and "." not in s:
        s = s.replace(",", ".")
    try:
        return float(s)
    except ValueError:
        raise _err(path, f"column {col!r}: non-numeric value {_short(cell)}", line) from None


_WIDE_KEYS = tuple(f"{d}.{q}.{c}" for d in DEVICES for q, cs in (("pos", "xyz"), ("rot", "xyzw")) for c in cs)
_LONG_KEYS = ("device",) + tuple(f"{q}.{c}" for q, cs in (("pos", "xyz"), ("rot", "xyzw")) for c in cs)
MAPPING_KEYS: tuple[str, ...] = ("time",) + _WIDE_KEYS + _LONG_KEYS + tuple(f"device.{d}" for d in DEVICES)


def _resolve_column(path: str, header: list[str], key: str, col: Any, line: int) -> int:
    if isinstance(col, (int, np.integer)) and not isinstance(col, bool):
        if not 0 <= int(col) < len(header):
            raise _err(path, f"mapping[{key!r}] = {col}: column index out of range (file has {len(header)} columns)", line)
        return int(col)
    if col in header:
        return header.index(col)
    low = [h.lower() for h in header]
    if str(col).lower() in low:
        return low.index(str(col).lower())
    raise _err(path, f"mapping[{key!r}] = {col!r}: no such column; found: {_list_names(header)}", line)


def read_csv(path: str, mapping: Mapping[str, Any] | None = None) -> RawRecording:
    """Read a wide or long CSV/TSV tracking file (see module docstring).

    Header first and streaming: the header decides the layout and columns (a file whose first line is not
    a tracking header is refused before the rest is read), then each row goes straight into one float64
    array of the columns used, so memory stays near 8 bytes per value kept.
    """
    path = str(path)
    meta: dict[str, str] = {}
    mapping = dict(mapping or {})
    for k in mapping:
        if k not in MAPPING_KEYS:
            raise TrackingFormatError(f"mapping key {k!r} is not one of: time, <dev>.pos.x..z, <dev>.rot.x..w "
                                      "(dev = head/left/right), device, pos.x..z, rot.x..w, device.<dev>")
    with _open(path, "a CSV/TSV tracking file") as f:
        lines = _content_lines(f.lines(), meta)
        first = next(lines, None)
        if first is None:
            raise _err(path, "file is empty (no header, no data)")
        header_line, header_text = first
        delim = _sniff_delimiter(header_text)
        header, problem = _split_line(header_text, delim)
        if problem:
            raise _err(path, f"header: {problem}", header_line)
        rows: Iterable[tuple[int, str]] = lines
        if all(_looks_number(h) for h in header):
            if not mapping:
                raise _err(path, "no header row: the first line holds numbers; name the columns or pass mapping= "
                           "with 0-based column indices", header_line)
            header = [f"column{i}" for i in range(len(header))]  # headerless: columns by index
            rows = itertools.chain([first], lines)
        else:
            header = [h.strip().strip('"') for h in header]
        decimal_comma = delim == ";"
        cols = {k: _resolve_column(path, header, k, v, header_line) for k, v in mapping.items()
                if not k.startswith("device.")}
        long_layout = "device" in cols or any(k in cols for k in _LONG_KEYS[1:])
        if not long_layout and not any(k in cols for k in _WIDE_KEYS):
            long_layout = _find_device_column(header) is not None and not _has_wide_columns(header)

        time_col = cols.get("time")
        if time_col is None and "time" not in mapping:
            time_col = _find_time_column(header)
        time_key = header[time_col] if time_col is not None else ""
        rec = RawRecording(path=path, fmt="csv_long" if long_layout else "csv", devices={}, time_key=time_key,
                           time_units=_time_units_from_name(time_key) if time_key else None, meta=meta,
                           default_convention="unity")
        if long_layout:
            _read_long(path, header, header_line, rows, delim, cols, mapping, time_col, decimal_comma, rec)
        else:
            _read_wide(path, header, header_line, rows, delim, cols, time_col, decimal_comma, rec)
    return rec


def _looks_number(s: str) -> bool:
    try:
        float(s.strip().strip('"'))
        return True
    except ValueError:
        return False


def _find_time_column(header: list[str]) -> int | None:
    best, score = None, 0
    for i, h in enumerate(header):
        s = _is_time_name(h)
        if s > score:
            best, score = i, s
    return best


def _find_device_column(header: list[str]) -> int | None:
    for i, h in enumerate(header):
        toks = name_tokens(h)
        if len(toks) <= 2 and set(toks) & _DEVICE_COL_TOKENS and _classify_column(h)[2] is None:
            return i
    return None


def _has_wide_columns(header: list[str]) -> bool:
    return any(_classify_column(h)[0] is not None and _classify_column(h)[2] is not None for h in header)


def _expected_wide() -> str:
    return ("a time column and, per device (head/hmd, left/left_controller, right/right_controller), "
            "position x/y/z and quaternion x/y/z/w columns, e.g. head_pos_x ... head_rot_w")


class _RowBuffer:
    """Numbers of the used columns, row after row, in one growing float64 buffer (plus each row's line).

    A row with a problem (too few fields, an open quote) is held back: if another row follows it is an
    error naming its line; if it is the last row of the file (a logger killed mid-write) it is dropped
    with a warning."""

    def __init__(self, path: str, header: list[str], take: list[int], decimal_comma: bool) -> None:
        self.path, self.header, self.take, self.decimal_comma = path, header, take, decimal_comma
        self.need = max(take) if take else -1
        self.values = array("d")
        self.lines = array("q")
        self.pending: tuple[int, str, int] | None = None

    def row(self, line: int, cells: list[str], problem: str | None) -> bool:
        """Check one row; True when its numbers may be added (``add``)."""
        if self.pending is not None:
            raise _err(self.path, self.pending[1], self.pending[0])
        if problem is None and len(cells) <= self.need:
            problem = f"row has {len(cells)} fields, the header has {len(self.header)}"
        if problem is not None:
            self.pending = (line, problem, len(cells))
            return False
        return True

    def add(self, line: int, cells: list[str]) -> None:
        try:
            vals = [float(cells[k]) for k in self.take]
        except ValueError:  # missing markers, decimal commas, text: the slow path names the column
            vals = [_number(self.path, cells[k], line, self.header[k], self.decimal_comma) for k in self.take]
        self.values.extend(vals)
        self.lines.append(line)

    def finish(self, rec: RawRecording, header_line: int) -> tuple[np.ndarray, np.ndarray]:
        if self.pending is not None:
            line, problem, n = self.pending
            what = f"{n} of {len(self.header)} fields" if problem.startswith("row has") else f"an {problem}"
            rec.warnings.append(f"{self.path}: line {line}: last row has {what} (truncated?); ignored")
        if not self.lines:
            raise _err(self.path, "no data rows after the header" if self.pending is None else
                       "no complete data rows after the header", header_line)
        data = np.frombuffer(self.values, dtype=np.float64).reshape(len(self.lines), len(self.take))
        return data, np.frombuffer(self.lines, dtype=np.int64)


def _read_wide(path, header, header_line, rows, delim, cols, time_col, decimal_comma, rec) -> None:
    slots: dict[str, int] = {k: v for k, v in cols.items() if k in _WIDE_KEYS}
    pending: dict[str, list[int]] = {}
    for i, h in enumerate(header):
        if i == time_col or i in slots.values():
            continue
        dev, qty, comp = _classify_column(h)
        if dev is None or comp is None:
            continue
        pending.setdefault(f"{dev}.{qty}.{comp}", []).append(i)
    # bare x/y/z ('head_x') are positions unless named rotation x/y/z exist without w (euler, refused below)
    for dev in DEVICES:
        for c in "xyz":
            bare = pending.pop(f"{dev}.pos?.{c}", [])
            key = f"{dev}.pos.{c}"
            if bare and key not in pending and key not in slots:
                pending[key] = bare
            elif bare:
                pending.setdefault(key, []).extend(bare)
    for key, idx in pending.items():
        if key in slots:
            continue
        if len(idx) > 1:
            raise _err(path, f"ambiguous columns for {key}: {', '.join(repr(header[i]) for i in idx[:6])}; "
                       "pass mapping= to choose", header_line)
        slots[key] = idx[0]
    missing = [k for k in _WIDE_KEYS if k not in slots]
    for dev in DEVICES:
        have = {c for c in "xyz" if f"{dev}.rot.{c}" in slots}
        if have == set("xyz") and f"{dev}.rot.w" not in slots:
            raise _err(path, f"{dev} rotation has x/y/z columns but no w: Euler angles are not supported, "
                       "quaternions (x, y, z, w) are needed", header_line)
    if missing:
        devs_missing = sorted({k.split(".")[0] for k in missing}, key=DEVICES.index)
        raise _err(path, f"missing columns for {', '.join(devs_missing)} ({', '.join(missing[:6])}"
                   f"{', ...' if len(missing) > 6 else ''}); expected {_expected_wide()}; "
                   f"found: {_list_names(header)}", header_line)
    take = ([time_col] if time_col is not None else []) + [
        slots[f"{dev}.{q}.{c}"] for dev in DEVICES for q, cs in (("pos", "xyz"), ("rot", "wxyz")) for c in cs]
    buf = _RowBuffer(path, header, take, decimal_comma)
    for line, s in rows:
        cells, problem = _split_line(s, delim)
        if buf.row(line, cells, problem):
            buf.add(line, cells)
    data, lines = buf.finish(rec, header_line)
    n = len(lines)
    o = 1 if time_col is not None else 0
    times = data[:, 0] if time_col is not None else np.arange(n, dtype=np.float64)
    for j, dev in enumerate(DEVICES):
        a = o + 7 * j
        rec.devices[dev] = RawDevice(times, data[:, a:a + 3], data[:, a + 3:a + 7], np.ones(n, dtype=bool), lines)


_MAX_IGNORED_NAMES = 100  # distinct unknown device values remembered for the warning


def _read_long(path, header, header_line, rows, delim, cols, mapping, time_col, decimal_comma, rec) -> None:
    dcol = cols.get("device")
    if dcol is None:
        dcol = _find_device_column(header)
    if dcol is None:
        raise _err(path, f"long layout needs a device column (device/name/tracker/role); found: "
                   f"{_list_names(header)}", header_line)
    slots: dict[str, int] = {k: v for k, v in cols.items() if k in _LONG_KEYS[1:]}
    for i, h in enumerate(header):
        if i in (dcol, time_col) or i in slots.values():
            continue
        _, qty, comp = _classify_column(h)
        if comp is None:
            continue
        qty = "pos" if qty == "pos?" else qty
        slots.setdefault(f"{qty}.{comp}", i)
    missing = [k for k in _LONG_KEYS[1:] if k not in slots]
    if missing:
        raise _err(path, f"long layout: missing columns {', '.join(missing)}; expected time, device, px, py, pz, "
                   f"qx, qy, qz, qw (or pos_x.., rot_x..); found: {_list_names(header)}", header_line)
    value_map = {str(v).lower(): k.split(".", 1)[1] for k, v in mapping.items() if k.startswith("device.")}
    take = ([time_col] if time_col is not None else []) + [slots[f"pos.{c}"] for c in "xyz"] + [
        slots[f"rot.{c}"] for c in "wxyz"]
    buf = _RowBuffer(path, header, take + [dcol], decimal_comma)
    buf.take = take  # the device column is checked for presence, not parsed as a number
    which = array("b")
    known: dict[str, int] = {}
    ignored: dict[str, int] = {}
    for line, s in rows:
        cells, problem = _split_line(s, delim)
        if not buf.row(line, cells, problem):
            continue
        v = cells[dcol].strip().strip('"')
        d = known.get(v)
        if d is None:
            dev = value_map.get(v.lower()) if value_map else None
            if dev is None and not value_map:
                dev = device_of_value(v)
            d = DEVICES.index(dev) if dev is not None else -1
            if len(known) < 10_000:
                known[v] = d
        if d < 0:
            key = v if (v in ignored or len(ignored) < _MAX_IGNORED_NAMES) else "(other values)"
            ignored[key] = ignored.get(key, 0) + 1
            continue
        buf.add(line, cells)
        which.append(d)
    if not buf.lines and not ignored:
        buf.finish(rec, header_line)  # raises: no data rows
    which_np = np.frombuffer(which, dtype=np.int8) if which else np.zeros(0, dtype=np.int8)
    empty = [d for i, d in enumerate(DEVICES) if not (which_np == i).any()]
    if empty:
        raise _err(path, f"no rows for device(s) {', '.join(empty)} in column {header[dcol]!r}; device values "
                   f"found: {_list_names(sorted(set(ignored)) + [d for d in DEVICES if d not in empty])}; "
                   "pass mapping={'device.head': ..., 'device.left': ..., 'device.right': ...}", header_line)
    data, lines = buf.finish(rec, header_line)
    if ignored:
        rec.warnings.append(f"{path}: ignored rows of other devices: "
                            + ", ".join(f"{k!r} ({v})" for k, v in sorted(ignored.items())[:20]))
    o = 1 if time_col is not None else 0
    for i, dev in enumerate(DEVICES):
        m = which_np == i
        sub = data[m]
        times = sub[:, 0] if time_col is not None else np.arange(len(sub), dtype=np.float64)
        rec.devices[dev] = RawDevice(times, sub[:, o:o + 3], sub[:, o + 3:o + 7], np.ones(len(sub), dtype=bool),
                                     lines[m])


_WIDE_STYLES: dict[str, tuple[str, dict[str, str], str, str]] = {
    # style: (time column, device names, position pattern, rotation pattern)
    "snake": ("time", {"head": "head", "left": "left", "right": "right"}, "{d}_pos_{c}", "{d}_rot_{c}"),
    "hmd": ("timestamp", {"head": "hmd", "left": "left_controller", "right": "right_controller"},
            "{d}_pos_{c}", "{d}_rot_{c}"),
    "camel": ("Time", {"head": "Head", "left": "LeftHand", "right": "RightHand"}, "{d}Pos{C}", "{d}Rot{C}"),
    "dotted": ("t", {"head": "head", "left": "left", "right": "right"}, "{d}.position.{c}", "{d}.rotation.{c}"),
    "q": ("time", {"head": "hmd", "left": "controller_left", "right": "controller_right"}, "{d}_p{c}", "{d}_q{c}"),
}
WIDE_STYLES: tuple[str, ...] = tuple(_WIDE_STYLES)


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else repr(float(x))


def _meta_line(meta: Mapping[str, Any]) -> str:
    return "# mmd-tracking: " + " ".join(f"{k}={v}" for k, v in meta.items())


def write_csv_wide(path: str, times: np.ndarray, poses: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                   style: str = "snake", quat_order: str = "xyzw", delimiter: str = ",",
                   time_name: str | None = None, meta: Mapping[str, Any] | None = None) -> None:
    """One row per frame; ``poses[dev] = (pos (N,3), quat wxyz (N,4))`` already in file axes/units."""
    tname, names, ppat, rpat = _WIDE_STYLES[style]
    tname = time_name or tname
    order = {"xyzw": "xyzw", "wxyz": "wxyz"}[quat_order]
    head = [tname]
    cols = []
    for d in DEVICES:
        for c in "xyz":
            head.append(ppat.format(d=names[d], c=c, C=c.upper()))
            cols.append((d, "pos", "xyz".index(c)))
        for c in order:
            head.append(rpat.format(d=names[d], c=c, C=c.upper()))
            cols.append((d, "rot", "wxyz".index(c)))
    out = io.StringIO()
    if meta:
        out.write(_meta_line(meta) + "\n")
    out.write(delimiter.join(head) + "\n")
    for i in range(len(times)):
        vals = [_fmt(times[i])]
        for d, q, j in cols:
            vals.append(_fmt(poses[d][0][i, j] if q == "pos" else poses[d][1][i, j]))
        out.write(delimiter.join(vals) + "\n")
    Path(path).write_text(out.getvalue())


def write_csv_long(path: str, times: np.ndarray, poses: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                   device_names: Mapping[str, str] | None = None, delimiter: str = ",",
                   meta: Mapping[str, Any] | None = None) -> None:
    """One row per device sample: time, device, px, py, pz, qx, qy, qz, qw."""
    names = dict(device_names or {"head": "hmd", "left": "left_controller", "right": "right_controller"})
    out = io.StringIO()
    if meta:
        out.write(_meta_line(meta) + "\n")
    out.write(delimiter.join(["time", "device", "px", "py", "pz", "qx", "qy", "qz", "qw"]) + "\n")
    for i in range(len(times)):
        for d in DEVICES:
            p, q = poses[d][0][i], poses[d][1][i]
            vals = [_fmt(times[i]), names[d]] + [_fmt(v) for v in p] + [_fmt(q[1]), _fmt(q[2]), _fmt(q[3]), _fmt(q[0])]
            out.write(delimiter.join(vals) + "\n")
    Path(path).write_text(out.getvalue())


# --------------------------------------------------------------------------------------------------
# JSON Lines
# --------------------------------------------------------------------------------------------------

_JSON_TIME_KEYS = ("time", "t", "timestamp", "ts", "time_s", "seconds", "elapsed", "timestamp_ms",
                   "time_ms", "timestamp_us", "timestamp_ns", "frame", "frame_index", "frameindex")
_MATRIX_KEYS = {"mdevicetoabsolutetracking", "devicetoabsolutetracking", "matrix", "transform", "matrix34",
                "matrix44", "m", "mat", "world", "worldmatrix", "matrixworld"}
_POS_KEYS = {"position", "pos", "p", "translation", "location", "loc", "t", "xyz"}
_ROT_KEYS = {"rotation", "rot", "orientation", "quaternion", "quat", "q", "r", "ori"}
_VALID_KEYS = {"bposeisvalid", "poseisvalid", "valid", "isvalid", "tracked", "istracked", "posevalid",
               "bdeviceisconnected", "connected", "isconnected"}
_CONTAINER_KEYS = ("devices", "poses", "trackers", "tracking", "data", "nodes")
_ROLE_KEYS = ("role", "name", "device", "id", "type", "node", "class", "controllerrole", "etrackedcontrollerrole",
              "trackeddeviceclass", "label", "hand")


def _lower_keys(d: Mapping[str, Any]) -> dict[str, Any]:
    return {re.sub(r"[^a-z0-9]", "", str(k).lower()): v for k, v in d.items()}


def _json_numbers(path, value, line, fieldname, n) -> np.ndarray:
    if isinstance(value, Mapping):
        lk = _lower_keys(value)
        comps = "xyz" if n == 3 else "xyzw"
        if all(c in lk for c in comps):
            value = [lk[c] for c in comps]
        else:
            raise _err(path, f"{fieldname}: expected keys {'/'.join(comps)}, found {_list_names(list(value))}", line)
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise _err(path, f"{fieldname}: expected {n} numbers, found {_short(value)}", line)
    out = np.empty(n)
    for i, v in enumerate(value):
        if v is None:
            out[i] = math.nan
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            if isinstance(v, str) and v.strip().lower() in _MISSING:
                out[i] = math.nan
                continue
            raise _err(path, f"{fieldname}[{i}]: non-numeric value {_short(v)}", line)
        else:
            try:
                out[i] = float(v)
            except OverflowError:  # an integer beyond float range: corrupt, flagged like inf
                out[i] = math.inf
    return out


def _json_matrix(path, value, line, fieldname) -> np.ndarray:
    flat = value
    if isinstance(value, (list, tuple)) and value and isinstance(value[0], (list, tuple)):
        if len(value) not in (3, 4) or any(not isinstance(r, (list, tuple)) or len(r) != 4 for r in value):
            raise _err(path, f"{fieldname}: expected a 3x4 or 4x4 matrix, found {_short(value)}", line)
        flat = [v for r in value[:3] for v in r]
    elif isinstance(value, (list, tuple)) and len(value) in (12, 16):
        flat = list(value[:12])
    else:
        raise _err(path, f"{fieldname}: expected a 3x4 or 4x4 matrix (nested rows or 12/16 numbers), "
                   f"found {_short(value)}", line)
    return _json_numbers(path, flat, line, fieldname, 12).reshape(3, 4)


def _bare_key(k: Any) -> str:
    """Key without separators, case or a component-order suffix: 'quaternion_wxyz' -> 'quaternion'."""
    s = re.sub(r"[^a-z0-9]", "", str(k).lower())
    for suffix in ("wxyz", "xyzw", "xyz"):
        if s.endswith(suffix) and len(s) > len(suffix):
            return s[: -len(suffix)]
    return s


def _json_pose(path: str, rec: Any, line: int, dev: str, quat_order: str,
               depth: int = 0) -> tuple[np.ndarray, np.ndarray, bool]:
    """(pos (3,), quat wxyz (4,), valid) from one device record."""
    nan3, nan4 = np.full(3, np.nan), np.full(4, np.nan)
    if rec is None:
        return nan3, nan4, False
    if isinstance(rec, (list, tuple)):  # bare matrix
        m = _json_matrix(path, rec, line, dev)
        return m[:, 3], matrix_to_quat(m[:, :3]), True
    if not isinstance(rec, Mapping):
        raise _err(path, f"{dev}: expected an object with position/rotation or a matrix, found {_short(rec)}", line)
    lk = _lower_keys(rec)
    valid = True
    for k in _VALID_KEYS:
        if k in lk and lk[k] is not None and not bool(lk[k]):
            valid = False
    if "etrackingresult" in lk:
        r = lk["etrackingresult"]
        valid &= (r == 200) or (isinstance(r, str) and r.lower().endswith("running_ok"))
    if isinstance(lk.get("pose"), (list, tuple)):
        m = _json_matrix(path, lk["pose"], line, f"{dev}.pose")
        return m[:, 3], matrix_to_quat(m[:, :3]), valid
    if "pose" in lk and isinstance(lk["pose"], Mapping):
        if depth >= 3:
            raise _err(path, f"{dev}.pose: 'pose' objects nested more than 3 deep", line)
        p, q, v = _json_pose(path, lk["pose"], line, f"{dev}.pose", quat_order, depth + 1)
        return p, q, v and valid
    for k in _MATRIX_KEYS:
        if k in lk and lk[k] is not None:
            orig = next(o for o in rec if re.sub(r"[^a-z0-9]", "", str(o).lower()) == k)
            m = _json_matrix(path, lk[k], line, f"{dev}.{orig}")
            return m[:, 3], matrix_to_quat(m[:, :3]), valid
    pk = next((k for k in rec if _bare_key(k) in _POS_KEYS), None)
    rk = next((k for k in rec if _bare_key(k) in _ROT_KEYS), None)
    if pk is None or rk is None:
        raise _err(path, f"{dev}: expected position and rotation (or mDeviceToAbsoluteTracking), found keys "
                   f"{_list_names([str(k) for k in rec])}", line)
    pos = _json_numbers(path, rec[pk], line, f"{dev}.{pk}", 3) if rec[pk] is not None else nan3
    rv = rec[rk]
    if rv is None:
        return pos, nan4, False
    q = _json_numbers(path, rv, line, f"{dev}.{rk}", 4)
    order = quat_order
    if isinstance(rv, Mapping):
        order = "xyzw"  # named components: the order in the file does not matter
    elif order == "auto":
        order = "wxyz" if "wxyz" in str(rk).lower() else "xyzw"
    quat = q[[3, 0, 1, 2]] if order == "xyzw" else q
    return pos, quat, valid


def _json_devices(path: str, obj: Mapping[str, Any], line: int) -> dict[str, Any]:
    found: dict[str, Any] = {}
    for k, v in obj.items():
        dev = device_of(name_tokens(k))
        if dev and dev not in found and not (isinstance(v, (int, float, str)) and not isinstance(v, bool)):
            found[dev] = v
    if len(found) < 3:
        for ck in _CONTAINER_KEYS:
            cont = next((v for k, v in obj.items() if str(k).lower() == ck), None)
            if isinstance(cont, Mapping):
                for k, v in cont.items():
                    dev = device_of(name_tokens(k))
                    if dev and dev not in found:
                        found[dev] = v
            elif isinstance(cont, list):
                for i, item in enumerate(cont):
                    if not isinstance(item, Mapping):
                        continue
                    lk = _lower_keys(item)
                    dev = None
                    for rk in _ROLE_KEYS:
                        if isinstance(lk.get(rk), str):
                            dev = device_of_value(lk[rk])
                            if dev:
                                break
                    if dev is None and lk.get("index", lk.get("deviceindex", i if ck == "poses" else None)) == 0:
                        dev = "head"  # OpenVR: device 0 is always the HMD
                    if dev and dev not in found:
                        found[dev] = item
    return found


def _json_error(path: str, e: json.JSONDecodeError, line: int) -> TrackingFormatError:
    return _err(path, f"invalid JSON ({e.msg}, column {e.colno})", line)


def _loads(path: str, s: str, line: int) -> Any:
    try:
        return json.loads(s)
    except RecursionError:
        raise _err(path, "JSON nested too deeply", line) from None


def _jsonl_frames(path: str, lines: Iterator[tuple[int, str]], warnings: list[str]) -> Iterator[tuple[int, Any]]:
    """One object per line; a last line that is not valid JSON (a logger killed mid-write) is dropped with a
    warning, as a short last CSV row is; an invalid line anywhere else is an error naming it."""
    pending: TrackingFormatError | None = None
    for n, s in lines:
        if not s.strip() or s.lstrip().startswith("//"):
            continue
        if pending is not None:
            raise pending
        try:
            obj = _loads(path, s, n)
        except json.JSONDecodeError as e:
            pending = _json_error(path, e, n)
            continue
        yield n, obj
    if pending is not None:
        warnings.append(f"{pending}: last line (truncated?); ignored")


_MAX_ELEMENT = 1 << 20  # characters: no frame object comes near it (a bigger undecodable run is junk)
_MAX_DOCUMENT = 64 << 20  # bytes of a JSON document other than an array / {"frames": [...]} read whole


class _JsonStream:
    """A JSON file's text read in chunks into a window that grows only as far as one value needs (a frame
    array of any size, compact on one line or pretty-printed, in bounded memory)."""

    def __init__(self, path: str, chunks: Iterator[str]) -> None:
        self.path, self._chunks = path, chunks
        self.buf, self.i = "", 0
        self.line = 1  # file line of buf[0]
        self.eof = False

    def more(self) -> bool:
        piece = next(self._chunks, None)
        if piece is None:
            self.eof = True
            return False
        if self.i > 65536 and self.i > len(self.buf) // 2:  # drop what is decoded
            self.line += self.buf.count("\n", 0, self.i)
            self.buf, self.i = self.buf[self.i:], 0
        self.buf += piece
        return True

    def line_at(self, pos: int) -> int:
        return self.line + self.buf.count("\n", 0, pos)

    def skip_ws(self) -> bool:
        """Move past whitespace (reading on); False at the end of the file."""
        while True:
            while self.i < len(self.buf) and self.buf[self.i] in " \t\r\n":
                self.i += 1
            if self.i < len(self.buf):
                return True
            if not self.more():
                return False

    def value(self, dec: json.JSONDecoder) -> Any:
        """Decode the value at the cursor, reading on until it is complete, the file ends, or more than
        ``_MAX_ELEMENT`` characters still do not decode (junk); retries only on doubling (linear work)."""
        need = 0
        while True:
            avail = len(self.buf) - self.i
            if avail >= need or self.eof:
                try:
                    obj, j = dec.raw_decode(self.buf, self.i)
                    self.i = j
                    return obj
                except RecursionError:
                    raise _err(self.path, "JSON nested too deeply", self.line_at(self.i)) from None
                except json.JSONDecodeError as e:
                    if self.eof or avail > _MAX_ELEMENT:
                        raise _err(self.path, f"invalid JSON ({e.msg})", self.line_at(e.pos)) from None
                    need = 2 * avail + 1
            self.more()


def _json_array_frames(path: str, stream: _JsonStream, closing: str = "") -> Iterator[tuple[int, Any]]:
    """The elements of a JSON array (the cursor just after its "["), decoded one at a time; then
    ``closing`` (e.g. "}" of a {"frames": [...]} document) and nothing else may follow."""
    dec = json.JSONDecoder()
    if not stream.skip_ws():
        raise _err(path, "invalid JSON (the array is never closed)", stream.line_at(stream.i))
    if stream.buf.startswith("]", stream.i):
        stream.i += 1
    else:
        while True:
            line = stream.line_at(stream.i)
            yield line, stream.value(dec)
            if not stream.skip_ws():
                raise _err(path, "invalid JSON (the array is never closed)", stream.line_at(stream.i))
            ch = stream.buf[stream.i]
            stream.i += 1
            if ch == "]":
                break
            if ch != ",":
                raise _err(path, "invalid JSON (expected ',' or ']' between frames)", stream.line_at(stream.i - 1))
            if not stream.skip_ws():
                raise _err(path, "invalid JSON (the array is never closed)", stream.line_at(stream.i))
    for c in closing:
        if not stream.skip_ws() or stream.buf[stream.i] != c:
            raise _err(path, f"invalid JSON (expected {c!r} after the frames)", stream.line_at(stream.i))
        stream.i += 1
    if stream.skip_ws():
        raise _err(path, "invalid JSON (extra data after the frames)", stream.line_at(stream.i))


_FRAMES_DOC = re.compile(r'\s*\{\s*"frames"\s*:\s*\[')


def read_jsonl(path: str, quat_order: str = "auto") -> RawRecording:
    """Read JSON Lines (one frame object per line), a JSON array of frame objects, or {"frames": [...]}.

    Streaming: each frame is decoded and turned into numbers before the next is read (arrays too: the
    text is read only as far as one frame needs); a file that does not start like JSON is refused after
    its first line.
    """
    path = str(path)
    warnings: list[str] = []
    with _open(path, "a JSON Lines tracking file") as f:
        frames: Iterable[tuple[int, Any]]
        head = next(f.chunks(4096), "")
        if head.lstrip().startswith("[") or _FRAMES_DOC.match(head):  # any layout, even one long line
            stream = _JsonStream(path, f.chunks())
            while not _FRAMES_DOC.match(stream.buf) and not stream.buf.lstrip().startswith("[") and stream.more():
                pass
            m = _FRAMES_DOC.match(stream.buf)
            if m:
                stream.i = m.end()
            else:
                stream.skip_ws()
                stream.i += 1  # the "["
            frames = _json_array_frames(path, stream, closing="}" if m else "")
        else:
            lines = f.lines()
            first = next(((n, s) for n, s in lines if s.strip() and not s.lstrip().startswith("//")), None)
            if first is None:
                raise _err(path, "file is empty")
            n0, s0 = first
            st = s0.lstrip()
            try:
                obj = _loads(path, s0, n0)
                frames = itertools.chain([(n0, obj)], _jsonl_frames(path, lines, warnings))
            except json.JSONDecodeError as e:
                # maybe one multi-line document {"frames": [...]}: only if the first line is a prefix of one
                if not st.startswith("{") or e.pos < len(s0.rstrip()):
                    raise _json_error(path, e, n0) from None
                stream = _JsonStream(path, f.chunks())
                while len(stream.buf) < 65536 and not _FRAMES_DOC.match(stream.buf) and stream.more():
                    pass
                m = _FRAMES_DOC.match(stream.buf)
                if m:
                    stream.i = m.end()
                    frames = _json_array_frames(path, stream, closing="}")
                else:
                    if f.size > _MAX_DOCUMENT:
                        raise _err(path, f"a JSON document of {f.size:,} bytes that is not a frame array: write "
                                   "one frame object per line (JSON Lines)", n0)
                    while stream.more():
                        pass
                    try:
                        doc = _loads(path, stream.buf, n0)
                    except json.JSONDecodeError:
                        raise _json_error(path, e, n0) from None
                    if not (isinstance(doc, Mapping) and isinstance(doc.get("frames"), list)):
                        raise _err(path, "a JSON document needs a \"frames\" list (or write one frame object per "
                                   "line)", n0)
                    frames = ((i + 1, fr) for i, fr in enumerate(doc["frames"]))
        rec = _frames_to_raw(path, frames, quat_order)
    rec.warnings[:0] = warnings
    return rec


def _time_value(path: str, tv: Any, key: str, line: int) -> float:
    if tv is None:
        return math.nan
    if isinstance(tv, bool) or not isinstance(tv, (int, float)):
        raise _err(path, f"{key}: non-numeric value {_short(tv)}", line)
    try:
        return float(tv)
    except OverflowError:  # an integer beyond float range: a corrupt value, flagged like inf
        return math.inf


def _frames_to_raw(path: str, frames: Iterable[tuple[int, Any]], quat_order: str) -> RawRecording:
    it = iter(frames)
    meta: dict[str, str] = {}
    first = next(it, None)
    if first is not None and isinstance(first[1], Mapping) and set(first[1]) == {"meta"}:
        if not isinstance(first[1]["meta"], Mapping):
            raise _err(path, f"meta: expected an object, found {_short(first[1]['meta'])}", first[0])
        meta = {str(k): str(v) for k, v in first[1]["meta"].items()}
        first = next(it, None)
    if first is None:
        raise _err(path, "no frames")
    times = array("d")
    pos = {d: array("d") for d in DEVICES}
    quat = {d: array("d") for d in DEVICES}
    valid = {d: array("b") for d in DEVICES}
    lines = array("q")
    time_key = ""
    for r, (line, obj) in enumerate(itertools.chain([first], it)):
        if not isinstance(obj, Mapping):
            raise _err(path, f"expected one JSON object per frame, found {_short(obj)}", line)
        if r == 0:
            keys = {str(k).lower(): str(k) for k in obj}
            time_key = next((keys[k] for k in _JSON_TIME_KEYS if k in keys), "")
        times.append(_time_value(path, obj.get(time_key), time_key, line) if time_key else float(r))
        devs = _json_devices(path, obj, line)
        if r == 0 and len(devs) < 3:
            missing = [d for d in DEVICES if d not in devs]
            raise _err(path, f"no {', '.join(missing)} device found; expected keys like head/hmd, left/left_hand/"
                       f"left_controller, right/...; found keys: {_list_names([str(k) for k in obj])}", line)
        lines.append(line)
        for d in DEVICES:
            p, q, v = _json_pose(path, devs.get(d), line, d, quat_order)
            pos[d].extend(p.tolist())
            quat[d].extend(q.tolist())
            valid[d].append(bool(v))
    rec = RawRecording(path=path, fmt="jsonl", devices={}, time_key=time_key,
                       time_units=_time_units_from_name(time_key) if time_key else None, meta=meta,
                       default_convention="openxr")
    t = np.frombuffer(times, dtype=np.float64)
    ln = np.frombuffer(lines, dtype=np.int64)
    for d in DEVICES:
        rec.devices[d] = RawDevice(t, np.frombuffer(pos[d], dtype=np.float64).reshape(-1, 3),
                                   np.frombuffer(quat[d], dtype=np.float64).reshape(-1, 4),
                                   np.frombuffer(valid[d], dtype=np.int8).astype(bool), ln)
    return rec


def write_jsonl(path: str, times: np.ndarray, poses: Mapping[str, tuple[np.ndarray, np.ndarray]], *,
                style: str = "pose", meta: Mapping[str, Any] | None = None) -> None:
    """Frames as JSON Lines: style "pose" ({"time", "head": {"position", "rotation" xyzw}}) or "openvr"
    ({"time", "hmd": {"mDeviceToAbsoluteTracking": 3x4 rows, "bPoseIsValid": true}, ...})."""
    names = {"pose": {"head": "head", "left": "left", "right": "right"},
             "openvr": {"head": "hmd", "left": "left_controller", "right": "right_controller"}}[style]
    out = io.StringIO()
    if meta:
        out.write(json.dumps({"meta": dict(meta)}) + "\n")
    for i in range(len(times)):
        frame: dict[str, Any] = {"time": float(times[i])}
        for d in DEVICES:
            p, q = poses[d][0][i], poses[d][1][i]
            if style == "pose":
                frame[names[d]] = {"position": [float(v) for v in p],
                                   "rotation": [float(q[1]), float(q[2]), float(q[3]), float(q[0])]}
            else:
                m = np.concatenate([quat_to_matrix(q), p[:, None]], axis=1)
                frame[names[d]] = {"mDeviceToAbsoluteTracking": [[float(v) for v in row] for row in m],
                                   "bPoseIsValid": True}
        out.write(json.dumps(frame) + "\n")
    Path(path).write_text(out.getvalue())


# --------------------------------------------------------------------------------------------------
# BVH whose joints are the tracked devices (parsing and writing through model/bvh.py)
# --------------------------------------------------------------------------------------------------

_BVH_NAMES = {"head": "Head", "left": "LeftController", "right": "RightController"}


def bvh_devices(names: Sequence[str]) -> dict[str, int]:
    """Joint index of each device among BVH joint names (Head/HMD, LeftHand/LeftController, ...).

    Where several joints match (a full-body skeleton: LeftHand, LeftHandIndex1, ...) the shortest
    name wins.
    """
    found: dict[str, int] = {}
    for i, n in enumerate(names):
        dev = device_of(name_tokens(n))
        if dev and (dev not in found or len(n) < len(names[found[dev]])):
            found[dev] = i
    return found


def read_bvh(path: str) -> RawRecording:
    """Read a tracking BVH: global pose of the head and hand joints per frame (file axes/units)."""
    path = str(path)
    b = bvh_mod.read_bvh(path)  # a malformed file raises BVHError (an InputError naming file and line)
    found = bvh_devices(b.names)
    missing = [d for d in DEVICES if d not in found]
    if missing:
        raise _err(path, f"no joint for {', '.join(missing)}; expected joints like Head/HMD, LeftHand/"
                   f"LeftController, RightHand/RightController; found: {_list_names(b.names)}")
    if b.num_frames < 1:
        raise _err(path, "no frames in MOTION")
    gpos, grot = bvh_mod.forward_kinematics(b)
    times = np.arange(b.num_frames) * b.frame_time
    rec = RawRecording(path=path, fmt="bvh", devices={}, time_key="Frame Time", time_units="s",
                       default_convention="openxr")
    for d in DEVICES:
        j = found[d]
        rec.devices[d] = RawDevice(times.copy(), gpos[:, j].copy(), matrix_to_quat(grot[:, j]),
                                   np.ones(b.num_frames, dtype=bool), np.arange(b.num_frames) + 1)
    return rec


def devices_bvh(rate_hz: float, poses: Mapping[str, tuple[np.ndarray, np.ndarray]], *, units: str = "cm",
                source: str = "") -> bvh_mod.BVH:
    """Tracking BVH: a static ROOT TrackingOrigin with Head, LeftController, RightController children,
    each with 6 channels (position, then Z X Y rotation) holding the device pose in file axes/units.

    ``poses``: per device (positions (N, 3), wxyz quaternions (N, 4)). Write it with
    ``model.mocap.bvh.write_bvh`` (the one BVH writer); ``read_bvh`` reads it back like any BVH.
    """
    tip = {"m": 0.05, "cm": 5.0, "mm": 50.0}.get(units, 5.0)
    n = len(poses["head"][0])
    names = ["TrackingOrigin"] + [_BVH_NAMES[d] for d in DEVICES]
    local_rot = np.tile(np.eye(3), (n, len(names), 1, 1))
    local_trans = np.zeros((n, len(names), 3))
    for j, d in enumerate(DEVICES, 1):
        local_trans[:, j] = poses[d][0]
        local_rot[:, j] = quat_to_matrix(poses[d][1])
    return bvh_mod.BVH(names=names, parents=[-1, 0, 0, 0], offsets=np.zeros((len(names), 3)),
                       channels=[("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")]
                       * len(names), local_rot=local_rot, local_trans=local_trans, frame_time=1.0 / rate_hz,
                       end_sites={j: np.array([0.0, 0.0, -tip]) for j in range(1, len(names))}, source=source)
