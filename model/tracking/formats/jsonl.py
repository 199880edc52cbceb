"""JSON Lines (or one JSON array / ``{"frames": [...]}``) of frames, including the OpenVR
``mDeviceToAbsoluteTracking`` 3x4 matrix form; read streaming, written one frame a line."""
from __future__ import annotations

import io
import itertools
import json
import math
import re
from array import array
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from ...errors import TrackingFormatError
from ...geom.rotations_np import matrix_to_quat, quat_to_matrix
from .raw import DEVICES, RawDevice, RawRecording, _MISSING, _err, _list_names, _open, _short
from .names import _time_units_from_name, device_of, device_of_value, name_tokens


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
