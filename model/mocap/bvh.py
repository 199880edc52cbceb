"""BVH reading, writing and forward kinematics (numpy, float64).

Conventions (the common reading of the format, as Blender and MotionBuilder use it):
- rotation channels are intrinsic Euler angles in degrees, applied in the order they are listed:
  ``Zrotation Xrotation Yrotation`` means L = Rz @ Rx @ Ry (column vectors, v' = L @ v);
- a joint's local translation is its OFFSET; position channels, where present, *replace* the
  matching OFFSET component (this is what the Bandai Namco files need: their Hips channels hold the
  absolute position and every other joint's channels repeat its OFFSET);
- FK: G_j = G_parent @ L_j and p_j = p_parent + G_parent @ t_j; the root uses G = L, p = t.

`BVH` is a plain container: names, parents (parents come before children), offsets, channels,
End Sites, per-frame local rotations (N, J, 3, 3) and translations (N, J, 3), and the frame time.
Errors in a file raise `BVHError` (a `MotionFormatError`, i.e. a ValueError) naming file and line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import BVHError
from ..geom.resample import check_duration, check_rate
from ..textfile import open_text, text_lines
from ..geom.rotations_np import euler_to_matrix, matrix_to_euler  # re-exported: model.bvh.euler_to_matrix etc.

_AXES = "XYZ"
_CHANNEL_NAMES = {
    f"{a}{kind}".lower(): (a, kind) for a in _AXES for kind in ("position", "rotation")
}


@dataclass
class BVH:
    """A parsed BVH skeleton and its motion (see the module docstring for the conventions)."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray                      # (J, 3)
    channels: list[tuple[str, ...]]          # per joint, e.g. ("Xposition", ..., "Yrotation")
    local_rot: np.ndarray                    # (N, J, 3, 3)
    local_trans: np.ndarray                  # (N, J, 3)
    frame_time: float
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint index -> (3,) offset
    source: str = ""

    def __post_init__(self) -> None:
        j = len(self.names)
        if len(self.parents) != j or len(self.channels) != j or self.offsets.shape != (j, 3):
            raise BVHError(f"{self.source or 'bvh'}: names/parents/offsets/channels disagree in length")
        for i, p in enumerate(self.parents):
            if not (-1 <= p < i):
                raise BVHError(f"{self.source or 'bvh'}: joint {self.names[i]!r} has parent {p}; parents must come first")
        n = self.local_rot.shape[0]
        if self.local_rot.shape != (n, j, 3, 3) or self.local_trans.shape != (n, j, 3):
            raise BVHError(f"{self.source or 'bvh'}: local_rot must be (N, {j}, 3, 3) and local_trans (N, {j}, 3)")
        if not self.frame_time > 0:
            raise BVHError(f"{self.source or 'bvh'}: frame time must be positive, got {self.frame_time}")

    @property
    def num_frames(self) -> int:
        return int(self.local_rot.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        """1 / frame_time, snapped to a whole number when within 1e-3 (0.0333333 s -> 30 fps)."""
        f = 1.0 / self.frame_time
        return float(round(f)) if abs(f - round(f)) < 1e-3 else f

    def index(self, name: str) -> int:
        """Index of the joint called `name` (KeyError naming the file otherwise)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise BVHError(f"{self.source or 'bvh'}: no joint named {name!r}") from None

    def children(self, j: int) -> list[int]:
        """Indices of the joints whose parent is j."""
        return [i for i, p in enumerate(self.parents) if p == j]


# ----------------------------------------------------------------------------------------------
# reading
#
# Streaming and header first: the HIERARCHY is tokenised lazily (a file that does not start with it is
# refused after its first line), the hierarchy is parsed without recursion (any depth), and the MOTION
# rows go straight into one float64 array sized by the announced frame count, capped by what the file's
# size can hold (so a lying 'Frames:' cannot allocate more than the file could fill).

MAX_JOINTS = 10_000
MAX_VALUE = 1e7  # |OFFSET| / |channel value|: degrees or file units; beyond this a file is garbage


class _Tokens:
    """Whitespace tokens of the HIERARCHY section with their 1-based line numbers, read on demand."""

    def __init__(self, lines: Iterator[tuple[int, str]], source: str) -> None:
        self.lines = lines
        self.source = source
        self.buf: list[tuple[str, int]] = []
        self.pos = 0
        self.line_of_motion: int | None = None
        self.motion_rest: list[str] = []
        self.last_line = 0
        self.done = False

    def _fill(self) -> bool:
        while not self.done and self.pos >= len(self.buf):
            nxt = next(self.lines, None)
            if nxt is None:
                self.done = True
                break
            ln, line = nxt
            self.last_line = ln
            parts = line.split()
            if parts and parts[0].upper() == "MOTION":
                self.line_of_motion = ln
                self.motion_rest = parts[1:]
                self.done = True
                break
            self.buf, self.pos = [(p, ln) for p in parts], 0
        return self.pos < len(self.buf)

    def error(self, msg: str, line: int | None = None) -> BVHError:
        if line is None:
            line = self.buf[min(self.pos, len(self.buf) - 1)][1] if self.buf else max(1, self.last_line)
        return BVHError(msg, path=self.source, line=line)

    def next(self, what: str) -> tuple[str, int]:
        if not self._fill():
            end = self.line_of_motion or max(1, self.last_line)
            raise BVHError(f"unexpected end of hierarchy while reading {what} (truncated or unbalanced braces?)",
                           path=self.source, line=end)
        tok = self.buf[self.pos]
        self.pos += 1
        return tok

    def peek(self) -> str | None:
        return self.buf[self.pos][0] if self._fill() else None

    def expect(self, word: str) -> int:
        tok, ln = self.next(word)
        if tok.upper() != word.upper():
            raise self.error(f"expected {word!r}, got {_short(tok)}", ln)
        return ln

    def number(self, what: str) -> float:
        tok, ln = self.next(what)
        try:
            v = float(tok)
        except ValueError:
            raise self.error(f"expected a number for {what}, got {_short(tok)}", ln) from None
        if not math.isfinite(v):
            raise self.error(f"{what} is not finite ({tok})", ln)
        if abs(v) > MAX_VALUE:
            raise self.error(f"{what} is {tok}, out of range (|value| <= {MAX_VALUE:g})", ln)
        return v

    def name_rest_of_line(self, what: str) -> str:
        tok, ln = self.next(what)
        if tok == "{":
            raise self.error(f"missing name for {what}", ln)
        parts = [tok]
        while self.pos < len(self.buf) and self.buf[self.pos][0] != "{":  # the rest of this line
            parts.append(self.buf[self.pos][0])
            self.pos += 1
        return " ".join(parts)


def _short(tok: str, n: int = 40) -> str:
    s = repr(tok)
    return s if len(s) <= n else s[: n - 3] + "..."


def _open_joint(t: _Tokens, name: str, parent: int, out: dict) -> tuple[int, str, int]:
    if len(out["names"]) >= MAX_JOINTS:
        raise t.error(f"more than {MAX_JOINTS} joints")
    idx = len(out["names"])
    out["names"].append(name)
    out["parents"].append(parent)
    out["offsets"].append(None)
    out["channels"].append(())
    return idx, name, t.expect("{")


def _parse_hierarchy(t: _Tokens, out: dict) -> None:
    """ROOT ... { OFFSET CHANNELS JOINT ... End Site ... } blocks, iteratively (no depth limit)."""
    while t.peek() is not None:
        tok, ln = t.next("ROOT")
        if tok.upper() != "ROOT":
            raise t.error(f"expected ROOT, got {_short(tok)}", ln)
        stack = [_open_joint(t, t.name_rest_of_line("the ROOT name"), -1, out)]
        while stack:
            idx, name, open_line = stack[-1]
            tok, ln = t.next(f"the body of joint {name!r} (opened at line {open_line})")
            key = tok.upper()
            if key == "OFFSET":
                if out["offsets"][idx] is not None:
                    raise t.error(f"joint {name!r} has two OFFSETs", ln)
                out["offsets"][idx] = [t.number(f"OFFSET of {name!r}") for _ in range(3)]
            elif key == "CHANNELS":
                ntok, nln = t.next(f"CHANNELS count of {name!r}")
                try:
                    n = int(ntok)
                except ValueError:
                    raise t.error(f"CHANNELS count of {name!r} must be an integer, got {_short(ntok)}", nln) from None
                if not 0 <= n <= 6:
                    raise t.error(f"joint {name!r} has {n} channels; 0 to 6 are allowed", nln)
                chans = []
                for _ in range(n):
                    c, cln = t.next(f"channel names of {name!r}")
                    if c.lower() not in _CHANNEL_NAMES:
                        raise t.error(f"unknown channel {_short(c)} in joint {name!r}", cln)
                    chans.append(c)
                kinds = [_CHANNEL_NAMES[c.lower()] for c in chans]
                if len(set(kinds)) != len(kinds):
                    raise t.error(f"joint {name!r} repeats a channel: {' '.join(chans)}", nln)
                out["channels"][idx] = tuple(_canonical_channel(c) for c in chans)
            elif key == "JOINT":
                stack.append(_open_joint(t, t.name_rest_of_line("a JOINT name"), idx, out))
            elif key == "END":
                t.expect("Site")
                t.expect("{")
                t.expect("OFFSET")
                site = [t.number(f"End Site OFFSET of {name!r}") for _ in range(3)]
                t.expect("}")
                out["end_sites"][idx] = np.array(site, dtype=np.float64)
            elif key == "}":
                if out["offsets"][idx] is None:
                    raise t.error(f"joint {name!r} has no OFFSET", open_line)
                stack.pop()
            else:
                raise t.error(f"unexpected {_short(tok)} in joint {name!r}", ln)


def _canonical_channel(c: str) -> str:
    axis, kind = _CHANNEL_NAMES[c.lower()]
    return f"{axis}{kind}"


def parse_bvh(text: str, source: str = "<string>") -> BVH:
    """Parse BVH text. Raises BVHError with the line number for malformed or truncated input."""
    return _parse_lines(text_lines(text), source, size_hint=len(text))


def _parse_lines(lines: Iterator[tuple[int, str]], source: str, size_hint: int) -> BVH:
    t = _Tokens(lines, source)
    first = t.peek()
    if first is None or first.upper() != "HIERARCHY":
        raise BVHError("file does not start with HIERARCHY", path=source, line=1)
    t.next("HIERARCHY")
    out: dict = {"names": [], "parents": [], "offsets": [], "channels": [], "end_sites": {}}
    _parse_hierarchy(t, out)
    if not out["names"]:
        raise BVHError("no ROOT joint in HIERARCHY", path=source, line=max(1, t.last_line))
    if len(set(out["names"])) != len(out["names"]):
        seen, dup = set(), []
        for n in out["names"]:
            if n in seen and n not in dup:
                dup.append(n)
            seen.add(n)
        raise BVHError(f"duplicate joint names: {', '.join(sorted(dup)[:10])}", path=source)
    if t.line_of_motion is None:
        raise BVHError("no MOTION section (file truncated?)", path=source, line=max(1, t.last_line))

    # MOTION header
    ln = t.line_of_motion
    if t.motion_rest:
        raise BVHError("unexpected text after MOTION", path=source, line=ln)
    body = ((n, s) for n, s in lines if s.strip())
    frames = _header_value(body, "Frames", source, ln)
    ftime = _header_value(body, "Frame Time", source, frames[0])
    try:
        n_frames = int(frames[1])
    except ValueError:
        raise BVHError(f"Frames must be an integer, got {_short(frames[1])}", path=source, line=frames[0]) from None
    try:
        frame_time = float(ftime[1])
    except ValueError:
        raise BVHError(f"Frame Time must be a number, got {_short(ftime[1])}", path=source, line=ftime[0]) from None
    if n_frames < 0:
        raise BVHError(f"negative frame count {n_frames}", path=source, line=frames[0])
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BVHError(f"Frame Time must be positive, got {ftime[1]}", path=source, line=ftime[0])
    check_rate(1.0 / frame_time, f"Frame Time {ftime[1]} s", error=BVHError, path=source, line=ftime[0])
    check_duration(max(n_frames - 1, 0) * frame_time, f"Frames {n_frames} x Frame Time {ftime[1]} s",
                   error=BVHError, path=source, line=frames[0])

    n_chan = sum(len(c) for c in out["channels"])
    cap = min(n_frames, size_hint // max(2 * n_chan, 1) + 1)  # each value takes at least 2 characters
    data = np.empty((cap, n_chan), dtype=np.float64)
    row_lines = np.empty(cap, dtype=np.int64)
    r, last = 0, ftime[0]
    for lno, line in body:
        vals = line.split()
        if r >= n_frames:
            raise BVHError(f"more frame lines than the {n_frames} announced by 'Frames:'", path=source, line=lno)
        if len(vals) != n_chan:
            raise BVHError(f"expected {n_chan} channel values, got {len(vals)}", path=source, line=lno)
        try:
            row = [float(v) for v in vals]
        except ValueError:
            bad = next(v for v in vals if not _is_float(v))
            raise BVHError(f"{_short(bad)} is not a number", path=source, line=lno) from None
        if r >= cap:  # more rows than the size hint allowed for (a text parsed from memory): grow
            grow = max(cap, 1024)
            data = np.concatenate([data, np.empty((grow, n_chan))])
            row_lines = np.concatenate([row_lines, np.empty(grow, dtype=np.int64)])
            cap = data.shape[0]
        data[r] = row
        row_lines[r] = last = lno
        r += 1
    if r < n_frames:
        raise BVHError(f"file ends after {r} of the {n_frames} frames announced by 'Frames:' (truncated?)",
                       path=source, line=last)
    data = data[:r]
    bad_rows = ~(np.abs(data) <= MAX_VALUE).all(axis=1)  # NaN compares False
    if bad_rows.any():
        i = int(np.argmax(bad_rows))
        what = ("non-finite channel value (nan/inf)" if not np.isfinite(data[i]).all()
                else f"channel value out of range (|value| <= {MAX_VALUE:g})")
        raise BVHError(what, path=source, line=int(row_lines[i]))

    offsets = np.array(out["offsets"], dtype=np.float64)
    local_rot, local_trans = channels_to_local(data, out["channels"], offsets)
    return BVH(names=out["names"], parents=out["parents"], offsets=offsets, channels=out["channels"],
               local_rot=local_rot, local_trans=local_trans, frame_time=frame_time,
               end_sites=out["end_sites"], source=source)


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def _header_value(body: Iterator[tuple[int, str]], key: str, source: str, prev_line: int) -> tuple[int, str]:
    nxt = next(body, None)
    if nxt is None:
        raise BVHError(f"missing '{key}:' line after MOTION", path=source, line=prev_line)
    lno, line = nxt
    head, sep, value = line.partition(":")
    if not sep or " ".join(head.split()).lower() != key.lower() or not value.strip():
        raise BVHError(f"expected '{key}: <value>', got {_short(line.strip(), 60)}", path=source, line=lno)
    return lno, value.strip()


def channels_to_local(data: np.ndarray, channels: list[tuple[str, ...]], offsets: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Raw channel values (N, C) -> local rotations (N, J, 3, 3) and translations (N, J, 3)."""
    n, j = data.shape[0], len(channels)
    local_trans = np.broadcast_to(offsets, (n, j, 3)).copy()
    local_rot = np.broadcast_to(np.eye(3), (n, j, 3, 3)).copy()
    by_order: dict[str, tuple[list[int], list[list[int]]]] = {}
    col = 0
    for ji, chans in enumerate(channels):
        rot_cols, order = [], ""
        for c in chans:
            axis, kind = _CHANNEL_NAMES[c.lower()]
            if kind == "position":
                local_trans[:, ji, _AXES.index(axis)] = data[:, col]
            else:
                rot_cols.append(col)
                order += axis
            col += 1
        if order:
            joints, cols = by_order.setdefault(order, ([], []))
            joints.append(ji)
            cols.append(rot_cols)
    for order, (joints, cols) in by_order.items():
        angles = data[:, np.array(cols)]  # (N, k joints, len(order))
        local_rot[:, joints] = euler_to_matrix(angles, order)
    return local_rot, local_trans


def read_bvh(path: str | Path) -> BVH:
    """Read a BVH file (see `parse_bvh`), streaming: junk is refused after its first line."""
    path = Path(path)
    with open_text(path, BVHError, "a BVH file") as f:
        return _parse_lines(f.lines(), str(path), size_hint=f.size)


# ----------------------------------------------------------------------------------------------
# writing

def rotation_order(channels: tuple[str, ...]) -> str:
    """The rotation axes of a joint's channels in order, e.g. 'ZXY' ('' when it has none)."""
    return "".join(c[0].upper() for c in channels if c.lower().endswith("rotation"))


def _children_table(parents: list[int]) -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in parents]
    for i, p in enumerate(parents):
        if p >= 0:
            kids[p].append(i)
    return kids


