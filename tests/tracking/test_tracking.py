"""Tracking readers/writers: every format, convention, unit and rate gives back the same joint motion."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from model.errors import InputError
from model.geom import rotations as R
from model.body import skeleton
from model.tracking import offsets as OF
from model.tracking import recording as T
from model.geom.rotations_np import axis_rotation, matrix_to_quat
from model.tracking import formats as tf
from model.body.features import sparse_from_globals
from helpers import DATA as TESTS_DATA, ROOT

DATA = TESTS_DATA / "tracking"


# --------------------------------------------------------------------------------------------------
# synthetic recording: SMPL forward kinematics of a smoothly moving body (realistic joint frames)

def _rot(axis: str, ang) -> torch.Tensor:
    ang = torch.as_tensor(ang, dtype=torch.float64)
    v = torch.zeros(ang.shape + (3,), dtype=torch.float64)
    v[..., "xyz".index(axis)] = ang
    return R.axis_angle_to_matrix(v)


def synth_joints(t: np.ndarray, yaw0: float = 0.3, walk: bool = True, tpose_frame: int | None = None):
    """Head / left wrist / right wrist world transforms (N, 4, 4) at times ``t`` (Blender world)."""
    tt = torch.as_tensor(np.asarray(t, dtype=np.float64))
    n = len(tt)

    def s(f, ph=0.0):
        return torch.sin(2 * math.pi * f * tt + ph)

    loc = torch.eye(3, dtype=torch.float64).repeat(n, 22, 1, 1)
    loc[:, 0] = _rot("z", yaw0 + 0.8 * s(0.15)) @ _rot("x", torch.full((n,), math.pi / 2, dtype=torch.float64))
    loc[:, 3] = _rot("x", 0.1 + 0.05 * s(0.5))
    loc[:, 12] = _rot("y", 0.35 * s(0.4)) @ _rot("x", 0.2 * s(0.3, 1.0))
    loc[:, 15] = _rot("y", 0.25 * s(0.55, 0.5)) @ _rot("x", 0.15 * s(0.45, 2.0))
    loc[:, 16] = _rot("y", -(0.5 + 0.3 * s(0.35))) @ _rot("z", -(1.1 + 0.2 * s(0.6)))
    loc[:, 17] = _rot("y", 0.5 + 0.3 * s(0.3, 1.0)) @ _rot("z", 1.1 + 0.2 * s(0.5, 2.0))
    loc[:, 18] = _rot("y", -(1.2 + 0.4 * s(0.7)))
    loc[:, 19] = _rot("y", 1.2 + 0.4 * s(0.65, 1.0))
    loc[:, 20] = _rot("x", 0.4 * s(0.8)) @ _rot("z", 0.2 * s(0.9))
    loc[:, 21] = _rot("x", 0.4 * s(0.75, 1.0)) @ _rot("z", 0.2 * s(0.85))
    trans = torch.zeros(n, 3, dtype=torch.float64)
    if walk:
        trans[:, 0] = 0.4 * s(0.1)
        trans[:, 1] = 0.15 * tt
    trans[:, 2] = 0.93 + 0.01 * s(1.5)
    if tpose_frame is not None:
        loc[tpose_frame, 1:] = torch.eye(3, dtype=torch.float64)
    pos, rot = skeleton.forward_kinematics(loc, trans, skeleton.rest_joints(dtype=torch.float64))
    out = []
    for j in skeleton.SPARSE_JOINTS:
        m = np.zeros((n, 4, 4))
        m[:, :3, :3] = rot[:, j].numpy()
        m[:, :3, 3] = pos[:, j].numpy()
        m[:, 3, 3] = 1.0
        out.append(m)
    return tuple(out)


@pytest.fixture(scope="module")
def rec60() -> T.Tracking:
    t = np.arange(240) / 60.0
    return T.tracking_from_matrices(t, *synth_joints(t))


def _max_err(a: T.Tracking, b: T.Tracking, n: int | None = None) -> tuple[float, float]:
    """(max position error m, max rotation error deg) over the first n frames."""
    n = n or min(a.num_frames, b.num_frames)
    pe, re = 0.0, 0.0
    for d in tf.DEVICES:
        x, y = a.device(d)[:n], b.device(d)[:n]
        pe = max(pe, float(np.abs(x[:, :3, 3] - y[:, :3, 3]).max()))
        chord = np.linalg.norm(x[:, :3, :3] - y[:, :3, :3], axis=(-2, -1)) / (2 * math.sqrt(2))
        re = max(re, float(np.degrees(2 * np.arcsin(np.clip(chord, 0, 1))).max()))  # exact near 0
    return pe, re


def _ext(fmt: str) -> str:
    return {"bvh": ".bvh", "jsonl": ".jsonl", "jsonl_openvr": ".jsonl", "tsv": ".tsv"}.get(fmt, ".csv")


# --------------------------------------------------------------------------------------------------

def test_import_without_torch():
    code = ("import sys; sys.modules['torch'] = None; import model.tracking.recording as t; "
            "import numpy as np; m = np.tile(np.eye(4), (3, 1, 1)); m[:, 2, 3] = 1.6; "
            "tr = t.tracking_from_matrices([0, .1, .2], m, m, m); print(tr.num_frames)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"


def test_conventions_map_axes():
    # openxr: Y-up, -Z forward -> Blender (x, -z, y); unity (left-handed): (x, z, y)
    c, _ = T.convention_basis("openxr")
    assert np.allclose(c @ [1, 2, 3], [1, -3, 2])
    c, _ = T.convention_basis("unity")
    assert np.allclose(c @ [1, 2, 3], [1, 3, 2])
    # an HMD with identity orientation looks along the convention's forward axis; after conversion its
    # canonical forward (+Y) must point there, its up (+Z) up
    for conv, fwd in (("openxr", [0, 0, -1]), ("unity", [0, 0, 1])):
        c, k = T.convention_basis(conv)
        r = c @ np.eye(3) @ k
        assert np.allclose(r[:, 1], c @ fwd) and np.allclose(r[:, 2], [0, 0, 1])
        assert np.isclose(np.linalg.det(r), 1.0)


def test_offset_presets_give_smpl_joint_frames():
    # an upright HMD / controllers held forward by a subject facing world -Y (canonical device frame Rz(180))
    dev = axis_rotation("z", 180.0)
    root = axis_rotation("x", 90.0)  # SMPL rest orientation facing -Y
    for name in ("quest", "index"):
        off = T.offset_preset(name)
        assert np.allclose(dev @ off.head[:3, :3], root)
        assert off.head[1, 3] < 0 and off.head[2, 3] < 0  # head joint behind and below the HMD
        for side, sign in (("left", 1.0), ("right", -1.0)):
            o = getattr(off, side)
            # with the preset's pitch undone the wrist is the thumb-up, forearm-forward pose
            pitch = 45.0 if name == "quest" else 0.0
            held = dev @ axis_rotation("x", pitch) @ o[:3, :3]
            expect = root @ axis_rotation("z", -90.0 * sign) @ axis_rotation("y", -90.0 * sign)
            assert np.allclose(held, expect, atol=1e-12)
            t_n = axis_rotation("x", pitch) @ o[:3, 3]
            assert t_n[1] < 0  # wrist behind the device along the forearm
    assert np.allclose(T.offset_preset("none").left, np.eye(4))
    with pytest.raises(ValueError):
        T.offset_preset("rift")


ROUND_TRIPS = [
    # fmt, convention, units, offsets, extra writer kwargs
    ("csv", "openxr", "m", "none", {}),
    ("csv", "unity", "cm", "quest", {"style": "camel"}),
    ("csv", "blender", "mm", "index", {"style": "hmd", "quat_order": "wxyz"}),
    ("csv", "unity", "m", "quest", {"style": "dotted", "time_units": "ms"}),
    ("csv", "openxr", "cm", "none", {"style": "q", "time_units": "ns", "time_offset": 1.7e9}),
    ("tsv", "openxr", "mm", "quest", {"time_units": "us"}),
    ("csv_long", "unity", "m", "index", {}),
    ("csv_long", "openxr", "cm", "quest", {"time_units": "ms", "time_offset": 12.5}),
    ("jsonl", "openxr", "m", "quest", {}),
    ("jsonl", "unity", "cm", "none", {}),
    ("jsonl_openvr", "openxr", "m", "index", {}),
    ("bvh", "openxr", "cm", "none", {}),
    ("bvh", "unity", "m", "quest", {}),
    ("csv", "blender_xr", "m", "quest", {}),
]


@pytest.mark.parametrize("fmt,conv,units,offsets,kw", ROUND_TRIPS)
@pytest.mark.parametrize("metadata", [True, False])
def test_round_trip_every_format(tmp_path, rec60, fmt, conv, units, offsets, kw, metadata):
    if conv == "blender_xr" and not metadata:
        pytest.skip("blender_xr is never auto-detected")
    path = tmp_path / f"rec{_ext(fmt)}"
    T.write_tracking(rec60, path, fmt, convention=conv, units=units, offsets=offsets, metadata=metadata, **kw)
    back = T.load_tracking(path, offsets=offsets)
    assert back.info["convention"] == conv and back.info["units"] == units, back.info
    assert back.fps == 60.0 and back.num_frames == rec60.num_frames
    assert np.allclose(back.times, rec60.times, atol=1e-6)  # epoch-ns timestamps carry ~1e-7 s
    pe, re = _max_err(back, rec60)
    tol = (1e-5, 1e-3) if kw.get("time_offset", 0) > 1e6 else (1e-6, 1e-5)
    assert pe < tol[0] and re < tol[1], (pe, re)
    assert torch.allclose(back.to_sparse(torch.float64), rec60.to_sparse(torch.float64), atol=1e-6)
    if metadata:
        assert not back.warnings, back.warnings


@pytest.mark.parametrize("rate", [72.0, 90.0, 30.0])
def test_other_rates_resample_back(tmp_path, rec60, rate):
    path = tmp_path / "r.csv"
    T.write_tracking(rec60, path, "csv", convention="unity", units="cm", rate_hz=rate, offsets="quest")
    raw = T.load_tracking(path, offsets="quest", fps=None)
    assert raw.fps == rate
    back = T.load_tracking(path, offsets="quest", fps=60.0)
    assert back.fps == 60.0 and abs(back.num_frames - rec60.num_frames) <= 1
    pe, re = _max_err(back, rec60)
    tol_p, tol_r = (4e-3, 1.0) if rate == 30.0 else (1e-3, 0.3)  # double linear/slerp resampling
    assert pe < tol_p and re < tol_r, (pe, re)


def test_to_sparse_matches_features(rec60):
    sp = rec60.to_sparse()
    assert sp.shape == (240, 54) and sp.dtype == torch.float32
    mats = np.stack([rec60.head, rec60.left, rec60.right], 1)
    ref = sparse_from_globals(torch.from_numpy(mats[:, :, :3, :3]), torch.from_numpy(mats[:, :, :3, 3]))
    assert torch.allclose(sp.double(), ref, atol=1e-6)


def test_tracking_matches_smpl_joints(rec60):
    # the loaded joints are exactly the FK joints: head joint orientation is the SMPL joint's
    t = rec60.times
    h, l, r = synth_joints(t)
    assert np.allclose(rec60.head, h) and np.allclose(rec60.left, l) and np.allclose(rec60.right, r)


@pytest.mark.parametrize("yaw0,walk,zshift", [(0.3, True, 0.0), (2.4, False, -1.6), (-2.0, True, -0.5)])
@pytest.mark.parametrize("conv", ["unity", "openxr", "blender"])
def test_auto_detects_convention_and_units_from_data(tmp_path, conv, yaw0, walk, zshift):
    t = np.arange(240) / 60.0
    joints = synth_joints(t, yaw0=yaw0, walk=walk)
    for m in joints:
        m[:, 2, 3] += zshift  # eye-level / seated origins: head height is no cue
    units = {"unity": "cm", "openxr": "mm", "blender": "m"}[conv]
    path = tmp_path / "dev.jsonl"
    T.write_device_recording(*joints, path, "jsonl", convention=conv, rate_hz=72.0, offsets="quest", units=units,
                             metadata=False)
    back = T.load_tracking(path, offsets="quest")
    assert back.info["convention"] == conv, back.info["convention_how"]
    assert back.info["units"] == units and back.info["time_units"] == "s"
    truth = T.tracking_from_matrices(t, *joints)
    pe, re = _max_err(back, truth)
    assert pe < 1e-3 and re < 0.3


@pytest.mark.parametrize("time_units,offset", [("ms", 0.0), ("us", 3.0), ("ns", 1.7e9), ("s", 100.0)])
def test_auto_time_units(tmp_path, rec60, time_units, offset):
    path = tmp_path / "t.csv"
    T.write_tracking(rec60, path, "csv", style="camel", time_units=time_units, time_offset=offset,
                     metadata=False, convention="openxr")
    back = T.load_tracking(path, convention="openxr")
    assert back.info["time_units"] == time_units
    assert np.allclose(back.times, rec60.times, atol=1e-6)
    assert math.isclose(back.info["time_origin_s"], offset, rel_tol=1e-9, abs_tol=1e-9)


def test_frame_numbers(tmp_path, rec60):
    path = tmp_path / "f.csv"
    tr30 = T.resample_tracking(rec60, 30.0)
    T.write_tracking(tr30, path, "csv", time_units="frames", metadata=False, convention="openxr")
    assert Path(path).read_text().splitlines()[0].startswith("frame,")
    back = T.load_tracking(path, convention="openxr", frame_rate=30.0)
    assert back.info["time_units"] == "frames" and back.num_frames == rec60.num_frames - 1
    guessed = T.load_tracking(path, convention="openxr")  # no rate given: assumes fps, says so
    assert any("frames" in w for w in guessed.warnings)


def test_column_namings_and_delimiters(tmp_path, rec60):
    for style in tf.WIDE_STYLES:
        for fmt in ("csv", "tsv"):
            path = tmp_path / f"{style}.{fmt}"
            T.write_tracking(rec60, path, fmt, style=style, convention="unity", units="cm", metadata=False)
            back = T.load_tracking(path, convention="unity", units="cm")
            assert _max_err(back, rec60)[0] < 1e-9
    # semicolons with decimal commas (European spreadsheet export)
    src = tmp_path / "snake.csv"
    T.write_tracking(rec60, src, "csv", convention="unity", units="cm", metadata=False)
    text = src.read_text().replace(",", ";")
    text = "\n".join(text.splitlines()[:1] + [ln.replace(".", ",") for ln in text.splitlines()[1:]])
    (tmp_path / "semi.csv").write_text(text)
    back = T.load_tracking(tmp_path / "semi.csv", convention="unity", units="cm")
    assert _max_err(back, rec60)[0] < 1e-9


def test_explicit_mapping(tmp_path, rec60):
    src = tmp_path / "a.csv"
    T.write_tracking(rec60, src, "csv", convention="openxr", metadata=False)
    lines = src.read_text().splitlines()
    names = lines[0].split(",")
    odd = ["clock"] + [f"c{i}" for i in range(1, len(names))]
    (tmp_path / "b.csv").write_text("\n".join([",".join(odd)] + lines[1:]) + "\n")
    mapping = {"time": "clock"}
    for i, n in enumerate(names[1:], start=1):
        dev, qty, comp = n.split("_")
        mapping[f"{dev}.{qty}.{comp}"] = f"c{i}" if i % 2 else i  # names or 0-based indices
    with pytest.raises(T.TrackingFormatError, match="missing columns"):
        T.load_tracking(tmp_path / "b.csv")
    back = T.load_tracking(tmp_path / "b.csv", mapping=mapping, convention="openxr")
    assert _max_err(back, rec60)[0] < 1e-9
    # a headerless file, columns by index only
    (tmp_path / "c.csv").write_text("\n".join(lines[1:]) + "\n")
    by_index = {k: (names.index(f"{k.replace('.', '_')}") if k != "time" else 0) for k in mapping}
    back = T.load_tracking(tmp_path / "c.csv", mapping=by_index, convention="openxr")
    assert _max_err(back, rec60)[0] < 1e-9
    with pytest.raises(ValueError, match="mapping key"):
        T.load_tracking(tmp_path / "b.csv", mapping={"head.position.x": "c1"})


def test_long_layout_device_values(tmp_path, rec60):
    src = tmp_path / "l.csv"
    T.write_tracking(rec60, src, "csv_long", convention="openxr", metadata=False)
    lines = src.read_text().splitlines()
    rename = {"hmd": "HMD", "left_controller": "LeftHand", "right_controller": "/user/hand/right"}
    out = ["timestamp,tracker,x,y,z,qx,qy,qz,qw"]
    for ln in lines[1:]:
        f = ln.split(",")
        f[1] = rename[f[1]]
        out.append(",".join(f))
        if f[1] == "HMD":
            out.append(",".join([f[0], "Tracker_Waist"] + f[2:]))  # an extra device to ignore
    (tmp_path / "m.csv").write_text("\n".join(out) + "\n")
    back = T.load_tracking(tmp_path / "m.csv", convention="openxr", units="m")
    assert back.info["format"] == "csv_long"
    assert _max_err(back, rec60)[0] < 1e-9
    assert any("Tracker_Waist" in w for w in back.warnings)
    # device values chosen explicitly
    m2 = [ln.replace("LeftHand", "ctrl_a").replace("/user/hand/right", "ctrl_b") for ln in out]
    (tmp_path / "n.csv").write_text("\n".join(m2) + "\n")
    with pytest.raises(T.TrackingFormatError, match="no rows for device"):
        T.load_tracking(tmp_path / "n.csv")
    back = T.load_tracking(tmp_path / "n.csv", convention="openxr", units="m",
                           mapping={"device.head": "HMD", "device.left": "ctrl_a", "device.right": "ctrl_b"})
    assert _max_err(back, rec60)[0] < 1e-9


def test_json_key_variants(tmp_path, rec60):
    src = tmp_path / "a.jsonl"
    T.write_tracking(rec60, src, "jsonl", convention="openxr", metadata=False)
    frames = [json.loads(s) for s in src.read_text().splitlines()]
    out = []
    for i, f in enumerate(frames):
        h, l, r = f["head"], f["left"], f["right"]
        g = {"timestamp": f["time"],
             "devices": {"HMD": {"pos": dict(zip("xyz", h["position"])), "rot": dict(zip("xyzw", h["rotation"]))},
                         "leftHand": {"translation": l["position"], "orientation": l["rotation"]},
                         "right_controller": {"position": r["position"], "quaternion_wxyz": r["rotation"][3:] + r["rotation"][:3]}}}
        if i == 100:
            g["devices"]["leftHand"]["isTracked"] = False  # flagged invalid: interpolated over
        out.append(json.dumps(g))
    (tmp_path / "b.jsonl").write_text("\n".join(out) + "\n")
    back = T.load_tracking(tmp_path / "b.jsonl", convention="openxr", units="m")
    assert any("left: 1 of 240 samples" in w for w in back.warnings)
    assert _max_err(back, rec60)[0] < 1e-3  # frame 100 of the left hand is interpolated
    back.left[100] = rec60.left[100]
    assert _max_err(back, rec60)[0] < 1e-9
    # a pretty-printed JSON document with a frames list
    (tmp_path / "c.json").write_text(json.dumps({"frames": [json.loads(s) for s in out]}, indent=2))
    back = T.load_tracking(tmp_path / "c.json", convention="openxr", units="m")
    back.left[100] = rec60.left[100]
    assert _max_err(back, rec60)[0] < 1e-9


def test_fixture_files_read_the_same_motion():
    # tiny hand-shaped fixtures: a SteamVR logger (OpenVR poses list, roles, validity flags, epoch ms)
    # and a Unity/Quest logger (camelCase columns, Unity axes, centimetres)
    t = np.arange(30) / 30.0
    truth = T.tracking_from_matrices(t, *synth_joints(t))
    steam = T.load_tracking(DATA / "steamvr_openvr.jsonl", fps=30.0, offsets="index")
    assert steam.info["convention"] == "openxr" and steam.info["units"] == "m"
    assert steam.info["time_units"] == "ms"
    assert any("left: 1 of 30" in w for w in steam.warnings)
    pe, re = _max_err(steam, truth)
    assert pe < 2e-3 and re < 0.5  # 5-decimal matrices, the lost sample interpolated
    steam.left[12] = truth.left[12]
    assert _max_err(steam, truth) < (5e-5, 0.01)
    quest = T.load_tracking(DATA / "quest_unity.csv", fps=30.0, offsets="quest")
    assert quest.info["convention"] == "unity" and quest.info["units"] == "cm"
    assert _max_err(quest, truth) < (1e-4, 0.05)


def _bad(path: Path, **kw) -> str:
    with pytest.raises(InputError) as e:  # TrackingFormatError, or BVHError for a malformed tracking BVH
        T.load_tracking(path, **kw)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg
    return msg


def test_bad_files_give_one_clear_line(tmp_path, rec60):
    good = tmp_path / "good.csv"
    T.write_tracking(rec60, good, "csv", convention="openxr", metadata=False)
    lines = good.read_text().splitlines()
    hdr = lines[0].split(",")

    p = tmp_path / "empty.csv"
    p.write_text("")
    assert "empty" in _bad(p)
    p.write_text("# only a comment\n\n")
    assert "empty" in _bad(p)
    p = tmp_path / "header_only.csv"
    p.write_text(lines[0] + "\n")
    assert "line 1" in _bad(p) and "no data rows" in _bad(p)

    p = tmp_path / "no_right.csv"
    keep = [i for i, h in enumerate(hdr) if not h.startswith("right")]
    p.write_text("\n".join(",".join(ln.split(",")[i] for i in keep) for ln in lines) + "\n")
    msg = _bad(p)
    assert "missing columns for right" in msg and "found: time, head_pos_x" in msg and "expected" in msg

    p = tmp_path / "text.csv"
    fields = lines[4].split(",")
    fields[hdr.index("left_pos_y")] = "abc"
    p.write_text("\n".join(lines[:4] + [",".join(fields)] + lines[5:]) + "\n")
    msg = _bad(p)
    assert "line 5" in msg and "'left_pos_y'" in msg and "'abc'" in msg

    p = tmp_path / "nan.csv"
    rows = [ln.split(",") for ln in lines[1:]]
    for r in rows:
        r[1:8] = ["nan"] * 7
    p.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    assert "no valid samples for head" in _bad(p)

    p = tmp_path / "one.csv"
    p.write_text("\n".join(lines[:2]) + "\n")
    assert "fewer than 2 valid samples" in _bad(p)

    p = tmp_path / "short_row.csv"
    p.write_text("\n".join(lines[:3] + [",".join(lines[3].split(",")[:5])] + lines[4:]) + "\n")
    assert "line 4" in _bad(p) and "fields" in _bad(p)

    p = tmp_path / "numbers.csv"
    p.write_text("\n".join(lines[1:]) + "\n")
    assert "no header row" in _bad(p)

    p = tmp_path / "euler.csv"
    p.write_text("time,head_pos_x,head_pos_y,head_pos_z,head_rot_x,head_rot_y,head_rot_z\n0,0,1.6,0,0,0,0\n")
    assert "Euler" in _bad(p)

    p = tmp_path / "bad.jsonl"
    T.write_tracking(rec60, p, "jsonl", metadata=False)
    jl = p.read_text().splitlines()
    p.write_text("\n".join(jl[:2] + [jl[2][:-7]] + jl[3:]) + "\n")
    assert "line 3" in _bad(p) and "invalid JSON" in _bad(p)
    p.write_text("\n".join(s.replace('"right"', '"foot"') for s in jl) + "\n")
    msg = _bad(p)
    assert "line 1" in msg and "no right device" in msg
    p.write_text("\n".join(jl[:5] + [jl[5].replace('"position": [', '"position": ["x", ')] + jl[6:]) + "\n")
    assert "line 6" in _bad(p) and "head.position" in _bad(p)

    p = tmp_path / "cut.bvh"
    T.write_tracking(rec60, p, "bvh", convention="openxr", units="cm")
    bl = p.read_text().splitlines()
    p.write_text("\n".join(bl[:-30]) + "\n")
    assert "truncated" in _bad(p)
    p.write_text("\n".join(bl[:12]) + "\n")
    assert "truncated" in _bad(p) or "end of hierarchy" in _bad(p)

    with pytest.raises(T.TrackingFormatError, match="file not found"):
        T.load_tracking(tmp_path / "missing.csv")


def test_variable_rate_gaps_frozen_and_duplicates(tmp_path):
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(1 / 110, 1 / 70, 300))
    t = t[t < 3.2] + 5.0  # logger clock starts at 5 s
    joints = synth_joints(t)
    poses = {}
    c, k = T.convention_basis("unity")
    for d, m in zip(tf.DEVICES, joints):
        r = c.T @ m[:, :3, :3] @ k.T
        poses[d] = [(m[:, :3, 3] @ c) * 100.0, matrix_to_quat(r)]
    gap = (t > 6.0) & (t < 6.5)
    poses["left"][0][gap] = np.nan  # lost tracking: NaN rows
    poses["left"][1][gap] = np.nan
    late = t < 5.4  # right controller found only after 0.4 s
    poses["right"][0][late] = np.nan
    frozen = (t > 7.0) & (t < 7.4)  # right controller repeats its last pose
    i0 = np.argmax(frozen) - 1
    poses["right"][0][frozen] = poses["right"][0][i0]
    poses["right"][1][frozen] = poses["right"][1][i0]
    tt = t.copy()
    tt[40] = tt[39]  # duplicate timestamp (keeps the later sample)
    tt[[60, 61]] = tt[[61, 60]]  # one out-of-order pair
    path = tmp_path / "var.csv"
    tf.write_csv_wide(str(path), tt, {d: tuple(v) for d, v in poses.items()}, style="camel")
    back = T.load_tracking(path, convention="unity", units="cm", fps=60.0, max_gap_s=0.25)
    assert back.fps == 60.0
    assert np.allclose(np.diff(back.times), 1 / 60.0)
    assert math.isclose(back.info["time_origin_s"], t[~late][0])
    w = " | ".join(back.warnings)
    assert "right: no valid tracking during the first 0.3" in w and "the result starts there" in w
    assert "left: no valid tracking for 0." in w and "file time 5.9" in w
    assert "right: no valid tracking for 0." in w and "frozen" in w
    assert "duplicate timestamps" in w and "backwards" in w
    gap_msgs = [s for s in back.warnings if "no valid tracking for" in s]
    assert len(gap_msgs) == 2
    # away from the gaps the resampled motion is the true motion at the grid times
    grid = back.times + back.info["time_origin_s"]
    truth = T.tracking_from_matrices(grid, *synth_joints(grid))
    good = ~(((grid > 5.95) & (grid < 6.55)) | ((grid > 6.95) & (grid < 7.45)))
    for i in (39, 40, 60, 61):  # the corrupted timestamps move those poses by up to one interval
        good &= np.abs(grid - t[i]) > 0.03
    for d in tf.DEVICES:
        err = np.abs(back.device(d)[good, :3, 3] - truth.device(d)[good, :3, 3]).max()
        assert err < 2e-3, (d, err)
    assert np.isfinite(back.left).all()


def test_matrices_with_scale_and_missing_samples():
    t = np.arange(120) / 50.0
    h, l, r = synth_joints(t)
    hs = h.copy()
    hs[:, :3, :3] *= 1.5  # an object scaled in the scene
    ln = l.copy()
    ln[10:14] = np.nan
    tr = T.tracking_from_matrices(t, hs, ln, r)
    assert tr.fps == 50.0 and tr.num_frames == 120
    assert np.allclose(tr.head, h, atol=1e-9)
    assert any("scale" in w for w in tr.warnings)
    assert np.isfinite(tr.left).all() and np.abs(tr.left[10:14, :3, 3] - l[10:14, :3, 3]).max() < 5e-3


def test_calibrate_from_tpose_recovers_joints():
    t = np.arange(180) / 60.0
    joints = synth_joints(t, yaw0=1.0, tpose_frame=0)
    rng = np.random.default_rng(3)

    def rand_off(head: bool) -> np.ndarray:
        if head:  # HMD pitched on the face (the heading is taken from its forward axis)
            rot = OF._HEAD_AXES @ axis_rotation("x", 8.0)
        else:
            aa = torch.from_numpy(rng.normal(size=3))
            rot = R.axis_angle_to_matrix(aa).numpy()
        return OF._transform(rot, rng.normal(scale=0.06, size=3))

    true_off = [rand_off(True), rand_off(False), rand_off(False)]
    devices = [m @ np.linalg.inv(o) for m, o in zip(joints, true_off)]
    raw = T.tracking_from_matrices(t, *devices)
    # the calibration places the head joint head_offset from the HMD in the heading frame
    fwd = raw.head[0, :3, 1] * [1, 1, 0]
    fwd /= np.linalg.norm(fwd)
    heading = np.stack([np.cross(fwd, [0, 0, 1]), fwd, [0, 0, 1]], axis=1)
    head_offset = heading.T @ (joints[0][0, :3, 3] - raw.head[0, :3, 3])
    off = T.calibrate_from_tpose(raw, 0, head_offset=head_offset)
    assert not off.notes, off.notes
    cal = T.apply_offsets(raw, off)
    root = axis_rotation("z", math.degrees(1.0 + 0.0)) @ axis_rotation("x", 90.0)
    for d in tf.DEVICES:
        assert np.allclose(cal.device(d)[0, :3, :3], root, atol=1e-9)  # rest orientation at the T-pose
    truth = T.tracking_from_matrices(t, *joints)
    pe, re = _max_err(cal, truth)
    assert pe < 1e-9 and re < 1e-6
    # save/load as JSON and a warning for a frame that is not a T-pose
    off2 = T.Offsets.from_dict(json.loads(json.dumps(off.to_dict())))
    assert np.allclose(off2.left, off.left)
    assert T.calibrate_from_tpose(raw, 90, head_offset=head_offset).notes


def test_write_device_recording_quest_unity_72(tmp_path):
    t = np.arange(300) / 60.0
    joints = synth_joints(t)
    path = tmp_path / "sample_quest.csv"
    T.write_device_recording(*joints, path, "csv", convention="unity", rate_hz=72.0, offsets="quest")
    head = path.read_text().splitlines()
    assert head[0].startswith("# mmd-tracking:") and "offsets=quest" in head[0]
    dev = T.load_tracking(path, fps=None)  # raw device poses, 72 Hz, Unity axes
    assert dev.fps == 72.0 and dev.info["convention"] == "unity"
    assert any("offsets 'quest'" in w for w in dev.warnings)
    back = T.load_tracking(path, offsets="quest")
    truth = T.tracking_from_matrices(t, *joints)
    pe, re = _max_err(back, truth)
    assert pe < 1e-3 and re < 0.3, (pe, re)
    # the recorded HMD sits above the head joint (5 cm in the preset)
    dev60 = T.load_tracking(path)
    assert 0.03 < float(np.mean(dev60.head[:, 2, 3] - back.head[:, 2, 3])) < 0.07
