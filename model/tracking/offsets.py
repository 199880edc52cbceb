"""Device -> joint offsets (``T_joint = T_device @ T_offset``): the presets, putting them on and taking them off a
``Tracking``, per-user T-pose calibration and their JSON files."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..geom.frames import Y_UP_TO_Z_UP
from ..geom.rotations_np import axis_rotation
from ..errors import OptionError
from .formats import DEVICES
from .world import Tracking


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


def as_offsets(offsets: str | Offsets | Mapping[str, Any]) -> Offsets:
    """A preset name, an ``Offsets`` or its dict form (``Offsets.to_dict``) -> ``Offsets``."""
    if isinstance(offsets, Offsets):
        return offsets
    if isinstance(offsets, str):
        return offset_preset(offsets)
    return Offsets.from_dict(offsets)


def invert_transform(t: np.ndarray) -> np.ndarray:
    """The inverse of a rigid (4, 4) transform."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def apply_offsets(tracking: Tracking, offsets: str | Offsets | Mapping[str, Any]) -> Tracking:
    """Right-multiply each device's transforms by its offset (device poses -> joint poses)."""
    off = as_offsets(offsets)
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
    off = as_offsets(offsets)
    return replace(tracking, head=tracking.head @ invert_transform(off.head),
                   left=tracking.left @ invert_transform(off.left), right=tracking.right @ invert_transform(off.right),
                   warnings=list(tracking.warnings),
                   info={**tracking.info, "offsets": "none"})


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
    offs = {d: invert_transform(tracking_raw.device(d)[frame]) @ targets[d] for d in DEVICES}
    return Offsets(offs["head"], offs["left"], offs["right"], name=f"tpose@{frame}", notes=notes)


def save_offsets(offsets: Offsets, path: str | Path) -> None:
    """Write offsets as JSON (no pickle)."""
    Path(path).write_text(json.dumps(offsets.to_dict(), indent=1))


def load_offsets(path: str | Path) -> Offsets:
    """Read offsets written by ``save_offsets``."""
    return Offsets.from_dict(json.loads(Path(path).read_text()))
