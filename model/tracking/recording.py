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

Auto-detection (each decision is recorded in ``Tracking.info`` and low-confidence ones in warnings)
-------------------------------------------------------------------------------------------------
- a metadata header written by our writers wins (``# mmd-tracking: convention=... units=...``);
- units: the median head-hand distance (about 0.55 m for a person holding controllers) picks m/cm/mm;
  this does not depend on where the origin is (floor or eye level); without hands, head height;
- up axis (Y or Z), "gravity": the head is consistently above the hands, its height is roughly
  constant (and 0.5-2.3 m when the origin is on the floor), and some HMD axis stays aligned with it;
- handedness (openxr vs unity for Y-up): the left controller must be on the subject's left. The
  subject's facing direction comes from the HMD rotating about the neck (the eyes move forward of the
  pivot) or, failing that, from the hands being in front of the head. Auto cannot know handedness
  when the hands stay at the sides and the head barely turns, nor for a Z-up left-handed source: then
  the format's default is used (CSV: unity, JSON/BVH: openxr) and a warning says so;
- time units: the time column's name (``time_ms``), else the median sample interval
  (about 1/90 s) picks s/ms/us/ns; frame numbers (a ``frame`` column or no time column) use
  ``frame_rate`` (default ``fps``).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from . import formats as tf
from ..mocap.bvh import write_bvh
from ..geom.frames import OPENXR_TO_BLENDER, UNITY_TO_BLENDER, Y_UP_TO_Z_UP
from ..geom.resample import output_times, sample_tracks
from ..geom.rotations_np import axis_rotation, matrix_to_quat, project_to_rotation, quat_to_matrix
from ..errors import OptionError, TrackingFormatError
from .formats import DEVICES, RawDevice, RawRecording

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = [
    "Tracking", "TrackingFormatError", "Offsets", "CONVENTIONS", "OFFSET_PRESETS", "FORMATS",
    "load_tracking", "tracking_from_matrices", "write_tracking", "write_device_recording",
    "offset_preset", "calibrate_from_tpose", "apply_offsets", "resample_tracking", "convention_basis",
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
                  logger: bool = True, origin: float = 0.0) -> _Clean:
    """Valid samples of one device, sorted, deduplicated; ``logger`` data also loses zeroed and
    frozen samples (what loggers write when tracking is lost; scene objects may rest at the origin)."""
    t = (dev.times - origin) * tscale
    pos, quat = dev.pos, dev.quat
    norm = np.linalg.norm(quat, axis=-1)
    ok = dev.valid & np.isfinite(t) & np.isfinite(pos).all(-1) & np.isfinite(quat).all(-1) & (norm > 1e-6)
    zeroed = ok & (np.abs(pos).max(-1) == 0) & ((np.abs(quat[:, 1:]).max(-1) == 0)) & logger
    if zeroed.any():
        warnings.append(f"{name}: {int(zeroed.sum())} samples with zero position and identity/zero rotation "
                        "treated as lost tracking")
        ok &= ~zeroed
    nbad = int((~ok).sum())
    if not ok.any():
        raise TrackingFormatError(path=path, message=f"no valid samples for {name} (all {len(t)} are missing, NaN or flagged invalid)")
    if nbad:
        warnings.append(f"{name}: {nbad} of {len(t)} samples missing/NaN/invalid")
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


def _nearest(t_src: np.ndarray, vals: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(t_src, t_query), 1, len(t_src) - 1)
    left_closer = (t_query - t_src[i - 1]) < (t_src[i] - t_query)
    return vals[np.where(left_closer, i - 1, i)]


def _detect_time_units(rec: RawRecording, requested: str) -> tuple[str, str]:
    if requested != "auto":
        return requested, "given"
    if rec.meta.get("time_units"):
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


