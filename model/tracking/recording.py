"""VR tracking (HMD + two controllers) -> world transforms of the SMPL head and wrist joints.

The entry points (load, write, build from matrices) over ``world`` (the ``Tracking`` type and the conventions'
bases), ``offsets`` (device -> joint offsets, presets, T-pose calibration) and ``screen`` (raw samples ->
``Tracking``: the bounds, repairs and detection below); callers import from here.

Pure Python + numpy: importing this module must work inside Blender without torch; only
``Tracking.to_sparse()`` (and ``calibrate_from_tpose`` without an explicit ``rest_layout``) import torch.

Frames and conventions
----------------------
Result world: AMASS/Blender, Z-up, right-handed, metres. Result orientation: the SMPL joint's own
frame, i.e. for a body in the SMPL rest pose every joint's global rotation equals the root orientation;
a body standing upright facing world -Y has root orientation Rx(+90 deg) (native Y-up -> world Z).

Device poses are first brought into the Blender world with *canonical device axes*
(+X right, +Y forward, +Z up for an HMD worn level, or a controller held pointing forward with its
ring/top up). ``T = [C R K, s C p]`` where C changes the world basis, K the device-local basis and s
the units:

==============  =================================================  =======================================
convention      world                                              device-local axes
==============  =================================================  =======================================
``blender``     Z-up, right-handed (= AMASS); identity             canonical (X right, Y forward, Z up)
``openxr``      Y-up, right-handed, -Z forward (= SteamVR/OpenVR,  X right, Y up, -Z forward
                WebXR, BVH); Blender = (x, -z, y)
``unity``       Y-up, left-handed, +Z forward; Blender = (x, z, y)  X right, Y up, +Z forward
``blender_xr``  Z-up (Blender scene)                               camera style: X right, Y up, -Z forward
                                                                   (Blender camera objects / VR viewer)
==============  =================================================  =======================================

Then the device -> joint offset: ``T_joint = T_device @ T_offset`` with ``T_offset`` the joint's pose
in the device frame (see ``offset_preset``). ``offsets="none"`` means the file already holds joint
poses (as our writers produce with ``offsets="none"``).

Auto-detection (each decision is recorded in ``Tracking.info`` and low-confidence ones in warnings;
the convention and device-offset detectors live in ``detect.py``)
-------------------------------------------------------------------------------------------------
- a metadata header written by our writers wins (``# mmd-tracking: convention=... units=...``);
- units: the median head-hand distance (about 0.55 m for a person holding controllers) picks m/cm/mm;
  this does not depend on where the origin is (floor or eye level); without hands, head height;
- up axis (Y or Z), "gravity": the head is consistently above the hands, its height is roughly
  constant (and 0.5-2.3 m when the origin is on the floor), and some HMD axis stays aligned with it;
- handedness (openxr vs unity for Y-up): a wrong handedness mirrors positions front to back while the
  HMD's facing stays, so walking forwards, the eyes turning in front of the neck and the hands in front
  of the head tell them apart. Auto cannot know handedness when the performer stands still with the
  hands at the sides and the head barely turns, nor for a Z-up left-handed source: then the format's
  default is used (CSV: unity, JSON/BVH: openxr) and a warning says so;
- device offsets (``offsets="auto"``): header, joint vs device poses, a calibration T-pose, device
  names, head-to-hand geometry (detect.choose_offsets);
- time units: the time column's name (``time_ms``), else the median sample interval
  (about 1/90 s) picks s/ms/us/ns; frame numbers (a ``frame`` column or no time column) use
  ``frame_rate`` (default ``fps``).

Bounds and repairs (before anything is allocated by time; each repair is a warning naming the file lines)
-----------------------------------------------------------------------------------------------------------
- corrupt samples (inf, |position| > 1e6 file units, |quaternion component| > 1e3) are dropped and
  interpolated, up to max(10, 5 %) of a device's samples; more refuse the file;
- a few samples whose time lies far (> 5 s and > 100 intervals) from all the others are dropped;
- the rest must span at most ``geom.resample.MAX_DURATION_S`` (10 h) at a median rate of 1-1000 Hz,
  else an error suggesting ``time_units=``;
- units: hands more than 5 m or less than 5 cm from the head (0.55 m is typical) with another unit fitting
  is an error naming it (``units='mm'``, ``--units mm``); merely unusual distances are a warning;
- single-sample glitches (a jump of > 1 m and straight back, faster than 20 m/s) are dropped.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from . import formats as tf
from ..mocap.bvh import write_bvh
from ..geom.rotations_np import matrix_to_quat, project_to_rotation
from ..errors import OptionError, TrackingFormatError
from .formats import DEVICES, RawDevice, RawRecording
from .world import (CONVENTIONS, UNITS, TIME_UNITS, FORMATS, convention_basis, Tracking,
                    resample_tracking)
from .offsets import (Offsets, OFFSET_PRESETS, apply_offsets, as_offsets, calibrate_from_tpose, invert_transform,
                      offset_preset, remove_offsets)
from .screen import from_raw

__all__ = [
    "Tracking", "TrackingFormatError", "Offsets", "CONVENTIONS", "OFFSET_PRESETS", "FORMATS",
    "load_tracking", "tracking_from_matrices", "write_tracking", "write_device_recording",
    "offset_preset", "calibrate_from_tpose", "apply_offsets", "remove_offsets", "resample_tracking",
    "convention_basis",
]


def _sniff_format(path: Path) -> str:
    ext = path.suffix.lower()
    if ext in (".csv", ".tsv", ".txt", ".tab"):
        return "csv"
    if ext in (".jsonl", ".ndjson", ".json"):
        return "jsonl"
    if ext == ".bvh":
        return "bvh"
    try:
        with open(path, "rb") as f:
            head = f.read(256).decode("utf-8", "ignore").lstrip("\ufeff \t\r\n")
    except OSError:
        return "csv"
    if head.upper().startswith("HIERARCHY"):
        return "bvh"
    if head.startswith(("{", "[")):
        return "jsonl"
    return "csv"


def _read_raw(path: str, fmt: str, mapping: Mapping[str, Any] | None, quat_order: str) -> RawRecording:
    p = Path(path)
    if not p.is_file():
        raise TrackingFormatError(path=path, message="file not found")
    if p.stat().st_size == 0:
        raise TrackingFormatError(path=path, message="file is empty")
    if fmt == "auto":
        fmt = _sniff_format(p)
    if mapping and fmt not in ("csv", "tsv", "csv_long"):
        raise OptionError(f"{path}: mapping= applies to CSV/TSV files only (this is {fmt})")
    if fmt in ("csv", "tsv", "csv_long"):
        return tf.read_csv(path, mapping)
    if fmt in ("jsonl", "json", "jsonl_openvr"):
        return tf.read_jsonl(path, quat_order)
    if fmt == "bvh":
        return tf.read_bvh(path)
    raise OptionError(f"fmt must be one of {FORMATS} or 'auto', got {fmt!r}")


def load_tracking(path: str | Path, *, fmt: str = "auto", convention: str = "auto", units: str = "auto",
                  time_units: str = "auto", offsets: str | Offsets | Mapping[str, Any] = "none",
                  mapping: Mapping[str, Any] | None = None, fps: float | None = 60.0, max_gap_s: float = 0.25,
                  quat_order: str = "auto", frame_rate: float | None = None) -> Tracking:
    """Read a VR tracking file into head/wrist joint transforms resampled to ``fps`` (None: source rate).

    fmt: auto/csv/tsv/csv_long/jsonl/jsonl_openvr/bvh; convention: auto/blender/openxr/unity/blender_xr;
    units: auto/m/cm/mm; time_units: auto/s/ms/us/ns/frames (frames count at ``frame_rate``, default
    ``fps``); offsets: preset name (none/quest/index), ``Offsets`` or its dict, or "auto" (detected: see
    model/tracking/detect.py; the choice, how and how sure are in ``info["offsets"]``, ``["offsets_how"]``,
    ``["offsets_confidence"]``, the matrices in ``["offsets_matrices"]``); mapping: explicit CSV
    columns ({"time": col, "head.pos.x": col, ..., "right.rot.w": col} or for the long layout
    {"device": col, "pos.x": col, ..., "device.head": "HMD"}), names or 0-based indices; quat_order:
    for JSON arrays, "xyzw" (default) or "wxyz". Gaps longer than ``max_gap_s`` are reported in
    ``warnings``. Raises TrackingFormatError (one line, naming file/line/field) for unreadable files.
    """
    path = str(path)
    # the raw recording is passed on, not kept here: from_raw lets it go once the samples are cleaned
    return from_raw(_read_raw(path, fmt, mapping, quat_order), convention=convention, units=units,
                     time_units=time_units, offsets=offsets, fps=fps, max_gap_s=max_gap_s, frame_rate=frame_rate)


def tracking_from_matrices(times: Sequence[float] | np.ndarray, head: np.ndarray, left: np.ndarray,
                           right: np.ndarray, *, convention: str = "blender", units: str = "m",
                           offsets: str | Offsets | Mapping[str, Any] = "none", fps: float | None = None,
                           max_gap_s: float = 0.25, source: str = "matrices") -> Tracking:
    """Tracking from (N, 4, 4) device world matrices (e.g. objects sampled by the Blender add-on).

    Scale in the matrices is removed (nearest rotation); NaN matrices are missing samples. With
    ``fps=None`` uniformly spaced input keeps its own rate and samples.
    """
    times = np.asarray(times, dtype=np.float64)
    devices = {}
    scale_dev = 0.0
    for d, m in zip(DEVICES, (head, left, right)):
        m = np.asarray(m, dtype=np.float64)
        if m.shape != (len(times), 4, 4):
            raise TrackingFormatError(f"{source}: {d} must be ({len(times)}, 4, 4), got {m.shape}")
        finite = np.isfinite(m).all(axis=(-1, -2))
        rot = np.tile(np.eye(3), (len(times), 1, 1))
        if finite.any():
            rot[finite], dev = project_to_rotation(m[finite, :3, :3])
            scale_dev = max(scale_dev, float(np.nanmax(dev)))
        quat = matrix_to_quat(rot)
        quat[~finite] = np.nan
        devices[d] = RawDevice(times.copy(), m[:, :3, 3].copy(), quat, finite.copy(), np.arange(len(times)))
    rec = RawRecording(path=source, fmt="matrices", devices=devices, time_key="time", time_units="s",
                       default_convention="blender")
    if scale_dev > 1e-4:
        rec.warnings.append(f"{source}: matrices contain scale (up to {scale_dev:.3g} away from 1); removed")
    return from_raw(rec, convention=convention, units=units, time_units="s", offsets=offsets, fps=fps,
                     max_gap_s=max_gap_s, frame_rate=None)


def write_tracking(tracking: Tracking, path: str | Path, fmt: str = "csv", *, convention: str = "openxr",
                   units: str = "m", time_units: str = "s", rate_hz: float | None = None,
                   offsets: str | Offsets | Mapping[str, Any] = "none", style: str | None = None,
                   quat_order: str = "xyzw", metadata: bool = True, time_offset: float = 0.0) -> None:
    """Write ``tracking`` as a device recording: inverse offsets, convention/units change, resampling.

    fmt: csv (wide; ``style`` one of tracking_formats.WIDE_STYLES), tsv, csv_long, jsonl (position +
    xyzw rotation), jsonl_openvr (3x4 mDeviceToAbsoluteTracking), bvh. ``metadata`` writes a header
    that ``load_tracking`` auto-detection trusts (CSV comment / first JSON line; BVH has none).
    ``time_offset`` (seconds) is added to every timestamp, e.g. to mimic a logger's clock.
    """
    path = str(path)
    if fmt not in FORMATS:
        raise OptionError(f"fmt must be one of {FORMATS}, got {fmt!r}")
    if units not in UNITS:
        raise OptionError(f"units must be one of {tuple(UNITS)}, got {units!r}")
    tr = resample_tracking(tracking, rate_hz) if rate_hz else tracking
    off = as_offsets(offsets)
    c, k = convention_basis(convention)
    poses = {}
    for d in DEVICES:
        m = tr.device(d) @ invert_transform(getattr(off, d))
        r = c.T @ m[:, :3, :3] @ k.T
        p = (m[:, :3, 3] @ c) / UNITS[units]
        poses[d] = (p, matrix_to_quat(r))
    t = tr.times + time_offset
    if time_units == "frames":
        t = np.round(t * tr.fps)
    elif time_units in TIME_UNITS:
        t = t / TIME_UNITS[time_units]
    else:
        raise OptionError(f"time_units must be one of {tuple(TIME_UNITS) + ('frames',)}, got {time_units!r}")
    meta = {"convention": convention, "units": units, "time_units": time_units, "offsets": off.name,
            "rate_hz": f"{tr.fps:g}"}
    if time_units == "frames":
        meta["frame_rate"] = f"{tr.fps:g}"
    meta_or_none = meta if metadata else None
    if fmt in ("csv", "tsv"):
        tname = {"frames": "frame", "ms": "time_ms", "us": "time_us", "ns": "time_ns"}.get(time_units)
        tf.write_csv_wide(path, t, poses, style=style or "snake", quat_order=quat_order,
                          delimiter="\t" if fmt == "tsv" else ",", meta=meta_or_none,
                          time_name=tname if tname and (style or "snake") == "snake" else None)
    elif fmt == "csv_long":
        tf.write_csv_long(path, t, poses, meta=meta_or_none)
    elif fmt in ("jsonl", "jsonl_openvr"):
        tf.write_jsonl(path, t, poses, style="openvr" if fmt == "jsonl_openvr" else "pose", meta=meta_or_none)
    else:
        if time_units != "s":
            raise OptionError("BVH stores a frame time in seconds: use time_units='s'")
        write_bvh(path, tf.devices_bvh(tr.fps, poses, units=units, source=path), precision=9)


def write_device_recording(joints_head: np.ndarray, joints_left: np.ndarray, joints_right: np.ndarray,
                           path: str | Path, fmt: str = "csv", *, convention: str = "unity",
                           rate_hz: float = 72.0, offsets: str | Offsets | Mapping[str, Any] = "quest",
                           units: str = "m", fps: float = 60.0, **kwargs: Any) -> None:
    """What the devices would have recorded for SMPL joint transforms (N, 4, 4) in the Blender world at
    ``fps``: inverse offsets, convention change, resampling to ``rate_hz``. kwargs go to write_tracking."""
    n = len(joints_head)
    tr = Tracking(times=np.arange(n) / fps, head=joints_head, left=joints_left, right=joints_right, fps=fps,
                  source="joints")
    write_tracking(tr, path, fmt, convention=convention, units=units, rate_hz=rate_hz, offsets=offsets, **kwargs)