def file_order(bvh: BVH) -> list[int]:
    """Joint indices in the depth-first order a BVH hierarchy lists them (= parse order)."""
    kids = _children_table(bvh.parents)
    out: list[int] = []
    stack = [i for i, p in enumerate(bvh.parents) if p < 0][::-1]
    while stack:  # iterative: a hierarchy may be deeper than Python's recursion limit
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(kids[j]))
    return out


def local_to_channels(bvh: BVH, order: list[int] | None = None) -> np.ndarray:
    """Local rotations/translations -> raw channel values (N, C), Euler angles in each joint's order.

    Columns follow `order` (default: index order). A joint with fewer than three rotation channels
    can only hold rotations about those axes; anything else is dropped (as any BVH writer must).
    """
    n = bvh.num_frames
    cols = []
    for ji in (range(bvh.num_joints) if order is None else order):
        chans = bvh.channels[ji]
        rot_order = rotation_order(chans)
        eul = None
        if rot_order:
            full = rot_order + "".join(a for a in _AXES if a not in rot_order)
            eul = matrix_to_euler(bvh.local_rot[:, ji], full)
        r = 0
        for c in chans:
            axis, kind = _CHANNEL_NAMES[c.lower()]
            if kind == "position":
                cols.append(bvh.local_trans[:, ji, _AXES.index(axis)])
            else:
                cols.append(eul[:, r])
                r += 1
    return np.stack(cols, -1) if cols else np.zeros((n, 0))