def _moving_average(x: np.ndarray, w: int) -> np.ndarray:
    if w <= 1:
        return x
    k = np.ones(w) / w
    flat = x.reshape(len(x), -1)
    pad = np.pad(flat, ((w // 2, w - 1 - w // 2), (0, 0)), mode="edge")
    out = np.stack([np.convolve(pad[:, j], k, mode="valid") for j in range(flat.shape[1])], axis=1)
    return out.reshape(x.shape)


def _pivot_forward(t: np.ndarray, hp: np.ndarray, hR: np.ndarray, up: int) -> np.ndarray | None:
    """Per-frame horizontal facing direction from the HMD turning about the neck, or None if unclear.

    The eyes sit in front of the neck, so (high-passed) p_hmd = R_hmd @ o with o forward of the pivot;
    solving for o by least squares and rotating it back to the world gives where the face points.
    """
    if len(t) < 30:
        return None
    dt = float(np.median(np.diff(t)))
    w = max(3, int(round(0.6 / max(dt, 1e-6))))
    if len(t) < 3 * w:
        return None
    dp = hp - _moving_average(hp, w)
    dR = hR - _moving_average(hR, w)
    a = dR.reshape(-1, 3)
    b = dp.reshape(-1)
    o, *_ = np.linalg.lstsq(a, b, rcond=0.05)
    resid = np.sum((a @ o - b) ** 2)
    total = np.sum(b ** 2)
    if not (0.02 < np.linalg.norm(o) < 0.4) or total <= 0 or resid > 0.9 * total:
        return None
    f = hR @ o
    f[:, up] = 0.0
    if np.median(np.linalg.norm(f, axis=-1)) < 0.02:
        return None
    return f


def _detect_convention(c_head: _Clean, c_left: _Clean, c_right: _Clean, scale: float,
                       default: str) -> tuple[str, str, bool]:
    """(convention, how, confident) from the head/hands samples (file axes, scaled to metres)."""
    hp = c_head.pos * scale
    hR = quat_to_matrix(c_head.quat)
    lp = _nearest(c_left.t, c_left.pos, c_head.t) * scale
    rp = _nearest(c_right.t, c_right.pos, c_head.t) * scale
    scores = {}
    for a in (1, 2):
        r = max(abs(float(np.mean(hR[:, a, k]))) for k in range(3))
        b = float(np.mean(np.clip((hp[:, a] - 0.5 * (lp[:, a] + rp[:, a])) / 0.3, -1.0, 1.0)))
        med, sd = float(np.median(hp[:, a])), float(np.std(hp[:, a]))
        e = 1.0 if 0.5 <= med <= 2.3 and sd < 0.25 else 0.0
        scores[a] = r + b + e + (0.25 if a == 1 else 0.0)
    up = max(scores, key=lambda a: scores[a])
    margin = abs(scores[1] - scores[2])
    up_name = "Y" if up == 1 else "Z"
    how = [f"up={up_name} (score Y {scores[1]:.2f} / Z {scores[2]:.2f})"]
    confident = margin > 0.5
    s = lp - rp
    s[:, up] = 0.0

    def chirality(f: np.ndarray) -> float:
        # > 0 when the left device is on the left of the facing direction in a right-handed frame
        denom = float(np.sum(np.linalg.norm(f, axis=-1) * np.linalg.norm(s, axis=-1)))
        return float(np.sum(np.cross(f, s)[:, up])) / denom if denom > 0 else 0.0

    f_hands = 0.5 * (lp + rp) - hp
    f_hands[:, up] = 0.0
    c_hands = chirality(f_hands)
    f_pivot = _pivot_forward(c_head.t, hp, hR, up)
    c_pivot = chirality(f_pivot) if f_pivot is not None else None
    cues = f"hands in front {c_hands:+.2f}" + (f", HMD pivot {c_pivot:+.2f}" if c_pivot is not None else "")
    chir = c_hands if c_pivot is None else 0.5 * (c_hands + c_pivot)
    conflict = c_pivot is not None and min(abs(c_hands), abs(c_pivot)) > 0.25 and c_hands * c_pivot < 0
    if abs(chir) < 0.25 or conflict:
        handed = None
        how.append(f"handedness unclear ({cues})")
        confident = False
    else:
        handed = "right" if chir > 0 else "left"
        how.append(f"{handed}-handed ({cues})")
    if up == 2:
        if handed == "left":
            how.append("Z-up left-handed is not supported; assumed blender")
            confident = False
        return "blender", ", ".join(how), confident
    if handed is None:
        conv = default if default in ("openxr", "unity") else "openxr"
        how.append(f"format default {conv}")
        return conv, ", ".join(how), False
    return ("openxr" if handed == "right" else "unity"), ", ".join(how), confident


def _assemble(path: str, cleaned: dict[str, _Clean], convention: str, scale: float, offsets: Offsets,
              fps: float | None, max_gap_s: float, warnings: list[str], info: dict[str, Any],
              file_t0: float = 0.0) -> Tracking:
    """Convert to Blender/joint poses, report gaps, resample on a common uniform grid."""
    c, k = convention_basis(convention)
    joint: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for d in DEVICES:
        cl = cleaned[d]
        r = c @ quat_to_matrix(cl.quat) @ k
        m = np.zeros((len(cl.t), 4, 4))
        m[:, :3, :3] = r
        m[:, :3, 3] = (cl.pos * scale) @ c.T
        m[:, 3, 3] = 1.0
        m = m @ getattr(offsets, d)
        joint[d] = (cl.t, m[:, :3, 3], matrix_to_quat(m[:, :3, :3]))
    t0 = max(joint[d][0][0] for d in DEVICES)
    t1 = min(joint[d][0][-1] for d in DEVICES)
    if t1 <= t0:
        raise TrackingFormatError(path=path, message="the three devices are never tracked at the same time "
                      f"(head {joint['head'][0][0]:.3f}-{joint['head'][0][-1]:.3f} s, "
                      f"left {joint['left'][0][0]:.3f}-{joint['left'][0][-1]:.3f} s, "
                      f"right {joint['right'][0][0]:.3f}-{joint['right'][0][-1]:.3f} s)")
    if fps is None:
        dts = np.concatenate([np.diff(joint[d][0]) for d in DEVICES])
        fps = float(1.0 / np.median(dts))
        fps = float(round(fps)) if abs(fps - round(fps)) < 0.01 * fps else fps  # 89.97 -> 90
    first = min(joint[d][0][0] for d in DEVICES)
    last = max(joint[d][0][-1] for d in DEVICES)
    for d in DEVICES:
        t = joint[d][0]
        late, early = t[0] - first, last - t[-1]
        gaps = np.nonzero(np.diff(t) > max_gap_s)[0]
        for n, g in enumerate(gaps):
            if n == 10:
                warnings.append(f"{d}: ... and {len(gaps) - 10} more gaps longer than {max_gap_s:g} s")
                break
            a, b = t[g], t[g + 1]
            warnings.append(f"{d}: no valid tracking for {b - a:.3f} s between t={a - t0:.3f} s and "
                            f"t={b - t0:.3f} s (file time {a + file_t0:.3f}-{b + file_t0:.3f} s); interpolated")
        if late > max_gap_s:
            warnings.append(f"{d}: no valid tracking during the first {late:.3f} s of the file (until file time "
                            f"{t[0] + file_t0:.3f} s); the result starts there")
        if early > max_gap_s:
            warnings.append(f"{d}: no valid tracking during the last {early:.3f} s of the file (from file time "
                            f"{t[-1] + file_t0:.3f} s); the result ends there")
    grid = t0 + output_times(0.0, t1 - t0, fps, tol=_GRID_TOL_FRAMES / fps)
    if len(grid) < 2:
        raise TrackingFormatError(path=path, message=f"fewer than 2 frames at {fps:g} fps in the {t1 - t0:.4f} s where all devices are tracked")
    mats = {}
    for d in DEVICES:
        t, p, q = joint[d]
        qq, pp = sample_tracks(t, grid, q, p)
        mats[d] = _to_matrix(pp, qq)
    info.update({"convention": convention, "scale": scale, "offsets": offsets.name, "time_origin_s": float(t0),
                 "source_rate_hz": float(1.0 / np.median(np.diff(joint["head"][0])))})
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
        head = path.read_bytes()[:256].decode("utf-8", "ignore").lstrip()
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
    tu, how = _detect_time_units(rec, time_units)
    if tu == "frames":
        rate = frame_rate or (float(rec.meta["frame_rate"]) if rec.meta.get("frame_rate") else None)
        if rate is None:
            rate = fps or 60.0
            warnings.append(f"time is given in frames ({how}); assumed {rate:g} frames per second "
                            "(pass frame_rate=)")
        tscale = 1.0 / rate
    elif tu in TIME_UNITS:
        tscale = TIME_UNITS[tu]
    else:
        raise OptionError(f"time_units must be one of {tuple(TIME_UNITS) + ('frames', 'auto')}, got {tu!r}")
    info["time_units"], info["time_units_how"] = tu, how
    # scene objects may legitimately hold still; a logger repeating a pose exactly has lost tracking
    firsts = [float(np.nanmin(rec.devices[d].times)) for d in DEVICES if np.isfinite(rec.devices[d].times).any()]
    origin = min(firsts) if firsts else 0.0
    cleaned = {d: _clean_device(path, d, rec.devices[d], tscale, warnings, logger=rec.fmt != "matrices",
                                origin=origin) for d in DEVICES}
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
    if convention == "auto":
        if rec.meta.get("convention") in CONVENTIONS:
            convention, how = rec.meta["convention"], "file header"
        else:
            convention, how, confident = _detect_convention(cleaned["head"], cleaned["left"], cleaned["right"],
                                                            scale, rec.default_convention)
            if not confident:
                warnings.append(f"coordinate convention guessed as {convention!r} with low confidence ({how}); "
                                "pass convention= to be sure")
    else:
        how = "given"
    info["convention_how"] = how
    off = _as_offsets(offsets)
    if rec.meta.get("offsets") and rec.meta["offsets"] != off.name:
        warnings.append(f"the file says its poses were written with offsets {rec.meta['offsets']!r}, "
                        f"read with {off.name!r}")
    tr = _assemble(path, cleaned, convention, scale, off, fps, max_gap_s, warnings, info, origin * tscale)
    tr.info["time_origin_s"] += origin * tscale  # file time of the first frame
    return tr


def load_tracking(path: str | Path, *, fmt: str = "auto", convention: str = "auto", units: str = "auto",
                  time_units: str = "auto", offsets: str | Offsets | Mapping[str, Any] = "none",
                  mapping: Mapping[str, Any] | None = None, fps: float | None = 60.0, max_gap_s: float = 0.25,
                  quat_order: str = "auto", frame_rate: float | None = None) -> Tracking:
    """Read a VR tracking file into head/wrist joint transforms resampled to ``fps`` (None: source rate).

    fmt: auto/csv/tsv/csv_long/jsonl/jsonl_openvr/bvh; convention: auto/blender/openxr/unity/blender_xr;
    units: auto/m/cm/mm; time_units: auto/s/ms/us/ns/frames (frames count at ``frame_rate``, default
    ``fps``); offsets: preset name (none/quest/index), ``Offsets`` or its dict; mapping: explicit CSV
    columns ({"time": col, "head.pos.x": col, ..., "right.rot.w": col} or for the long layout
    {"device": col, "pos.x": col, ..., "device.head": "HMD"}), names or 0-based indices; quat_order:
    for JSON arrays, "xyzw" (default) or "wxyz". Gaps longer than ``max_gap_s`` are reported in
    ``warnings``. Raises TrackingFormatError (one line, naming file/line/field) for unreadable files.
    """
    path = str(path)
    rec = _read_raw(path, fmt, mapping, quat_order)
    return _from_raw(rec, convention=convention, units=units, time_units=time_units, offsets=offsets,
                     fps=fps, max_gap_s=max_gap_s, frame_rate=frame_rate)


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
