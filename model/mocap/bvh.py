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

import numpy as np

from ..errors import BVHError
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

class _Tokens:
    """Whitespace tokens of the HIERARCHY section with their 1-based line numbers."""

    def __init__(self, lines: list[str], source: str) -> None:
        self.toks: list[tuple[str, int]] = []
        self.line_of_motion = None
        for ln, line in enumerate(lines, 1):
            parts = line.split()
            if parts and parts[0].upper() == "MOTION":
                self.line_of_motion = ln
                break
            self.toks.extend((p, ln) for p in parts)
        self.pos = 0
        self.source = source
        self.last_line = len(lines)

    def error(self, msg: str, line: int | None = None) -> BVHError:
        if line is None:
            line = self.toks[min(self.pos, len(self.toks) - 1)][1] if self.toks else 1
        return BVHError(f"{self.source}: line {line}: {msg}")

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.toks):
            end = self.line_of_motion or self.last_line
            raise BVHError(f"{self.source}: line {end}: unexpected end of hierarchy while reading {what} "
                           "(truncated or unbalanced braces?)")
        tok = self.toks[self.pos]
        self.pos += 1
        return tok

    def peek(self) -> str | None:
        return self.toks[self.pos][0] if self.pos < len(self.toks) else None

    def expect(self, word: str) -> int:
        tok, ln = self.next(word)
        if tok.upper() != word.upper():
            raise self.error(f"expected {word!r}, got {tok!r}", ln)
        return ln

    def number(self, what: str) -> float:
        tok, ln = self.next(what)
        try:
            v = float(tok)
        except ValueError:
            raise self.error(f"expected a number for {what}, got {tok!r}", ln) from None
        if not math.isfinite(v):
            raise self.error(f"{what} is not finite ({tok})", ln)
        return v

    def name_rest_of_line(self, what: str) -> str:
        tok, ln = self.next(what)
        parts = [tok]
        while self.pos < len(self.toks) and self.toks[self.pos][1] == ln and self.toks[self.pos][0] != "{":
            parts.append(self.toks[self.pos][0])
            self.pos += 1
        if tok == "{":
            raise self.error(f"missing name for {what}", ln)
        return " ".join(parts)


def _parse_joint(t: _Tokens, name: str, parent: int, out: dict) -> None:
    idx = len(out["names"])
    out["names"].append(name)
    out["parents"].append(parent)
    out["offsets"].append(None)
    out["channels"].append(())
    open_line = t.expect("{")
    while True:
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
                raise t.error(f"CHANNELS count of {name!r} must be an integer, got {ntok!r}", nln) from None
            if not 0 <= n <= 6:
                raise t.error(f"joint {name!r} has {n} channels; 0 to 6 are allowed", nln)
            chans = []
            for _ in range(n):
                c, cln = t.next(f"channel names of {name!r}")
                if c.lower() not in _CHANNEL_NAMES:
                    raise t.error(f"unknown channel {c!r} in joint {name!r}", cln)
                chans.append(c)
            kinds = [_CHANNEL_NAMES[c.lower()] for c in chans]
            if len(set(kinds)) != len(kinds):
                raise t.error(f"joint {name!r} repeats a channel: {' '.join(chans)}", nln)
            out["channels"][idx] = tuple(_canonical_channel(c) for c in chans)
        elif key == "JOINT":
            child = t.name_rest_of_line("a JOINT name")
            _parse_joint(t, child, idx, out)
        elif key == "END":
            t.expect("Site")
            t.expect("{")
            t.expect("OFFSET")
            site = [t.number(f"End Site OFFSET of {name!r}") for _ in range(3)]
            t.expect("}")
            out["end_sites"][idx] = np.array(site, dtype=np.float64)
        elif key == "}":
            break
        else:
            raise t.error(f"unexpected {tok!r} in joint {name!r}", ln)
    if out["offsets"][idx] is None:
        raise t.error(f"joint {name!r} has no OFFSET", open_line)


def _canonical_channel(c: str) -> str:
    axis, kind = _CHANNEL_NAMES[c.lower()]
    return f"{axis}{kind}"