def format_bvh(bvh: BVH, precision: int = 6) -> str:
    """BVH text for `bvh` (tabs for indentation, one frame per line).

    A hierarchy is written depth-first, so reading the text back gives the joints in `file_order`
    (the same indices whenever parents are listed depth-first, as in any parsed file).
    """
    out = ["HIERARCHY"]
    fmt = f"{{:.{precision}f}}"

    def vec(v) -> str:
        return " ".join(fmt.format(float(x)) for x in v)

    kids = _children_table(bvh.parents)
    # iterative depth-first walk: ("open", joint, depth) writes the joint's head, ("close", ...) its tail
    stack = [("open", r, 0) for r in [i for i, p in enumerate(bvh.parents) if p < 0][::-1]]
    while stack:
        what, ji, depth = stack.pop()
        ind = "\t" * depth
        if what == "close":
            if ji in bvh.end_sites:
                out.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {vec(bvh.end_sites[ji])}",
                            f"{ind}\t}}"])
            out.append(f"{ind}}}")
            continue
        kind = "ROOT" if bvh.parents[ji] < 0 else "JOINT"
        out.append(f"{ind}{kind} {bvh.names[ji]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {vec(bvh.offsets[ji])}")
        out.append(f"{ind}\tCHANNELS {len(bvh.channels[ji])}" + "".join(f" {c}" for c in bvh.channels[ji]))
        stack.append(("close", ji, depth))
        stack.extend(("open", c, depth + 1) for c in reversed(kids[ji]))
    out += ["MOTION", f"Frames: {bvh.num_frames}", f"Frame Time: {float(bvh.frame_time)!r}"]  # exact: the rate reads back unchanged
    values = local_to_channels(bvh, file_order(bvh))
    row_fmt = " ".join([fmt] * values.shape[1])
    out += [row_fmt.format(*row) for row in values.tolist()]
    return "\n".join(out) + "\n"


