"""The hand-made corpus of bad inputs (the reliability issue's probe, generated in code), as regression cases.

Each case builds one file (or option set), loads it with the reader a user would reach, and expects
"ok" (a checked result, no warning), "warn" (a checked result with a repair warning containing the
given words) or "error" (one printable line containing them). Nothing else may happen.
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

import fuzz_support as F


@dataclass
class Case:
    id: str
    reader: str
    build: Callable[[Path], Path]
    expect: str                                  # ok / warn / error
    words: tuple[str, ...] = ()
    load: Callable[..., Any] | None = None       # default: the reader's
    kw: dict = field(default_factory=dict)
    check: Callable[[Any], None] | None = None


# --------------------------------------------------------------------------------------------------
# builders

def _csv_lines(n: int = 100) -> list[str]:
    return F.seed_csv(n).decode().strip().split("\n")


def _write(name: str, data: str | bytes, encoding: str = "utf-8") -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        p = tmp / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode(encoding))
        return p
    return build


def _csv(name: str, edit: Callable[[list[str]], list[str]] | None = None, n: int = 100, **kw) -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        lines = _csv_lines(n)
        if edit:
            lines = edit(lines)
        p = tmp / name
        p.write_text("\n".join(lines) + "\n", **kw)
        return p
    return build


def _cell(lines: list[str], line_no: int, col: str, value: str) -> list[str]:
    """Set column ``col`` of file line ``line_no`` (1-based, line 1 is the header)."""
    hdr = lines[0].split(",")
    cells = lines[line_no - 1].split(",")
    cells[hdr.index(col)] = value
    lines[line_no - 1] = ",".join(cells)
    return lines


def _scale_positions(lines: list[str], k: float) -> list[str]:
    hdr = lines[0].split(",")
    cols = [i for i, h in enumerate(hdr) if "_pos_" in h]
    out = [lines[0]]
    for ln in lines[1:]:
        c = ln.split(",")
        for i in cols:
            c[i] = repr(float(c[i]) * k)
        out.append(",".join(c))
    return out


def _scale_times(lines: list[str], k: float, offset: float = 0.0) -> list[str]:
    out = [lines[0]]
    for ln in lines[1:]:
        c = ln.split(",")
        c[0] = repr(float(c[0]) * k + offset)
        out.append(",".join(c))
    return out


def _jsonl(name: str, edit: Callable[[list[str]], list[str]] | None = None, style: str = "pose",
           n: int = 30) -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        lines = F.seed_jsonl(n, style).decode().strip().split("\n")
        if edit:
            lines = edit(lines)
        p = tmp / name
        p.write_text("\n".join(lines) + "\n")
        return p
    return build


def _json_edit(line_no: int, fn: Callable[[dict], None]) -> Callable[[list[str]], list[str]]:
    def edit(lines: list[str]) -> list[str]:
        obj = json.loads(lines[line_no - 1])
        fn(obj)
        lines[line_no - 1] = json.dumps(obj)
        return lines
    return edit


def _bvh(name: str, edit: Callable[[str], str], seed: Callable[[], bytes] = F.seed_tracking_bvh) -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        p = tmp / name
        p.write_text(edit(seed().decode()))
        return p
    return build


def _deep_bvh(depth: int, devices: bool) -> str:
    h = ["HIERARCHY", "ROOT Root", "{", "OFFSET 0 0 0", "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for i in range(depth):
        h += [f"JOINT J{i}", "{", "OFFSET 0 0.001 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    n_chan = 6 + 3 * depth
    if devices:
        for name, x in (("Head", 0), ("LeftController", -30), ("RightController", 30)):
            h += [f"JOINT {name}", "{", f"OFFSET {x} 150 -20", "CHANNELS 3 Zrotation Xrotation Yrotation",
                  "End Site", "{", "OFFSET 0 0 -5", "}", "}"]
            n_chan += 3
    h += ["}"] * (depth + 1)
    rows = []
    for f in range(20):
        vals = [0.0] * n_chan
        vals[-1] = float(f)  # the right controller turns a little
        vals[-4] = -float(f)
        vals[-7] = 0.5 * f
        rows.append(" ".join(f"{v:g}" for v in vals))
    return "\n".join(h + ["MOTION", "Frames: 20", "Frame Time: 0.0166667"] + rows) + "\n"


def _npz(name: str, edit: Callable[[dict], None] | None = None, compressed: bool = False,
         post: Callable[[bytes], bytes] | None = None) -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        fields = F.seed_amass_fields()
        if edit:
            edit(fields)
        data = F.npz_bytes(fields, compressed)
        if post:
            data = post(data)
        p = tmp / name
        p.write_bytes(data)
        return p
    return build


def _bad_crc(data: bytes) -> bytes:
    """Flip one byte inside the stored 'poses' member's data (the zip CRC no longer matches)."""
    import io

    with zipfile.ZipFile(io.BytesIO(data)) as z:
        info = z.getinfo("poses.npy")
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + 200
    b = bytearray(data)
    b[start] ^= 0xFF
    return bytes(b)