def parse_bvh(text: str, source: str = "<string>") -> BVH:
    """Parse BVH text. Raises BVHError with the line number for malformed or truncated input."""
    lines = text.splitlines()
    t = _Tokens(lines, source)
    if not t.toks or t.toks[0][0].upper() != "HIERARCHY":
        raise BVHError(f"{source}: line 1: file does not start with HIERARCHY")
    t.pos = 1
    out: dict = {"names": [], "parents": [], "offsets": [], "channels": [], "end_sites": {}}
    while t.peek() is not None:
        tok, ln = t.next("ROOT")
        if tok.upper() != "ROOT":
            raise t.error(f"expected ROOT, got {tok!r}", ln)
        name = t.name_rest_of_line("the ROOT name")
        _parse_joint(t, name, -1, out)
    if not out["names"]:
        raise BVHError(f"{source}: line {t.last_line}: no ROOT joint in HIERARCHY")
    if len(set(out["names"])) != len(out["names"]):
        dup = sorted({n for n in out["names"] if out["names"].count(n) > 1})
        raise BVHError(f"{source}: duplicate joint names: {', '.join(dup)}")
    if t.line_of_motion is None:
        raise BVHError(f"{source}: line {t.last_line}: no MOTION section (file truncated?)")

    # MOTION header
    ln = t.line_of_motion  # 1-based line of "MOTION"
    body = [(i + 1, lines[i]) for i in range(ln, len(lines)) if lines[i].strip()]
    motion_rest = lines[ln - 1].split()[1:]
    if motion_rest:
        raise BVHError(f"{source}: line {ln}: unexpected text after MOTION")
    frames = _header_value(body, 0, "Frames", source, ln)
    ftime = _header_value(body, 1, "Frame Time", source, ln)
    try:
        n_frames = int(frames[1])
    except ValueError:
        raise BVHError(f"{source}: line {frames[0]}: Frames must be an integer, got {frames[1]!r}") from None
    try:
        frame_time = float(ftime[1])
    except ValueError:
        raise BVHError(f"{source}: line {ftime[0]}: Frame Time must be a number, got {ftime[1]!r}") from None
    if n_frames < 0:
        raise BVHError(f"{source}: line {frames[0]}: negative frame count {n_frames}")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BVHError(f"{source}: line {ftime[0]}: Frame Time must be positive, got {ftime[1]}")

    n_chan = sum(len(c) for c in out["channels"])
    rows = body[2:]
    if len(rows) < n_frames:
        last = rows[-1][0] if rows else ftime[0]
        raise BVHError(f"{source}: line {last}: file ends after {len(rows)} of the {n_frames} frames "
                       f"announced by 'Frames:' (truncated?)")
    if len(rows) > n_frames:
        raise BVHError(f"{source}: line {rows[n_frames][0]}: more frame lines than the {n_frames} "
                       "announced by 'Frames:'")
    split = [r[1].split() for r in rows]
    for (lno, _), vals in zip(rows, split):
        if len(vals) != n_chan:
            raise BVHError(f"{source}: line {lno}: expected {n_chan} channel values, got {len(vals)}")
    try:
        data = np.array(split, dtype=np.float64).reshape(n_frames, n_chan)
    except ValueError:
        for (lno, _), vals in zip(rows, split):
            for v in vals:
                try:
                    float(v)
                except ValueError:
                    raise BVHError(f"{source}: line {lno}: {v!r} is not a number") from None
        raise
    if not np.isfinite(data).all():
        bad = int(np.argwhere(~np.isfinite(data))[0, 0])
        raise BVHError(f"{source}: line {rows[bad][0]}: non-finite channel value (nan/inf)")

    offsets = np.array(out["offsets"], dtype=np.float64)
    local_rot, local_trans = channels_to_local(data, out["channels"], offsets)
    return BVH(names=out["names"], parents=out["parents"], offsets=offsets, channels=out["channels"],
               local_rot=local_rot, local_trans=local_trans, frame_time=frame_time,
               end_sites=out["end_sites"], source=source)


def _header_value(body: list[tuple[int, str]], i: int, key: str, source: str, motion_line: int) -> tuple[int, str]:
    if len(body) <= i:
        raise BVHError(f"{source}: line {body[-1][0] if body else motion_line}: missing '{key}:' line after MOTION")
    lno, line = body[i]
    head, sep, value = line.partition(":")
    if not sep or " ".join(head.split()).lower() != key.lower() or not value.strip():
        raise BVHError(f"{source}: line {lno}: expected '{key}: <value>', got {line.strip()!r}")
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
    """Read a BVH file (see `parse_bvh`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        text = path.read_text(encoding="latin-1")
    return parse_bvh(text, source=str(path))


# ----------------------------------------------------------------------------------------------
# writing

def rotation_order(channels: tuple[str, ...]) -> str:
    """The rotation axes of a joint's channels in order, e.g. 'ZXY' ('' when it has none)."""
    return "".join(c[0].upper() for c in channels if c.lower().endswith("rotation"))


def file_order(bvh: BVH) -> list[int]:
    """Joint indices in the depth-first order a BVH hierarchy lists them (= parse order)."""
    out: list[int] = []

    def visit(j: int) -> None:
        out.append(j)
        for c in bvh.children(j):
            visit(c)

    for r in [i for i, p in enumerate(bvh.parents) if p < 0]:
        visit(r)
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

    def joint(ji: int, depth: int) -> None:
        ind = "\t" * depth
        kind = "ROOT" if bvh.parents[ji] < 0 else "JOINT"
        out.append(f"{ind}{kind} {bvh.names[ji]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {vec(bvh.offsets[ji])}")
        out.append(f"{ind}\tCHANNELS {len(bvh.channels[ji])}" + "".join(f" {c}" for c in bvh.channels[ji]))
        for c in bvh.children(ji):
            joint(c, depth + 1)
        if ji in bvh.end_sites:
            out.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {vec(bvh.end_sites[ji])}", f"{ind}\t}}"])
        out.append(f"{ind}}}")

    for r in [i for i, p in enumerate(bvh.parents) if p < 0]:
        joint(r, 0)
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
