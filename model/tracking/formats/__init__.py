"""Readers and writers for VR tracking files, in the file's own axes, units and time base.

One module a format (``table``: CSV/TSV, ``jsonl``, ``bvh``) over ``raw`` (what every reader returns and
the helpers they share) and ``names`` (which device and quantity a column, key or joint names); this
package is their public face: callers import from here.

Pure Python + numpy (no torch): importing this must work inside Blender without torch.
model/tracking/recording.py turns what these readers return into a ``Tracking`` (conventions, units, offsets,
resampling); the writers here take arrays that recording.py has already converted back.

Readers return a ``RawRecording``: per device (``head``, ``left``, ``right``) the sample times, positions
and scalar-first (w, x, y, z) quaternions exactly as written in the file, plus explicit validity flags
and the file line of each sample (for error messages). Supported:

- CSV/TSV (delimiter sniffed): *wide* (one row per frame, columns like ``head_pos_x``, ``HeadPosX``,
  ``head.position.x``, ``left_controller_rot_w``, ``controller_right_qx``) and *long* (one row per device
  sample: time, device, px, py, pz, qx, qy, qz, qw), or any layout through an explicit ``mapping``;
- JSON Lines (or one JSON array) of frames: ``{"time": t, "head": {"position": [x,y,z], "rotation":
  [x,y,z,w]}, ...}`` and the OpenVR ``mDeviceToAbsoluteTracking`` 3x4 row-major matrix form;
- BVH whose joints are the tracked devices (``bvh_devices`` / ``devices_bvh``, written by model/mocap/bvh.py).

Every problem with a file raises ``TrackingFormatError`` with one line naming file, line and field.
Reading is header-first and streaming (``model/textfile.py``): binary junk is refused after 8 KB, a
header without tracking columns after its first line, and rows go straight into float64 arrays (about
the file's size in memory). A short or open-quoted last CSV row, or an invalid last JSON line (a logger
killed mid-write), is dropped with a warning; anywhere else it is an error naming the line.
"""
from __future__ import annotations

import numpy as np

from ...geom.rotations_np import matrix_to_euler
from .bvh import bvh_devices, devices_bvh, read_bvh
from .jsonl import read_jsonl, write_jsonl
from .names import device_of, device_of_value, name_tokens
from .raw import DEVICES, RawDevice, RawRecording
from .table import MAPPING_KEYS, WIDE_STYLES, read_csv, write_csv_long, write_csv_wide

__all__ = ["DEVICES", "MAPPING_KEYS", "WIDE_STYLES", "RawDevice", "RawRecording", "bvh_devices", "device_of",
           "device_of_value", "devices_bvh", "matrix_to_euler_zxy", "name_tokens", "read_bvh", "read_csv",
           "read_jsonl", "write_csv_long", "write_csv_wide", "write_jsonl"]


def matrix_to_euler_zxy(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) degrees (z, x, y) with R = Rz(z) @ Rx(x) @ Ry(y); x in [-90, 90]."""
    return matrix_to_euler(m, "ZXY")
