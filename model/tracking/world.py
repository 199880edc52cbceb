"""The joint tracks a recording becomes (``Tracking``: head and wrist world transforms, Blender world, Z-up,
metres, uniformly sampled), the file conventions' bases into that world, and resampling of a ``Tracking``."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from ..geom.frames import OPENXR_TO_BLENDER, UNITY_TO_BLENDER
from ..geom.resample import output_times, sample_tracks
from ..geom.rotations_np import matrix_to_quat, quat_to_matrix
from ..errors import OptionError, TrackingFormatError
from .formats import DEVICES

if TYPE_CHECKING:  # pragma: no cover
    import torch


CONVENTIONS: tuple[str, ...] = ("blender", "openxr", "unity", "blender_xr")
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
FORMATS: tuple[str, ...] = ("csv", "tsv", "csv_long", "jsonl", "jsonl_openvr", "bvh")

# resampled grids take a time within this many frames past the last sample as still inside
GRID_TOL_FRAMES = 1e-3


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


def pose_matrix(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(..., 3) positions and (..., 4) wxyz quaternions -> (..., 4, 4) transforms."""
    out = np.zeros(pos.shape[:-1] + (4, 4))
    out[..., :3, :3] = quat_to_matrix(quat)
    out[..., :3, 3] = pos
    out[..., 3, 3] = 1.0
    return out


def resample_tracking(tracking: Tracking, fps: float) -> Tracking:
    """Resample to ``fps`` (linear positions, slerp rotations) over the same time span."""
    if abs(fps - tracking.fps) < 1e-9:
        return tracking
    grid = output_times(0.0, float(tracking.times[-1]), fps, tol=GRID_TOL_FRAMES / fps)
    out = {}
    for d in DEVICES:
        m = tracking.device(d)
        q, p = sample_tracks(tracking.times, grid, matrix_to_quat(m[:, :3, :3]), m[:, :3, 3])
        out[d] = pose_matrix(p, q)
    return replace(tracking, times=grid, fps=float(fps), warnings=list(tracking.warnings), info=dict(tracking.info), **out)
