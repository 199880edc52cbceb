"""VR tracking (HMD + two controllers) -> world transforms of the SMPL head and wrist joints.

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

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from . import detect
from . import formats as tf
from ..mocap.bvh import write_bvh
from ..geom.frames import OPENXR_TO_BLENDER, UNITY_TO_BLENDER, Y_UP_TO_Z_UP
from ..geom.resample import check_duration, check_rate, output_times, sample_tracks
from ..geom.rotations_np import axis_rotation, matrix_to_quat, project_to_rotation, quat_to_matrix
from ..errors import OptionError, TrackingFormatError
from .formats import DEVICES, RawDevice, RawRecording

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = [
    "Tracking", "TrackingFormatError", "Offsets", "CONVENTIONS", "OFFSET_PRESETS", "FORMATS",
    "load_tracking", "tracking_from_matrices", "write_tracking", "write_device_recording",
    "offset_preset", "calibrate_from_tpose", "apply_offsets", "remove_offsets", "resample_tracking",
    "convention_basis",
]

CONVENTIONS: tuple[str, ...] = ("blender", "openxr", "unity", "blender_xr")
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
FORMATS: tuple[str, ...] = ("csv", "tsv", "csv_long", "jsonl", "jsonl_openvr", "bvh")

# resampled grids take a time within this many frames past the last sample as still inside
_GRID_TOL_FRAMES = 1e-3


def convention_basis(convention: str) -> tuple[np.ndarray, np.ndarray]:
    """(C, K) with R_blender = C @ R_file @ K and p_blender = C @ p_file (see module docstring)."""
    eye = np.eye(3)
    if convention == "blender":
        return eye, eye
    if convention == "openxr":
        return OPENXR_TO_BLENDER, OPENXR_TO_BLENDER.T
    if convention == "unity":
        return UNITY_TO_BLENDER, UNITY_TO_BLENDER.T
    if convention == "blender_xr":  # camera-style device axes: the OpenXR turn, applied to the device only
        return eye, OPENXR_TO_BLENDER.T
    raise OptionError(f"convention must be one of {CONVENTIONS} or 'auto', got {convention!r}")


# --------------------------------------------------------------------------------------------------
# offsets
# --------------------------------------------------------------------------------------------------

@dataclass
class Offsets:
    """Per-device joint pose in the device frame (canonical device axes, metres): T_joint = T_dev @ T_off."""

    head: np.ndarray
    left: np.ndarray
    right: np.ndarray
    name: str = "custom"
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        for d in DEVICES:
            m = np.asarray(getattr(self, d), dtype=np.float64)
            if m.shape != (4, 4):
                raise OptionError(f"offset {d} must be a 4x4 matrix, got shape {m.shape}")
            setattr(self, d, m)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (for saving a calibration next to a recording)."""
        return {"name": self.name, "notes": list(self.notes), **{d: getattr(self, d).tolist() for d in DEVICES}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Offsets":
        """Inverse of ``to_dict``."""
        return cls(*(np.asarray(d[k], dtype=np.float64) for k in DEVICES), name=str(d.get("name", "custom")),
                   notes=list(d.get("notes", [])))


def _transform(rot: np.ndarray, t: Sequence[float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t
    return m


# SMPL head-joint axes in canonical HMD axes: joint X (subject's left) = -X, joint Y (up) = +Z,
# joint Z (forward) = +Y; i.e. Rz(180) @ Rx(90).
_HEAD_AXES = np.array([[-1.0, 0, 0], [0, 0, 1], [0, 1, 0]])


def _hand_offset(side: str, pitch_deg: float, back: float, down: float, lateral: float) -> np.ndarray:
    """Wrist pose in a controller frame pitched up by ``pitch_deg`` from the forearm-aligned frame.

    Forearm-aligned frame N: X right, Y along the forearm (distal), Z up, palm facing the midline,
    thumb up (how a controller is held). In N the SMPL left wrist axes are Rz(+90) (joint X = distal,
    Y = lateral, Z = up), the right wrist Rz(-90) (joint X = proximal, Y = lateral). The wrist sits
    ``back`` m behind, ``down`` m below and ``lateral`` m to the outside of the device origin.
    """
    s = 1.0 if side == "left" else -1.0
    tilt = axis_rotation("x", -pitch_deg)
    rot = tilt @ axis_rotation("z", 90.0 * s)
    t = tilt @ np.array([-lateral * s, -back, -down])
    return _transform(rot, t)


_HEAD_T = (0.0, -0.07, -0.05)  # head joint 7 cm behind and 5 cm below the eye centre (HMD pose)

OFFSET_PRESETS: dict[str, str] = {
    "none": "identity: the file holds the joint poses themselves",
    "quest": "Meta Quest HMD eye-centre pose + controller grip pose (OpenXR/Unity devicePose); "
             "head joint (0, -0.07, -0.05) m in HMD axes; grip frame pitched 45 deg up from the forearm, "
             "wrist 8 cm behind, 1 cm below, 2 cm lateral of the grip",
    "index": "Valve Index / HTC Vive HMD pose + raw OpenVR controller pose (mDeviceToAbsoluteTracking); "
             "head joint (0, -0.07, -0.05) m in HMD axes; raw frame along the forearm, wrist 12 cm behind, "
             "4 cm below, 2 cm lateral of the controller origin",
}


def offset_preset(name: str) -> Offsets:
    """Nominal device -> joint offsets (anthropometric estimates, not measurements; see OFFSET_PRESETS).

    Translations are in canonical device axes (X right, Y forward, Z up), metres. For accurate results
    calibrate per user with ``calibrate_from_tpose``.
    """
    if name == "none":
        return Offsets(np.eye(4), np.eye(4), np.eye(4), name="none")
    if name == "quest":
        return Offsets(_transform(_HEAD_AXES, _HEAD_T), _hand_offset("left", 45.0, 0.08, 0.01, 0.02),
                       _hand_offset("right", 45.0, 0.08, 0.01, 0.02), name="quest")
    if name in ("index", "vive"):
        return Offsets(_transform(_HEAD_AXES, _HEAD_T), _hand_offset("left", 0.0, 0.12, 0.04, 0.02),
                       _hand_offset("right", 0.0, 0.12, 0.04, 0.02), name="index")
    raise OptionError(f"offsets must be one of {tuple(OFFSET_PRESETS)}, an Offsets or a dict, got {name!r}")


def _as_offsets(offsets: str | Offsets | Mapping[str, Any]) -> Offsets:
    if isinstance(offsets, Offsets):
        return offsets
    if isinstance(offsets, str):
        return offset_preset(offsets)
    return Offsets.from_dict(offsets)


def _inv(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


# --------------------------------------------------------------------------------------------------
# Tracking
# --------------------------------------------------------------------------------------------------

@dataclass
class Tracking:
    """Head and wrist joint world transforms (Blender world, Z-up, metres), uniformly sampled.

    times: (N,) seconds from the first frame; head/left/right: (N, 4, 4) float64 with SMPL joint
    orientations (see module docstring). ``info`` records what was detected/assumed while loading.
    """

    times: np.ndarray
    head: np.ndarray
    left: np.ndarray
    right: np.ndarray
    fps: float
    source: str = ""
    warnings: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        n = self.times.shape[0]
        for d in DEVICES:
            m = np.asarray(getattr(self, d), dtype=np.float64)
            if m.shape != (n, 4, 4):
                raise TrackingFormatError(f"{self.source or 'tracking'}: {d} must be ({n}, 4, 4), got {m.shape}")
            setattr(self, d, m)
        if self.fps <= 0:
            raise TrackingFormatError(f"{self.source or 'tracking'}: fps must be positive, got {self.fps}")

    @property
    def num_frames(self) -> int:
        return int(self.times.shape[0])

    def device(self, name: str) -> np.ndarray:
        """(N, 4, 4) transforms of ``head``, ``left`` or ``right``."""
        return getattr(self, name)

    def to_sparse(self, dtype: "torch.dtype | None" = None) -> "torch.Tensor":
        """(N, 54) MMD/AGRoL sparse input via model.features.sparse_from_globals (imports torch)."""
        import torch

        from ..body.features import sparse_from_globals

        mats = np.stack([self.head, self.left, self.right], axis=1)  # (N, 3, 4, 4)
        g_rot = torch.from_numpy(np.ascontiguousarray(mats[:, :, :3, :3]))
        g_pos = torch.from_numpy(np.ascontiguousarray(mats[:, :, :3, 3]))
        return sparse_from_globals(g_rot, g_pos).to(dtype or torch.float32)


def apply_offsets(tracking: Tracking, offsets: str | Offsets | Mapping[str, Any]) -> Tracking:
    """Right-multiply each device's transforms by its offset (device poses -> joint poses)."""
    off = _as_offsets(offsets)
    return replace(tracking, head=tracking.head @ off.head, left=tracking.left @ off.left,
                   right=tracking.right @ off.right, warnings=list(tracking.warnings),
                   info={**tracking.info, "offsets": off.name})


def remove_offsets(tracking: Tracking, offsets: str | Offsets | Mapping[str, Any] | None = None) -> Tracking:
    """Joint poses back to device poses: the inverse of ``apply_offsets`` (default: the offsets the
    tracking was loaded with, ``info["offsets_matrices"]``, e.g. after offsets="auto")."""
    if offsets is None:
        if "offsets_matrices" not in tracking.info:
            raise OptionError(f"{tracking.source or 'tracking'}: no offsets recorded; pass them")
        offsets = tracking.info["offsets_matrices"]
    off = _as_offsets(offsets)
    return replace(tracking, head=tracking.head @ _inv(off.head), left=tracking.left @ _inv(off.left),
                   right=tracking.right @ _inv(off.right), warnings=list(tracking.warnings),
                   info={**tracking.info, "offsets": "none"})


def _to_matrix(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    out = np.zeros(pos.shape[:-1] + (4, 4))
    out[..., :3, :3] = quat_to_matrix(quat)
    out[..., :3, 3] = pos
    out[..., 3, 3] = 1.0
    return out


def resample_tracking(tracking: Tracking, fps: float) -> Tracking:
    """Resample to ``fps`` (linear positions, slerp rotations) over the same time span."""
    if abs(fps - tracking.fps) < 1e-9:
        return tracking
    grid = output_times(0.0, float(tracking.times[-1]), fps, tol=_GRID_TOL_FRAMES / fps)
    out = {}
    for d in DEVICES:
        m = tracking.device(d)
        q, p = sample_tracks(tracking.times, grid, matrix_to_quat(m[:, :3, :3]), m[:, :3, 3])
        out[d] = _to_matrix(p, q)
    return replace(tracking, times=grid, fps=float(fps), warnings=list(tracking.warnings), info=dict(tracking.info), **out)


# --------------------------------------------------------------------------------------------------
# sample cleaning, detection and assembly
# --------------------------------------------------------------------------------------------------

@dataclass
class _Clean:
    """The usable samples of one device, sorted by time (seconds), still in file axes/units."""

    t: np.ndarray
    pos: np.ndarray
    quat: np.ndarray  # wxyz normalised
    lines: np.ndarray


def _clean_device(path: str, name: str, dev: RawDevice, tscale: float, warnings: list[str],
                  logger: bool = True, origin: float = 0.0, drop: np.ndarray | None = None) -> _Clean:
    """Valid samples of one device, sorted, deduplicated; ``logger`` data also loses zeroed and
    frozen samples (what loggers write when tracking is lost; scene objects may rest at the origin).
    ``drop``: samples already refused by ``_screen_samples`` (reported there)."""
    drop = np.zeros(len(dev.times), dtype=bool) if drop is None else drop
    with np.errstate(over="ignore", invalid="ignore"):
        t = (dev.times - origin) * tscale
        pos, quat = dev.pos, dev.quat
        norm = np.linalg.norm(quat, axis=-1)
    ok = (dev.valid & ~drop & np.isfinite(t) & np.isfinite(pos).all(-1) & np.isfinite(quat).all(-1)
          & (norm > 1e-6))
    zeroed = ok & (np.abs(pos).max(-1) == 0) & ((np.abs(quat[:, 1:]).max(-1) == 0)) & logger
    if zeroed.any():
        warnings.append(f"{name}: {int(zeroed.sum())} samples with zero position and identity/zero rotation "
                        "treated as lost tracking")
        ok &= ~zeroed
    missing = ~ok & ~drop
    nbad = int(missing.sum())
    if not ok.any():
        raise TrackingFormatError(path=path, message=f"no valid samples for {name} (all {len(t)} are missing, NaN or flagged invalid)")
    if nbad:
        warnings.append(f"{name}: {nbad} of {len(t)} samples missing/NaN/invalid ({_line_list(dev.lines[missing])})")
    idx = np.nonzero(ok)[0]
    nn = norm[idx]
    if np.median(np.abs(nn - 1.0)) > 0.01:
        warnings.append(f"{name}: quaternions are not unit length (median norm {np.median(nn):.3g}); normalised")
    back = int((np.diff(t[idx]) < 0).sum())
    if back:
        warnings.append(f"{name}: {back} timestamps go backwards; samples sorted by time")
    idx = idx[np.argsort(t[idx], kind="stable")]
    ts = t[idx]
    # equal timestamps: keep the last sample written for that time
    last = np.ones(len(idx), dtype=bool)
    last[:-1] = ts[1:] != ts[:-1]
    if (~last).any():
        warnings.append(f"{name}: {int((~last).sum())} duplicate timestamps; kept the last sample of each")
        idx = idx[last]
    # frozen samples: an exact repeat of the previous pose carries no new tracking (lost / stale pose)
    p, q = pos[idx], quat[idx] / norm[idx, None]
    same = np.zeros(len(idx), dtype=bool)
    same[1:] = (p[1:] == p[:-1]).all(-1) & (q[1:] == q[:-1]).all(-1)
    if logger and same.any():
        warnings.append(f"{name}: {int(same.sum())} samples repeat the previous pose exactly (frozen tracking); "
                        "dropped and interpolated")
        keep = ~same  # the repeats are stale copies: only the first of a run is a measurement
        idx, p, q = idx[keep], p[keep], q[keep]
    if len(idx) < 2:
        raise TrackingFormatError(path=path, message=f"fewer than 2 valid samples for {name} (found {len(idx)})")
    return _Clean(t[idx], p, q, dev.lines[idx])


# What no tracker writes (file units: 1e6 is 1 km in mm): such a sample is corrupt, not lost tracking.
_POS_LIMIT = 1e6
_QUAT_LIMIT = 1e3
_CORRUPT_MAX = (10, 0.05)  # refuse a file with more corrupt samples than max(10, 5 %) of a device's
_OUTLIER_GAP_S = 5.0  # a time this far (and 100 intervals) from the rest of the samples may be an outlier


def _line_list(lines: np.ndarray, n: int = 6) -> str:
    """'line 12' or 'lines 12, 40-45, 50, ... (+3 more)' for file line numbers."""
    ls = np.unique(np.asarray(lines, dtype=np.int64))
    if len(ls) == 0:
        return "no lines"
    if len(ls) == 1:
        return f"line {ls[0]}"
    breaks = np.nonzero(np.diff(ls) != 1)[0]
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(ls) - 1]])
    parts = [f"{ls[a]}" if a == b else f"{ls[a]}-{ls[b]}" for a, b in zip(starts[:n], ends[:n])]
    more = f", ... (+{len(starts) - n} more)" if len(starts) > n else ""
    return "lines " + ", ".join(parts) + more


def _time_outliers(t: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Samples whose time lies far from the rest (a small cluster beyond a huge gap): one bad timestamp
    must not stretch a 2 s take to 10 hours. Returns a mask over ``t`` (seconds)."""
    out = np.zeros(len(t), dtype=bool)
    idx = np.nonzero(usable & np.isfinite(t))[0]
    if len(idx) < 3:
        return out
    order = idx[np.argsort(t[idx], kind="stable")]
    dt = np.diff(t[order])
    steps = dt[dt > 0]
    if not len(steps):
        return out
    cuts = np.nonzero(dt > max(_OUTLIER_GAP_S, 100 * float(np.median(steps))))[0]
    if not len(cuts):
        return out
    bounds = np.concatenate([[0], cuts + 1, [len(order)]])
    sizes = np.diff(bounds)
    for a, b, size in zip(bounds[:-1], bounds[1:], sizes):
        if size < sizes.max() and size <= max(4, 0.002 * len(order)):  # a few rows, not a second session
            out[order[a:b]] = True
    return out


def _screen_samples(rec: RawRecording, tscale: float, warnings: list[str]) -> dict[str, np.ndarray]:
    """Per device, the samples to drop before anything else looks at the data: corrupt values (inf, out of
    range) and timestamps far outside the rest of the recording. A few are dropped and interpolated with
    a warning naming their lines (one warning for devices that share the rows); many refuse the file."""
    drop, notes = {}, {}
    for d in DEVICES:
        dev = rec.devices[d]
        with np.errstate(over="ignore", invalid="ignore"):
            t = dev.times * tscale
            corrupt = dev.valid & (np.isinf(t) | np.isinf(dev.pos).any(-1) | (np.abs(dev.pos) > _POS_LIMIT).any(-1)
                                   | np.isinf(dev.quat).any(-1) | (np.abs(dev.quat) > _QUAT_LIMIT).any(-1))
        n, nc = len(t), int(corrupt.sum())
        if nc > max(_CORRUPT_MAX[0], _CORRUPT_MAX[1] * n):
            raise TrackingFormatError(f"{d}: {nc} of {n} samples hold impossible values (inf, |position| > "
                                      f"{_POS_LIMIT:g} or |quaternion component| > {_QUAT_LIMIT:g}), "
                                      f"{_line_list(dev.lines[corrupt])}; not a usable recording", path=rec.path)
        usable = dev.valid & ~corrupt & np.isfinite(dev.pos).all(-1) & np.isfinite(dev.quat).all(-1)
        late = _time_outliers(t, usable)
        for kind, mask in (("corrupt", corrupt), ("outlier", late)):
            if mask.any():
                key = (kind, dev.lines[mask].tobytes())
                notes.setdefault(key, ([], dev.lines[mask], t, mask))[0].append(d)
        drop[d] = corrupt | late
    for (kind, _), (devs, lines, t, mask) in notes.items():
        who = ", ".join(devs)
        if kind == "corrupt":
            warnings.append(f"{who}: {len(lines)} sample(s) with impossible values (inf, |position| > "
                            f"{_POS_LIMIT:g} or |quaternion component| > {_QUAT_LIMIT:g}) dropped and interpolated "
                            f"({_line_list(lines)})")
        else:
            rest = t[~mask & np.isfinite(t)]
            span = f"; the other samples span {rest.min():.6g}-{rest.max():.6g} s" if len(rest) else ""
            warnings.append(f"{who}: {len(lines)} sample(s) with a time far outside the recording dropped "
                            f"({_line_list(lines)}: t = {', '.join(f'{v:.6g}' for v in t[mask][:3])} s{span})")
    return drop


def _meta_number(rec: RawRecording, key: str) -> float | None:
    """A number from our writers' metadata header (TrackingFormatError naming it when it is not one)."""
    v = rec.meta.get(key)
    if not v:
        return None
    try:
        return float(v)
    except ValueError:
        raise TrackingFormatError(f"{key}={v[:40]!r} in the '# mmd-tracking:' header is not a number",
                                  path=rec.path) from None


_DETECT_MAX = 36_000  # samples per device the detectors look at (10 min at 60 Hz): longer files are thinned


def _for_detection(cleaned: dict[str, _Clean]) -> dict[str, _Clean]:
    """Every k-th sample of long recordings for the convention / offset detectors (their statistics do not
    need an hour of samples, and their temporaries would dominate memory); short ones unchanged."""
    step = -(-max(len(cl.t) for cl in cleaned.values()) // _DETECT_MAX)
    if step <= 1:
        return cleaned
    return {d: _Clean(cl.t[::step].copy(), cl.pos[::step].copy(), cl.quat[::step].copy(), cl.lines[::step].copy())
            for d, cl in cleaned.items()}  # copies: views would keep the full arrays alive


def _time_origin(rec: RawRecording, drop: dict[str, np.ndarray]) -> float:
    firsts = []
    for d in DEVICES:
        t = rec.devices[d].times[~drop[d]]
        t = t[np.isfinite(t)]
        if len(t):
            firsts.append(float(t.min()))
    return min(firsts) if firsts else 0.0


def _check_span(path: str, cleaned: dict[str, _Clean], time_units: str, how: str) -> None:
    """Bounds before anything is allocated by time: a plausible sample rate and at most MAX_DURATION_S."""
    hint = (f"are the times really in {time_units} ({how})? pass time_units= (mmd_convert --time-units)"
            if time_units != "frames" else f"is the frame rate right ({how})? pass frame_rate=")
    first = min(float(cleaned[d].t[0]) for d in DEVICES)
    last = max(float(cleaned[d].t[-1]) for d in DEVICES)
    check_duration(last - first, "the recording", error=TrackingFormatError, hint=hint, path=path)
    ch = cleaned["head"]
    steps = np.diff(ch.t)
    med = float(np.median(steps)) if len(steps) else 0.0
    if med > 0:
        try:
            check_rate(1.0 / med, f"the head's median sample interval of {med:.6g} s", error=TrackingFormatError,
                       path=path)
        except TrackingFormatError as e:
            raise TrackingFormatError(f"{str(e).split(': ', 1)[1]}; {hint}", path=path) from None


def _check_units(rec: RawRecording, cleaned: dict[str, _Clean], units: str, how: str, scale: float,
                 warnings: list[str]) -> None:
    """Positions in the wrong units give a giant or a doll: the hands are about 0.55 m from the head of a
    person holding controllers. Far off (beyond 0.05-5 m) with another unit fitting is an error naming the
    fix; merely unusual (outside 0.15-1.5 m) is a warning. Scene matrices only ever warn."""
    ch = cleaned["head"]
    hands = [np.linalg.norm(_nearest(cleaned[d].t, cleaned[d].pos, ch.t) - ch.pos, axis=-1) for d in ("left", "right")]
    d = float(np.median(np.concatenate(hands))) * scale
    if not d > 0 or 0.15 <= d <= 1.5:
        return
    best = min(UNITS, key=lambda u: abs(math.log(d / scale * UNITS[u] / 0.55)))
    msg = (f"with units {units!r} ({how}) the hands are a median {d:.3g} m from the head (a person holding "
           "controllers: about 0.55 m)")
    fix = f"; the positions look like {best}: pass units='{best}' (mmd_convert --units {best})" if best != units else ""
    if (d > 5.0 or d < 0.05) and fix and rec.fmt != "matrices":
        raise TrackingFormatError(msg + fix, path=rec.path)
    warnings.append(msg + (fix or "; check the recording"))


def _drop_spikes(path: str, name: str, cl: _Clean, scale: float, warnings: list[str]) -> _Clean:
    """Single samples that jump more than 1 m away and straight back (faster than 20 m/s both ways): a
    glitch, not a movement. Dropped (interpolated) with a warning naming the lines."""
    if len(cl.t) < 3:
        return cl
    p = cl.pos * scale
    a = np.linalg.norm(p[1:-1] - p[:-2], axis=-1)
    b = np.linalg.norm(p[2:] - p[1:-1], axis=-1)
    c = np.linalg.norm(p[2:] - p[:-2], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        fast = (a / (cl.t[1:-1] - cl.t[:-2]) > 20.0) & (b / (cl.t[2:] - cl.t[1:-1]) > 20.0)
    spike = (a > 1.0) & (b > 1.0) & (c < 0.25 * np.minimum(a, b)) & fast
    if not spike.any():
        return cl
    keep = np.ones(len(cl.t), dtype=bool)
    keep[1:-1] = ~spike
    warnings.append(f"{name}: {int(spike.sum())} sample(s) jump more than 1 m away and straight back (a glitch); "
                    f"dropped and interpolated ({_line_list(cl.lines[~keep])})")
    return _Clean(cl.t[keep], cl.pos[keep], cl.quat[keep], cl.lines[keep])


def _nearest(t_src: np.ndarray, vals: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(t_src, t_query), 1, len(t_src) - 1)
    left_closer = (t_query - t_src[i - 1]) < (t_src[i] - t_query)
    return vals[np.where(left_closer, i - 1, i)]


def _detect_time_units(rec: RawRecording, requested: str) -> tuple[str, str]:
    if requested != "auto":
        return requested, "given"
    if rec.meta.get("time_units") in tuple(TIME_UNITS) + ("frames",):
        return rec.meta["time_units"], "file header"
    if rec.time_units:
        return rec.time_units, f"{rec.fmt} format / column name {rec.time_key!r}" if rec.time_key else rec.fmt
    if not rec.time_key:
        return "frames", "no time column: sample index"
    t = rec.devices["head"].times
    t = t[np.isfinite(t)]
    d = np.diff(np.unique(t))
    if len(d) == 0:
        return "s", "assumed"
    dt = float(np.median(d))
    best = min(TIME_UNITS, key=lambda u: abs(math.log10(dt * TIME_UNITS[u] / 0.015)))
    return best, f"median interval {dt:g} -> {dt * TIME_UNITS[best] * 1e3:.3g} ms"


def _detect_units(hp: np.ndarray, lp: np.ndarray | None, rp: np.ndarray | None) -> tuple[str, str]:
    if lp is not None and rp is not None:
        d = float(np.median(np.concatenate([np.linalg.norm(lp - hp, axis=-1), np.linalg.norm(rp - hp, axis=-1)])))
        if d > 0:
            best = min(UNITS, key=lambda u: abs(math.log(d * UNITS[u] / 0.55)))
            return best, f"median head-hand distance {d:.4g} {best}"
    h = float(np.median(np.linalg.norm(hp, axis=-1)))
    if h > 0:
        best = min(UNITS, key=lambda u: abs(math.log(h * UNITS[u] / 1.5)))
        return best, f"median head distance from origin {h:.4g} {best} (no hands)"
    return "m", "assumed"


def _auto_offsets(rec: RawRecording, cleaned: dict[str, _Clean], convention: str, scale: float,
                  info: dict[str, Any], warnings: list[str]) -> Offsets:
    """offsets="auto": the file header, joint vs device poses, a calibration T-pose, device names,
    head-to-hand geometry, in that order (detect.choose_offsets); the choice goes into ``info``."""
    c, k = convention_basis(convention)
    ch = cleaned["head"]
    mats = {}
    for d in DEVICES:
        cl = cleaned[d]
        q = cl.quat if d == "head" else _nearest(cl.t, cl.quat, ch.t)
        p = cl.pos if d == "head" else _nearest(cl.t, cl.pos, ch.t)
        m = np.zeros((len(ch.t), 4, 4))
        m[:, :3, :3] = c @ quat_to_matrix(q) @ k
        m[:, :3, 3] = (p * scale) @ c.T
        m[:, 3, 3] = 1.0
        mats[d] = m
    rate = float(1.0 / np.median(np.diff(ch.t))) if len(ch.t) > 1 else 60.0
    header = rec.meta.get("offsets") if rec.meta.get("offsets") in OFFSET_PRESETS else None
    presets = {name: tuple(getattr(offset_preset(name), d) for d in DEVICES) for name in ("none", "quest", "index")}
    choice = detect.choose_offsets(mats["head"], mats["left"], mats["right"], rate, presets, header=header,
                                   hint=detect.name_hint(rec.path, rec.fmt))
    if choice.value == "tpose":
        raw = Tracking(times=ch.t - ch.t[0], fps=rate, source=rec.path, **mats)
        off = calibrate_from_tpose(raw, int(choice.frame), rest_layout=detect.REST_SPARSE)
        warnings.extend(off.notes)
        info["tpose_t"] = float(ch.t[int(choice.frame)])
    else:
        off = offset_preset(choice.value)
    info.update({"offsets_how": choice.how, "offsets_confidence": choice.confidence,
                 "offsets_matrices": off.to_dict()})
    if choice.confidence < 0.7:
        warnings.append(f"device offsets guessed as {off.name!r} with low confidence {choice.confidence:.2f} "
                        f"({choice.how}); pass offsets= (none, quest, index) to be sure")
    return off


_CHUNK = 1 << 12  # samples per step of the joint conversion and the resampling (bounds the temporaries)


def _joint_track(cl: _Clean, c: np.ndarray, k: np.ndarray, scale: float, offset: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions (n, 3) and wxyz quaternions (n, 4) in the Blender world of one device's samples."""
    n = len(cl.t)
    p, q = np.empty((n, 3)), np.empty((n, 4))
    for a in range(0, n, _CHUNK):
        b = min(n, a + _CHUNK)
        m = np.zeros((b - a, 4, 4))
        m[:, :3, :3] = c @ quat_to_matrix(cl.quat[a:b]) @ k
        m[:, :3, 3] = (cl.pos[a:b] * scale) @ c.T
        m[:, 3, 3] = 1.0
        m = m @ offset
        p[a:b], q[a:b] = m[:, :3, 3], matrix_to_quat(m[:, :3, :3])
    return p, q


def _assemble(path: str, cleaned: dict[str, _Clean], convention: str, scale: float, offsets: Offsets,
              fps: float | None, max_gap_s: float, warnings: list[str], info: dict[str, Any],
              file_t0: float = 0.0, consume: bool = False) -> Tracking:
    """Convert to Blender/joint poses, report gaps, resample on a common uniform grid.

    One device at a time and in chunks of ``_CHUNK`` samples, so that besides the cleaned samples and the
    result only a chunk's temporaries are alive (hour-long files); ``consume`` also empties ``cleaned``
    device by device as each is done (the caller has no further use for it)."""
    times = {d: cleaned[d].t for d in DEVICES}
    t0 = max(times[d][0] for d in DEVICES)
    t1 = min(times[d][-1] for d in DEVICES)
    if t1 <= t0:
        raise TrackingFormatError(path=path, message="the three devices are never tracked at the same time "
                      f"(head {times['head'][0]:.3f}-{times['head'][-1]:.3f} s, "
                      f"left {times['left'][0]:.3f}-{times['left'][-1]:.3f} s, "
                      f"right {times['right'][0]:.3f}-{times['right'][-1]:.3f} s)")
    if fps is None:
        dts = np.concatenate([np.diff(times[d]) for d in DEVICES])
        fps = float(1.0 / np.median(dts))
        fps = float(round(fps)) if abs(fps - round(fps)) < 0.01 * fps else fps  # 89.97 -> 90
    first = min(times[d][0] for d in DEVICES)
    last = max(times[d][-1] for d in DEVICES)
    for d in DEVICES:
        t = times[d]
        late, early = t[0] - first, last - t[-1]
        gaps = np.nonzero(np.diff(t) > max_gap_s)[0]
        for n, g in enumerate(gaps):
            if n == 10:
                warnings.append(f"{d}: ... and {len(gaps) - 10} more gaps longer than {max_gap_s:g} s")
                break
            a, b = t[g], t[g + 1]
            la, lb = int(cleaned[d].lines[g]), int(cleaned[d].lines[g + 1])
            warnings.append(f"{d}: no valid tracking for {b - a:.3f} s between t={a - t0:.3f} s and "
                            f"t={b - t0:.3f} s (file time {a + file_t0:.3f}-{b + file_t0:.3f} s, between lines "
                            f"{min(la, lb)} and {max(la, lb)}); interpolated")
        if late > max_gap_s:
            warnings.append(f"{d}: no valid tracking during the first {late:.3f} s of the file (until file time "
                            f"{t[0] + file_t0:.3f} s); the result starts there")
        if early > max_gap_s:
            warnings.append(f"{d}: no valid tracking during the last {early:.3f} s of the file (from file time "
                            f"{t[-1] + file_t0:.3f} s); the result ends there")
    grid = t0 + output_times(0.0, t1 - t0, fps, tol=_GRID_TOL_FRAMES / fps)
    if len(grid) < 2:
        raise TrackingFormatError(path=path, message=f"fewer than 2 frames at {fps:g} fps in the {t1 - t0:.4f} s where all devices are tracked")
    c, k = convention_basis(convention)
    mats = {}
    for d in DEVICES:
        cl = cleaned[d]
        p, q = _joint_track(cl, c, k, scale, getattr(offsets, d))
        out = np.empty((len(grid), 4, 4))
        for a in range(0, len(grid), _CHUNK):
            qq, pp = sample_tracks(cl.t, grid[a:a + _CHUNK], q, p)
            out[a:a + _CHUNK] = _to_matrix(pp, qq)
        mats[d] = out
        del p, q, cl
        if consume:
            cleaned[d] = None  # type: ignore[assignment]
    info.update({"convention": convention, "scale": scale, "offsets": offsets.name, "time_origin_s": float(t0),
                 "source_rate_hz": float(1.0 / np.median(np.diff(times["head"])))})
    return Tracking(times=grid - t0, fps=float(fps), source=path, warnings=warnings, info=info, **mats)


# --------------------------------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------------------------------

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


def _from_raw(rec: RawRecording, *, convention: str, units: str, time_units: str, offsets: Any,
              fps: float | None, max_gap_s: float, frame_rate: float | None) -> Tracking:
    path = rec.path
    warnings = list(rec.warnings)
    info: dict[str, Any] = {"format": rec.fmt}
    if fps is not None:
        check_rate(fps, "fps", error=OptionError)
    tu, how = _detect_time_units(rec, time_units)
    if tu == "frames":
        rate = frame_rate or _meta_number(rec, "frame_rate")
        if rate is None:
            rate = fps or 60.0
            warnings.append(f"time is given in frames ({how}); assumed {rate:g} frames per second "
                            "(pass frame_rate=)")
        tscale = 1.0 / check_rate(rate, "frame_rate", error=OptionError)
    elif tu in TIME_UNITS:
        tscale = TIME_UNITS[tu]
    else:
        raise OptionError(f"time_units must be one of {tuple(TIME_UNITS) + ('frames', 'auto')}, got {tu!r}")
    info["time_units"], info["time_units_how"] = tu, how
    drop = _screen_samples(rec, tscale, warnings)  # corrupt values, outlier timestamps (named by line)
    origin = _time_origin(rec, drop)
    # scene objects may legitimately hold still; a logger repeating a pose exactly has lost tracking
    cleaned = {d: _clean_device(path, d, rec.devices[d], tscale, warnings, logger=rec.fmt != "matrices",
                                origin=origin, drop=drop[d]) for d in DEVICES}
    _check_span(path, cleaned, tu, how)
    rec = replace(rec, devices={})  # only cleaned copies are used from here: a long file's raw samples go
    if units == "auto":
        if rec.meta.get("units") in UNITS:
            units, how = rec.meta["units"], "file header"
        else:
            ch = cleaned["head"]
            units, how = _detect_units(ch.pos, _nearest(cleaned["left"].t, cleaned["left"].pos, ch.t),
                                       _nearest(cleaned["right"].t, cleaned["right"].pos, ch.t))
    else:
        how = "given"
    if units not in UNITS:
        raise OptionError(f"units must be one of {tuple(UNITS)} or 'auto', got {units!r}")
    info["units"], info["units_how"] = units, how
    scale = UNITS[units]
    _check_units(rec, cleaned, units, how, scale, warnings)
    cleaned = {d: _drop_spikes(path, d, cl, scale, warnings) for d, cl in cleaned.items()}
    if convention == "auto":
        if rec.meta.get("convention") in CONVENTIONS:
            convention, how = rec.meta["convention"], "file header"
        else:
            det = _for_detection(cleaned)
            ch = det["head"]
            guess = detect.detect_convention(ch.t, ch.pos * scale, ch.quat,
                                             _nearest(det["left"].t, det["left"].pos, ch.t) * scale,
                                             _nearest(det["right"].t, det["right"].pos, ch.t) * scale,
                                             rec.default_convention, convention_basis)
            convention, how = guess.value, guess.how
            info["convention_confidence"] = guess.confidence
            if guess.confidence < 0.7:
                warnings.append(f"coordinate convention guessed as {convention!r} with low confidence "
                                f"{guess.confidence:.2f} ({how}); pass convention= to be sure")
    else:
        how = "given"
    info["convention_how"] = how
    if isinstance(offsets, str) and offsets == "auto":
        off = _auto_offsets(rec, _for_detection(cleaned), convention, scale, info, warnings)
    else:
        off = _as_offsets(offsets)
        info["offsets_how"] = "given"
    if rec.meta.get("offsets") and rec.meta["offsets"] != off.name:
        warnings.append(f"the file says its poses were written with offsets {rec.meta['offsets']!r}, "
                        f"read with {off.name!r}")
    tr = _assemble(path, cleaned, convention, scale, off, fps, max_gap_s, warnings, info, origin * tscale,
                   consume=True)  # nothing below uses `cleaned`: its memory goes device by device
    if "tpose_t" in tr.info:  # the calibration T-pose as a frame of the result
        k = int(round((tr.info.pop("tpose_t") - tr.info["time_origin_s"]) * tr.fps))
        tr.info["tpose_frame"] = min(max(k, 0), tr.num_frames - 1)
    tr.info["time_origin_s"] += origin * tscale  # file time of the first frame
    return tr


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
    # the raw recording is passed on, not kept here: _from_raw lets it go once the samples are cleaned
    return _from_raw(_read_raw(path, fmt, mapping, quat_order), convention=convention, units=units,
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
    return _from_raw(rec, convention=convention, units=units, time_units="s", offsets=offsets, fps=fps,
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
    off = _as_offsets(offsets)
    c, k = convention_basis(convention)
    poses = {}
    for d in DEVICES:
        m = tr.device(d) @ _inv(getattr(off, d))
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


def calibrate_from_tpose(tracking_raw: Tracking, frame: int, *, rest_layout: np.ndarray | None = None,
                         head_offset: Sequence[float] = (0.0, -0.07, -0.05)) -> Offsets:
    """Per-device offsets that put the joints in the SMPL rest pose at ``frame``.

    ``tracking_raw`` holds device poses (loaded with offsets="none"). Assumptions: at ``frame`` the
    subject stands upright in the SMPL rest pose (arms straight out sideways, palms down, looking
    straight ahead); the body's heading is the HMD's horizontal forward axis (canonical +Y); the head
    joint sits ``head_offset`` (x right, y forward, z up, metres) from the HMD in that heading frame;
    the wrists are then placed where the SMPL rest skeleton (``rest_layout`` = (3, 3) native-axes rest
    positions of head, left wrist, right wrist; default the SMPL male skeleton, which imports torch)
    puts them relative to the head, so the user's arm span is mapped onto SMPL's.
    """
    if not 0 <= frame < tracking_raw.num_frames:
        raise OptionError(f"frame {frame} outside 0..{tracking_raw.num_frames - 1}")
    if rest_layout is None:
        import torch

        from ..body import skeleton

        rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()
        rest_layout = rest[list(skeleton.SPARSE_JOINTS)]
    rest_layout = np.asarray(rest_layout, dtype=np.float64)
    hmd = tracking_raw.head[frame]
    fwd = hmd[:3, 1].copy()
    fwd[2] = 0.0
    notes = []
    if np.linalg.norm(fwd) < 0.2:
        raise OptionError(f"frame {frame}: the HMD's forward axis (+Y) points nearly straight up or down, so "
                         "there is no heading; tracking_raw must hold device poses (loaded with offsets='none')")
    fwd /= np.linalg.norm(fwd)
    yaw = math.atan2(-fwd[0], fwd[1])  # heading angle of +Y rotated about Z
    hands = tracking_raw.left[frame, :3, 3] - tracking_raw.right[frame, :3, 3]
    if abs(hands[2]) > 0.25:
        notes.append(f"frame {frame}: the hands are {abs(hands[2]):.2f} m apart in height (not a T-pose?)")
    hands[2] = 0.0
    span = float(np.linalg.norm(hands))
    if span < 1.0:  # an adult's wrists are about 1.3-1.6 m apart with the arms out sideways
        notes.append(f"frame {frame}: the hands are only {span:.2f} m apart (not a T-pose?)")
    if span > 0.3:
        hand_fwd = np.cross(hands / span, [0.0, 0.0, 1.0])  # left x up = forward
        ang = math.degrees(math.acos(float(np.clip(hand_fwd @ fwd, -1, 1))))
        if ang > 30:
            notes.append(f"frame {frame}: heading from the HMD and from the hands differ by {ang:.0f} deg "
                         "(not a T-pose facing forward?)")
    heading = axis_rotation("z", math.degrees(yaw))  # maps +Y to fwd
    root = heading @ axis_rotation("z", 180.0) @ Y_UP_TO_Z_UP  # Y_UP_TO_Z_UP faces -Y; turn to face fwd
    head_pos = hmd[:3, 3] + heading @ np.asarray(head_offset, dtype=np.float64)
    targets = {}
    for i, d in enumerate(DEVICES):
        t = np.eye(4)
        t[:3, :3] = root
        t[:3, 3] = head_pos + root @ (rest_layout[i] - rest_layout[0])
        targets[d] = t
    offs = {d: _inv(tracking_raw.device(d)[frame]) @ targets[d] for d in DEVICES}
    return Offsets(offs["head"], offs["left"], offs["right"], name=f"tpose@{frame}", notes=notes)


def save_offsets(offsets: Offsets, path: str | Path) -> None:
    """Write offsets as JSON (no pickle)."""
    Path(path).write_text(json.dumps(offsets.to_dict(), indent=1))


def load_offsets(path: str | Path) -> Offsets:
    """Read offsets written by ``save_offsets``."""
    return Offsets.from_dict(json.loads(Path(path).read_text()))
