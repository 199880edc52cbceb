"""CSV / TSV tracking files: wide (one row per frame) and long (one row per device sample) layouts,
read streaming with the delimiter sniffed, and written with our metadata header."""
from __future__ import annotations

import csv
import io
import itertools
import math
from array import array
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from ...errors import TrackingFormatError
from .raw import DEVICES, RawDevice, RawRecording, _MISSING, _err, _list_names, _open, _parse_meta, _short
from .names import (_DEVICE_COL_TOKENS, _classify_column, _is_time_name, _time_units_from_name, device_of_value,
                    name_tokens)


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
