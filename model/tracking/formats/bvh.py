"""BVH whose joints are the tracked devices (parsing and writing through model/mocap/bvh.py)."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ...mocap import bvh as bvh_mod
from ...geom.rotations_np import matrix_to_quat, quat_to_matrix
from .raw import DEVICES, RawDevice, RawRecording, _err, _list_names
from .names import device_of, name_tokens


_BVH_NAMES = {"head": "Head", "left": "LeftController", "right": "RightController"}


def bvh_devices(names: Sequence[str]) -> dict[str, int]:
    """Joint index of each device among BVH joint names (Head/HMD, LeftHand/LeftController, ...).

    Where several joints match (a full-body skeleton: LeftHand, LeftHandIndex1, ...) the shortest
    name wins.
    """
    found: dict[str, int] = {}
    for i, n in enumerate(names):
        dev = device_of(name_tokens(n))
        if dev and (dev not in found or len(n) < len(names[found[dev]])):
            found[dev] = i
    return found


def read_bvh(path: str) -> RawRecording:
    """Read a tracking BVH: global pose of the head and hand joints per frame (file axes/units)."""
    path = str(path)
    b = bvh_mod.read_bvh(path)  # a malformed file raises BVHError (an InputError naming file and line)
    found = bvh_devices(b.names)
    missing = [d for d in DEVICES if d not in found]
    if missing:
        raise _err(path, f"no joint for {', '.join(missing)}; expected joints like Head/HMD, LeftHand/"
                   f"LeftController, RightHand/RightController; found: {_list_names(b.names)}")
    if b.num_frames < 1:
        raise _err(path, "no frames in MOTION")
    gpos, grot = bvh_mod.forward_kinematics(b)
    times = np.arange(b.num_frames) * b.frame_time
    rec = RawRecording(path=path, fmt="bvh", devices={}, time_key="Frame Time", time_units="s",
                       default_convention="openxr")
    for d in DEVICES:
        j = found[d]
        rec.devices[d] = RawDevice(times.copy(), gpos[:, j].copy(), matrix_to_quat(grot[:, j]),
                                   np.ones(b.num_frames, dtype=bool), np.arange(b.num_frames) + 1)
    return rec


def devices_bvh(rate_hz: float, poses: Mapping[str, tuple[np.ndarray, np.ndarray]], *, units: str = "cm",
                source: str = "") -> bvh_mod.BVH:
    """Tracking BVH: a static ROOT TrackingOrigin with Head, LeftController, RightController children,
    each with 6 channels (position, then Z X Y rotation) holding the device pose in file axes/units.

    ``poses``: per device (positions (N, 3), wxyz quaternions (N, 4)). Write it with
    ``model.mocap.bvh.write_bvh`` (the one BVH writer); ``read_bvh`` reads it back like any BVH.
    """
    tip = {"m": 0.05, "cm": 5.0, "mm": 50.0}.get(units, 5.0)
    n = len(poses["head"][0])
    names = ["TrackingOrigin"] + [_BVH_NAMES[d] for d in DEVICES]
    local_rot = np.tile(np.eye(3), (n, len(names), 1, 1))
    local_trans = np.zeros((n, len(names), 3))
    for j, d in enumerate(DEVICES, 1):
        local_trans[:, j] = poses[d][0]
        local_rot[:, j] = quat_to_matrix(poses[d][1])
    return bvh_mod.BVH(names=names, parents=[-1, 0, 0, 0], offsets=np.zeros((len(names), 3)),
                       channels=[("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")]
                       * len(names), local_rot=local_rot, local_trans=local_trans, frame_time=1.0 / rate_hz,
                       end_sites={j: np.array([0.0, 0.0, -tip]) for j in range(1, len(names))}, source=source)