def _huge_shape(data: bytes) -> bytes:
    """Re-zip the archive with the .npy header of 'trans' claiming 10^12 rows (valid CRCs: a crafted file)."""
    import io

    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for name in src.namelist():
            member = src.read(name)
            if name == "trans.npy":
                member = member.replace(b"'shape': (12, 3), }", b"'shape': (1000000000000, 3), }", 1)
            z.writestr(name, member)
    return out.getvalue()


def _weights(name: str, edit: Callable[[dict, dict], str | None] | None = None,
             post: Callable[[bytes], bytes] | None = None) -> Callable[[Path], Path]:
    def build(tmp: Path) -> Path:
        tensors, info = F.weights_parts()
        raw = edit(tensors, info) if edit else None
        p = tmp / name
        F.write_weights(p, tensors, info, raw)
        if post:
            p.write_bytes(post(p.read_bytes()))
        return p
    return build


def _set(d: dict, key: str, value) -> None:
    d[key] = value


def _t_nan(t: dict, info: dict) -> None:
    k = sorted(k for k in t if not k.startswith("norm."))[3]
    t[k] = t[k].clone()
    t[k].view(-1)[0] = float("nan")


def _t_int(t: dict, info: dict) -> None:
    k = sorted(k for k in t if not k.startswith("norm."))[0]
    t[k] = t[k].to(__import__("torch").int64)


def _t_shape(t: dict, info: dict) -> None:
    import torch

    k = sorted(k for k in t if not k.startswith("norm.") and t[k].dim() == 2)[0]
    t[k] = torch.zeros(t[k].shape[0] + 1, t[k].shape[1])


def _random_bytes(name: str, size: int, seed: int = 0) -> Callable[[Path], Path]:
    return _write(name, np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes())


def _frames(lo: int, hi: int) -> Callable[[Any], None]:
    def check(result) -> None:
        assert lo <= result.num_frames <= hi, result.num_frames
    return check


def _load_map_obj(obj):
    def load(path):
        from model.mocap.retarget import load_joint_map

        return load_joint_map(obj)
    return load


def _load_option(**kw):
    def load(path):
        return F.load_tracking(path, **kw)
    return load


CSV, LONG, JSONL, JARR, TBVH, MBVH, NPZ, MAP, W = ("tracking csv", "tracking long csv", "tracking jsonl",
                                                  "tracking json array", "tracking bvh", "motion bvh",
                                                  "amass npz", "joint map", "weights")