def write_bvh(path: str | Path, bvh: BVH, precision: int = 6) -> None:
    """Write `bvh` to `path` (see `format_bvh`)."""
    Path(path).write_text(format_bvh(bvh, precision), encoding="utf-8")


def default_channels(parents: list[int], order: str = "ZXY") -> list[tuple[str, ...]]:
    """6 channels for roots, 3 rotation channels for every other joint."""
    rot = tuple(f"{a}rotation" for a in order.upper())
    pos = ("Xposition", "Yposition", "Zposition")
    return [pos + rot if p < 0 else rot for p in parents]


# ----------------------------------------------------------------------------------------------
# forward kinematics

def forward_kinematics(bvh: BVH) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions (N, J, 3) and rotations (N, J, 3, 3) in the file's units and axes."""
    n, j = bvh.num_frames, bvh.num_joints
    pos = np.empty((n, j, 3))
    rot = np.empty((n, j, 3, 3))
    for i, p in enumerate(bvh.parents):
        if p < 0:
            rot[:, i] = bvh.local_rot[:, i]
            pos[:, i] = bvh.local_trans[:, i]
        else:
            rot[:, i] = rot[:, p] @ bvh.local_rot[:, i]
            pos[:, i] = pos[:, p] + np.einsum("nab,nb->na", rot[:, p], bvh.local_trans[:, i])
    return pos, rot


def rest_positions(bvh: BVH) -> np.ndarray:
    """(J, 3) joint positions of the rest pose (all rotations identity, translations = OFFSETs)."""
    pos = np.zeros((bvh.num_joints, 3))
    for i, p in enumerate(bvh.parents):
        pos[i] = bvh.offsets[i] + (pos[p] if p >= 0 else 0.0)
    return pos