CASES: list[Case] = [
    # ---- tracking CSV: structure
    Case("csv_ok", CSV, _csv("ok.csv"), "ok", check=_frames(100, 100)),
    Case("csv_unclosed_quote_line_12", CSV, _csv("q.csv", lambda L: _cell(L, 12, "head_pos_x", '"0.5')), "error",
         ("line 12", "unclosed quote")),
    Case("csv_unclosed_quote_last_line", CSV, _csv("ql.csv", lambda L: _cell(L, 101, "head_pos_x", '"0.5')), "warn",
         ("line 101", "unclosed quote", "truncated")),
    Case("csv_truncated_last_row", CSV, _csv("tr.csv", lambda L: L[:-1] + [L[-1][:40]]), "warn", ("line 101", "truncated")),
    Case("csv_short_row_in_the_middle", CSV, _csv("sr.csv", lambda L: L[:49] + [L[49][:40]] + L[50:]), "error",
         ("line 50", "fields")),
    Case("csv_empty", CSV, _write("e.csv", ""), "error", ("empty",)),
    Case("csv_comments_only", CSV, _write("c.csv", "# nothing\n\n// here\n"), "error", ("empty",)),
    Case("csv_header_only", CSV, _csv("h.csv", lambda L: L[:1]), "error", ("line 1", "no data rows")),
    Case("csv_numbers_without_header", CSV, _csv("nh.csv", lambda L: L[1:]), "error", ("no header row",)),
    Case("csv_one_row", CSV, _csv("one.csv", lambda L: L[:2]), "error", ("fewer than 2",)),
    Case("csv_no_tracking_columns", CSV, _write("cols.csv", "a,b,c\n1,2,3\n"), "error", ("missing columns",)),
    Case("csv_text_in_a_number", CSV, _csv("t.csv", lambda L: _cell(L, 5, "left_pos_y", "abc")), "error",
         ("line 5", "left_pos_y", "'abc'")),
    Case("csv_huge_quoted_cell", CSV, _csv("hq.csv", lambda L: _cell(L, 7, "head_pos_x", '"' + "x" * 140_000 + '"')),
         "error", ("line 7", "malformed CSV", "field larger")),
    Case("csv_huge_unquoted_cell", CSV, _csv("hu.csv", lambda L: _cell(L, 7, "head_pos_x", "x" * 200_000)), "error",
         ("line 7", "non-numeric")),
    Case("csv_line_over_1_mib", CSV, _csv("ll.csv", lambda L: _cell(L, 9, "head_pos_x", "1" * (1 << 21))), "error",
         ("line 9", "longer than")),
    Case("csv_random_bytes", CSV, _random_bytes("junk.csv", 1 << 20), "error", ("binary data",)),
    Case("csv_control_bytes_in_header", CSV, _write("ctl.csv", "\x1b[31mtime\x07,x\n1,2\n"), "error",
         ("missing columns", "\\x1b")),
    Case("csv_nul_in_a_cell_after_8k", CSV, _csv("nul.csv", lambda L: _cell(L, 80, "head_pos_x", "1\x002")), "error",
         ("line 80", "non-numeric", "\\x00")),
    Case("csv_utf8_bom", CSV, _csv("bom.csv", encoding="utf-8-sig"), "ok"),
    Case("csv_utf16_bom", CSV, _csv("u16.csv", encoding="utf-16"), "ok"),
    Case("csv_latin1_column_name", CSV, _csv("l1.csv", lambda L: [L[0] + ",Bemerkung é"] + [x + ",ok" for x in L[1:]],
                                             encoding="latin-1"), "ok"),
    Case("csv_cr_line_endings", CSV, lambda tmp: (tmp / "cr.csv", (tmp / "cr.csv").write_text(
        "\r".join(_csv_lines()) + "\r", newline=""))[0], "ok"),
    Case("csv_semicolon_decimal_comma", CSV, _csv("semi.csv", lambda L: [x.replace(",", ";").replace(".", ",")
                                                                         for x in L]), "ok"),
    Case("csv_tsv", CSV, _csv("tab.tsv", lambda L: [x.replace(",", "\t") for x in L]), "ok"),
    # ---- tracking CSV: values
    Case("csv_rot_1e155_one_row", CSV, _csv("big.csv", lambda L: _cell(L, 20, "head_rot_x", "1e155")), "warn",
         ("line 20", "impossible values", "dropped")),
    Case("csv_rot_inf_many_rows", CSV, _csv("infs.csv", lambda L: [_cell(L, i, "head_rot_x", "inf") for i in
                                                                   range(2, 40)][-1]), "error", ("impossible values",)),
    Case("csv_pos_1e400_one_row", CSV, _csv("ovf.csv", lambda L: _cell(L, 33, "left_pos_z", "1e400")), "warn",
         ("line 33", "impossible")),
    Case("csv_nan_row", CSV, _csv("nan.csv", lambda L: _cell(_cell(L, 30, "head_pos_x", "nan"), 31, "head_pos_y", "")),
         "warn", ("head: 2 of 100 samples missing", "lines 30-31")),
    Case("csv_head_all_nan", CSV, _csv("allnan.csv", lambda L: [L[0]] + [",".join(
        c if not (1 <= i <= 7) else "nan" for i, c in enumerate(x.split(","))) for x in L[1:]]), "error",
         ("no valid samples for head",)),
    Case("csv_spike_row", CSV, _csv("spike.csv", lambda L: _cell(L, 40, "head_pos_y", "50")), "warn",
         ("line 40", "glitch")),
    Case("csv_backwards_and_duplicate_times", CSV, _csv("bk.csv", lambda L: L[:10] + [L[11], L[10]] + L[12:20] + [L[20]] * 2
                                                        + L[21:]), "warn", ("backwards", "duplicate")),
    # ---- tracking CSV: time bounds
    Case("csv_last_time_36000", CSV, _csv("t36k.csv", lambda L: _cell(L, 101, "time", "36000")), "warn",
         ("line 101", "far outside", "36000"), check=_frames(97, 100)),
    Case("csv_last_time_1e9", CSV, _csv("t1e9.csv", lambda L: _cell(L, 101, "time", "1e9")), "warn",
         ("line 101", "far outside"), check=_frames(97, 100)),
    Case("csv_last_time_1e308", CSV, _csv("t1e308.csv", lambda L: _cell(L, 101, "time", "1e308")), "warn",
         ("line 101", "far outside"), check=_frames(97, 100)),
    Case("csv_first_time_minus_1e9", CSV, _csv("tneg.csv", lambda L: _cell(L, 2, "time", "-1e9")), "warn",
         ("line 2", "far outside"), check=_frames(97, 100)),
    Case("csv_time_inf", CSV, _csv("tinf.csv", lambda L: _cell(L, 50, "time", "inf")), "warn", ("line 50", "impossible")),
    Case("csv_times_in_ms_declared_s", CSV, _csv("ms.csv", lambda L: _scale_times(L, 1000.0)), "error",
         ("sample interval", "--time-units"), kw={"time_units": "s"}),
    Case("csv_times_in_ns_declared_s", CSV, _csv("ns.csv", lambda L: _scale_times(L, 1e9)), "error",
         ("10 h", "--time-units"), kw={"time_units": "s"}),
    Case("csv_two_sessions_11_h_apart", CSV, _csv("two.csv", lambda L: L + _scale_times(L, 1.0, 39600.0)[1:]), "error",
         ("10 h",)),
    Case("csv_frame_rate_option_1e6", CSV, _csv("fr.csv"), "error", ("frame_rate", "frames per second"),
         kw={"time_units": "frames", "frame_rate": 1e6}),
    Case("csv_fps_option_zero", CSV, _csv("fps0.csv"), "error", ("fps",), kw={"fps": 0.0}),
    Case("csv_fps_option_1e9", CSV, _csv("fps9.csv"), "error", ("fps",), kw={"fps": 1e9}),
    # ---- tracking CSV: units
    Case("csv_mm_declared_m", CSV, _csv("mm.csv", lambda L: _scale_positions(L, 1000.0)), "error",
         ("units 'm'", "look like mm", "--units mm"), kw={"units": "m"}),
    Case("csv_cm_declared_m", CSV, _csv("cm.csv", lambda L: _scale_positions(L, 100.0)), "error",
         ("look like cm", "--units cm"), kw={"units": "m"}),
    Case("csv_mm_declared_cm", CSV, _csv("mmcm.csv", lambda L: _scale_positions(L, 1000.0)), "error",
         ("look like mm",), kw={"units": "cm"}),
    Case("csv_m_declared_mm", CSV, _csv("mmm.csv"), "error", ("look like m",), kw={"units": "mm"}),
    Case("csv_mm_auto", CSV, _csv("mmauto.csv", lambda L: _scale_positions(L, 1000.0)), "ok"),
    Case("csv_hands_2_m_away", CSV, _csv("far.csv", lambda L: _scale_positions(L, 3.0)), "warn", ("from the head",),
         kw={"units": "m"}),
    # ---- tracking long CSV
    Case("long_ok", LONG, _write("long.csv", F.seed_csv_long()), "ok"),
    Case("long_unknown_device_rows", LONG, lambda tmp: _write("lu.csv", F.seed_csv_long().decode() +
                                                          "0.1,tracker_waist,0,1,0,0,0,0,1\n")(tmp), "warn",
         ("ignored rows", "tracker_waist")),
    Case("long_missing_device", LONG, lambda tmp: _write("lm.csv", "\n".join(
        x for x in F.seed_csv_long().decode().split("\n") if "right" not in x))(tmp), "error", ("no rows for device",)),
    # ---- tracking JSON Lines
    Case("jsonl_ok", JSONL, _jsonl("ok.jsonl"), "ok"),
    Case("jsonl_openvr_ok", JSONL, _jsonl("ovr.jsonl", style="openvr"), "ok"),
    Case("jsonl_matrix_row_not_a_list", JSONL, _jsonl("mx.jsonl", _json_edit(5, lambda o: _set(
        o["hmd"], "mDeviceToAbsoluteTracking", [[1, 0, 0, 0], 5, [0, 0, 1, 0]])), style="openvr"), "error",
         ("line 5", "matrix")),
    Case("jsonl_nested_100000_deep", JSONL, _jsonl("deep.jsonl", lambda L: L[:2] + ["[" * 100_000 + "]" * 100_000] + L[3:]),
         "error", ("line 3", "nested too deeply")),
    Case("jsonl_object_nested_100000_deep", JSONL, _jsonl("deepo.jsonl", lambda L: L[:2] + ['{"a":' * 100_000 + "1"
                                                                                          + "}" * 100_000] + L[3:]),
         "error", ("line 3", "nested too deeply")),
    Case("jsonl_time_10_pow_400", JSONL, _jsonl("t400.jsonl", lambda L: L[:6] + [L[6].replace(
        L[6].split(",")[0], '{"time": 1' + "0" * 400, 1)] + L[7:]), "warn", ("line 7", "impossible")),
    Case("jsonl_position_1e400", JSONL, _jsonl("p400.jsonl", _json_edit(9, lambda o: _set(o["head"], "position",
                                                                                        [0, 1e400, 0]))), "warn",
         ("line 9", "impossible")),
    Case("jsonl_truncated_last_line", JSONL, _jsonl("tl.jsonl", lambda L: L[:-1] + [L[-1][:25]]), "warn",
         ("line 30", "truncated")),
    Case("jsonl_invalid_line_in_the_middle", JSONL, _jsonl("mid.jsonl", lambda L: L[:9] + [L[9][:25]] + L[10:]), "error",
         ("line 10", "invalid JSON")),
    Case("jsonl_pose_nested_objects", JSONL, _jsonl("pn.jsonl", _json_edit(4, lambda o: _set(
        o, "head", {"pose": {"pose": {"pose": {"pose": {"position": [0, 1, 0], "rotation": [0, 0, 0, 1]}}}}}))),
         "error", ("line 4", "nested")),
    Case("jsonl_null_device", JSONL, _jsonl("nd.jsonl", _json_edit(8, lambda o: _set(o, "left", None))), "warn",
         ("left: 1 of 30 samples missing", "line 8")),
    Case("jsonl_empty", JSONL, _write("e.jsonl", "\n\n"), "error", ("empty",)),
    Case("jsonl_meta_not_an_object", JSONL, _jsonl("meta.jsonl", lambda L: ['{"meta": 5}'] + L), "error", ("meta",)),
    Case("jsonl_random_bytes", JSONL, _random_bytes("junk.jsonl", 1 << 20, 1), "error", ("binary data",)),
    Case("jsonl_junk_braces", JSONL, _write("braces.jsonl", "{{{{" * 250_000 + "\n"), "error", ("line 1", "invalid JSON")),
    Case("jsonl_utf8_bom", JSONL, lambda tmp: _write("bom.jsonl", b"\xef\xbb\xbf" + F.seed_jsonl())(tmp), "ok"),
    Case("json_array_ok", JARR, _write("arr.json", F.seed_json_array()), "ok"),
    Case("json_array_empty", JARR, _write("arr0.json", "[]\n"), "error", ("no frames",)),
    Case("json_array_of_numbers", JARR, _write("arrn.json", "[1, 2]\n"), "error", ("expected one JSON object",)),
    Case("json_array_unclosed", JARR, lambda tmp: _write("arru.json", F.seed_json_array()[:-4])(tmp), "error",
         ("invalid JSON",)),
    Case("json_array_compact_one_line_over_1_mib", JARR, lambda tmp: _write("compact.json", json.dumps(
        [json.loads(x) for x in F.seed_jsonl(4000).decode().split("\n") if x]))(tmp), "ok", check=_frames(3999, 4000)),
    Case("json_frames_document_one_line", JARR, lambda tmp: _write("doc1.json", json.dumps(
        {"frames": [json.loads(x) for x in F.seed_jsonl().decode().split("\n") if x]}))(tmp), "ok"),
    Case("json_array_then_text_junk", JARR, _write("ajunk.json", "[" + "x" * (3 << 20)), "error",
         ("line 1", "invalid JSON")),
    Case("json_document_then_text_junk", JARR, _write("djunk.json", "{\n" + "x, " * (1 << 20)), "error",
         ("invalid JSON",)),
    Case("json_frames_document", JARR, lambda tmp: _write("doc.json", json.dumps(
        {"frames": [json.loads(x) for x in F.seed_jsonl().decode().split("\n") if x]}, indent=2))(tmp), "ok"),
    # ---- tracking BVH
    Case("tbvh_ok", TBVH, _write("ok.bvh", F.seed_tracking_bvh()), "ok"),
    Case("tbvh_frame_time_100000", TBVH, _bvh("ft.bvh", lambda s: s.replace("Frame Time: 0.016666666666666666",
                                                                            "Frame Time: 100000")), "error",
         ("Frame Time 100000", "frames per second")),
    Case("tbvh_frame_time_1e-7", TBVH, _bvh("ft7.bvh", lambda s: s.replace("Frame Time: 0.016666666666666666",
                                                                           "Frame Time: 1e-7")), "error",
         ("Frame Time 1e-7",)),
    Case("tbvh_utf8_bom", TBVH, lambda tmp: _write("bom.bvh", b"\xef\xbb\xbf" + F.seed_tracking_bvh())(tmp), "ok"),
    Case("tbvh_hierarchy_1000_deep", TBVH, _write("deep.bvh", _deep_bvh(1000, devices=True)), "warn", ("convention",)),
    Case("tbvh_truncated", TBVH, _bvh("cut.bvh", lambda s: s[: len(s) - 300]), "error", ("truncated",)),
    Case("tbvh_frames_1e9_few_rows", TBVH, _bvh("f9.bvh", lambda s: s.replace("Frames: 30", "Frames: 1000000000")),
         "error", ("Frames 1000000000", "10 h")),
    Case("tbvh_frames_over_10_h", TBVH, _bvh("f10h.bvh", lambda s: s.replace("Frames: 30", "Frames: 3000000")), "error",
         ("10 h",)),
    Case("tbvh_frames_more_than_rows", TBVH, _bvh("fm.bvh", lambda s: s.replace("Frames: 30", "Frames: 5000")), "error",
         ("file ends after 30 of the 5000 frames",)),
    Case("tbvh_nan_value", TBVH, _bvh("nan.bvh", lambda s: s.replace("160.16647", "nan", 1)), "error",
         ("non-finite",)),
    Case("tbvh_value_1e300", TBVH, _bvh("big.bvh", lambda s: s.replace("160.16647", "1e300", 1)), "error",
         ("out of range",)),
    Case("tbvh_random_bytes", TBVH, _random_bytes("junk.bvh", 1 << 20, 2), "error", ("binary data",)),
    Case("tbvh_text_junk", TBVH, _write("text.bvh", "hello world\n" * 100_000), "error", ("line 1", "HIERARCHY")),
    # ---- full-body BVH (retargeted)
    Case("mbvh_ok", MBVH, _write("ok.bvh", F.seed_motion_bvh()), "ok"),
    Case("mbvh_utf8_bom", MBVH, lambda tmp: _write("bom.bvh", b"\xef\xbb\xbf" + F.seed_motion_bvh())(tmp), "ok"),
    Case("mbvh_hierarchy_1000_deep", MBVH, _write("deep.bvh", _deep_bvh(1000, devices=False)), "error",
         ("joint map",)),
    Case("mbvh_frame_time_1e-7", MBVH, _bvh("ft.bvh", lambda s: s.replace(s[s.index("Frame Time:"):].split("\n")[0],
                                                                          "Frame Time: 1e-7"), F.seed_motion_bvh),
         "error", ("Frame Time 1e-7",)),
    # ---- AMASS .npz
    Case("npz_ok", NPZ, _npz("ok.npz"), "ok"),
    Case("npz_truncated", NPZ, _npz("cut.npz", post=lambda b: b[: len(b) // 2]), "error", ("npz",)),
    Case("npz_truncated_compressed", NPZ, _npz("cutc.npz", compressed=True, post=lambda b: b[:-40]), "error", ("npz",)),
    Case("npz_bad_crc", NPZ, _npz("crc.npz", post=_bad_crc), "error", ("field 'poses'", "corrupt")),
    Case("npz_empty_file", NPZ, _write("empty.npz", b""), "error", ("empty",)),
    Case("npz_is_a_npy", NPZ, lambda tmp: (np.save(tmp / "a.npy", np.zeros(3)), os.replace(tmp / "a.npy", tmp / "a.npz"),
                                           tmp / "a.npz")[2], "error", (".npy",)),
    Case("npz_betas_0x16", NPZ, _npz("b0.npz", lambda f: _set(f, "betas", np.zeros((0, 16)))), "error", ("betas", "empty")),
    Case("npz_framerate_1e-4", NPZ, _npz("fr4.npz", lambda f: _set(f, "mocap_framerate", np.array(1e-4))), "error",
         ("mocap_framerate", "frames per second")),
    Case("npz_framerate_1e9", NPZ, _npz("fr9.npz", lambda f: _set(f, "mocap_framerate", np.array(1e9))), "error",
         ("mocap_framerate",)),
    Case("npz_poses_1e300", NPZ, _npz("p300.npz", lambda f: _set(f, "poses", np.full((12, 156), 1e300))), "error",
         ("poses", "out of range")),
    Case("npz_trans_nan", NPZ, _npz("tn.npz", lambda f: f["trans"].__setitem__((3, 1), np.nan)), "error",
         ("trans", "NaN")),
    Case("npz_header_claims_1e12_rows", NPZ, _npz("huge.npz", post=_huge_shape), "error", ("claims shape",)),
    Case("npz_object_array", NPZ, _npz("obj.npz", lambda f: _set(f, "gender", np.array({"x": 1}, dtype=object))),
         "error", ("pickle",)),
    Case("npz_random_bytes", NPZ, _random_bytes("junk.npz", 1 << 20, 3), "error", ("npz",)),
    Case("npz_poses_int_ok", NPZ, _npz("pint.npz", lambda f: _set(f, "poses", np.zeros((12, 156), dtype=np.int32))), "ok"),
    # ---- joint maps
    Case("map_ok", MAP, _write("map.json", F.seed_joint_map()), "ok"),
    Case("map_utf8_bom", MAP, lambda tmp: _write("bom.json", b"\xef\xbb\xbf" + F.seed_joint_map())(tmp), "ok"),
    Case("map_latin1", MAP, _write("l1.json", '{"pelvis": "Hüfte"}', "latin-1"), "error", ("not UTF-8",)),
    Case("map_null_value", MAP, _write("null.json", '{"pelvis": null}'), "error", ("'pelvis'", "not a joint name")),
    Case("map_dict_with_none", MAP, _write("unused.json", "{}"), "error", ("'pelvis'",),
         load=_load_map_obj({"pelvis": None})),
    Case("map_nested_100000_deep", MAP, _write("deep.json", "[" * 100_000 + "]" * 100_000), "error", ("nested",)),
    Case("map_a_list", MAP, _write("list.json", '["pelvis"]'), "error", ("JSON object",)),
    Case("map_unknown_joint_names", MAP, _write("unk.json", '{"tail": "Tail"}'), "error", ("unknown SMPL joint",)),
    Case("map_too_large", MAP, _write("big.json", "{" + " " * (2 << 20) + "}"), "error", ("too large",)),
    Case("map_invalid_json", MAP, _write("bad.json", '{"pelvis": "Hips",\n'), "error", ("invalid JSON",)),
    # ---- weights
    Case("weights_ok", W, _weights("ok.safetensors"), "ok"),
    Case("weights_nan_tensor", W, _weights("nan.safetensors", lambda t, i: _t_nan(t, i)), "error", ("NaN",)),
    Case("weights_std_zero", W, _weights("std0.safetensors", lambda t, i: _set(t, "norm.std", t["norm.std"] * 0)),
         "error", ("norm.std", "positive")),
    Case("weights_integer_tensor", W, _weights("int.safetensors", lambda t, i: _t_int(t, i)), "error",
         ("expected floating point",)),
    Case("weights_mean_wrong_shape", W, _weights("mean.safetensors", lambda t, i: _set(t, "norm.mean", t["norm.mean"][:66].clone())),
         "error", ("norm.mean", "shape")),
    Case("weights_not_safetensors", W, _random_bytes("junk.safetensors", 4096, 4), "error",
         ("junk.safetensors", "not a safetensors")),
    Case("weights_no_config", W, _weights("nocfg.safetensors", lambda t, i: json.dumps({"meta": {}})), "error",
         ("no 'config'",)),
    Case("weights_window_0", W, _weights("w0.safetensors", lambda t, i: json.dumps(
        {"config": {**i["config"], "window": 0}})), "error", ("config.window",)),
    Case("weights_shape_mismatch", W, _weights("shape.safetensors", lambda t, i: _t_shape(t, i)), "error",
         ("shape", "the config needs")),
    Case("weights_metadata_not_json", W, _weights("md.safetensors", lambda t, i: "{not json"), "error", ("not JSON",)),
    Case("weights_truncated", W, _weights("cut.safetensors", post=lambda b: b[: len(b) // 2]), "error",
         ("cut.safetensors",)),
    Case("weights_header_length_lies", W, _weights("hdr.safetensors", post=lambda b: (10 ** 12).to_bytes(8, "little") + b[8:]),
         "error", ("hdr.safetensors",)),
]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("corpus")


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, work: Path):
    tmp = work / case.id
    tmp.mkdir()
    path = case.build(tmp)
    reader = F.READERS.get(case.reader)
    load = case.load or (reader.load if reader else F.load_weights)
    if case.kw:
        load = _load_option(**case.kw) if case.load is None else load
    kind, text = F.outcome(load, path, case.reader, source="corpus")
    got = "warn" if kind == "ok" and text else kind
    assert got == case.expect, f"{case.id}: expected {case.expect}, got {got}: {text}"
    for w in case.words:
        assert w in text, f"{case.id}: {w!r} not in {text!r}"
    if case.check is not None:
        case.check(load(path))
    assert len(text) < 2100


def test_corpus_covers_every_reader():
    assert {c.reader for c in CASES} == set(F.READERS) | {W}


def test_the_model_output_is_checked_before_anything_is_written():
    """Finite weights can still overflow: Reconstructor.run refuses a NaN/inf result (WeightsError, one line)."""
    import torch

    from model.errors import WeightsError
    from model.nn.inference import Reconstructor

    rec = Reconstructor.random(F.TINY)
    rec.mean = torch.full_like(rec.mean, float("nan"))
    with pytest.raises(WeightsError, match="NaN/inf in 40 of 40 frames") as e:
        rec.run(torch.zeros(40, 54), steps=1)
    F.check_message(e.value)
