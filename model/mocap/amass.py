"""AMASS .npz motions: reading (SMPL-H and SMPL-X) and writing (SMPL-H layout).

An AMASS take holds ``poses`` (N x 156 for SMPL-H, N x 165 for SMPL-X; plain SMPL N x 72 is also
accepted), ``trans`` (N x 3), ``betas``, ``gender`` (often a 0-d str or bytes array) and the frame
rate as ``mocap_framerate`` (SMPL-H) or ``mocap_frame_rate`` (SMPL-X). The body is the first 66
pose values: root orientation + 21 joints, axis-angle. AMASS is Z-up, metres, and the root
orientation already carries the Y-up -> Z-up turn, which is exactly the `Motion` convention.
Files are read with allow_pickle=False; problems raise `AmassFormatError` naming file and field.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..body import skeleton
from ..body.motion import Motion
from ..errors import AmassFormatError
from ..geom.rotations import axis_angle_to_matrix, matrix_to_axis_angle

POSE_WIDTHS = {72: "smpl", 156: "smplh", 165: "smplx"}
BODY_VALUES = skeleton.NUM_JOINTS * 3  # 66
FPS_KEYS = ("mocap_framerate", "mocap_frame_rate")


def _scalar_str(value: np.ndarray, path: Path, key: str) -> str:
    """A 0-d (or one-element) str/bytes array -> lower-case str."""
    if value.dtype.kind not in "US":
        raise AmassFormatError(f"{path}: field '{key}' must be a string, got dtype {value.dtype}")
    if value.size != 1:
        raise AmassFormatError(f"{path}: field '{key}' must hold one string, got shape {value.shape}")
    v = value.reshape(()).item()
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    return str(v).strip().lower()


def _finite(a: np.ndarray, path: Path, key: str) -> np.ndarray:
    if a.dtype.kind not in "fiu":
        raise AmassFormatError(f"{path}: field '{key}' must be numeric, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise AmassFormatError(f"{path}: field '{key}' has a NaN/inf value at index {tuple(int(i) for i in bad)}")
    return a


def read_amass(path: str | Path) -> Motion:
    """Read an AMASS SMPL-H / SMPL-X take into a `Motion` (body joints only, float32)."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except ValueError as e:  # object arrays need pickle; corrupt archives
        raise AmassFormatError(f"{path}: not a plain .npz archive ({e})") from None
    except OSError as e:
        raise AmassFormatError(f"{path}: cannot read ({e})") from None
    with z:
        keys = set(z.files)
        missing = [k for k in ("poses", "trans") if k not in keys]
        if not any(k in keys for k in FPS_KEYS):
            missing.append(" or ".join(FPS_KEYS))
        if missing:
            raise AmassFormatError(f"{path}: missing field(s) {', '.join(missing)} (has: {', '.join(sorted(keys))})")
        try:
            poses = _finite(z["poses"], path, "poses")
            trans = _finite(z["trans"], path, "trans")
            fps_key = next(k for k in FPS_KEYS if k in keys)
            fps_arr = _finite(z[fps_key], path, fps_key)
            betas = _finite(z["betas"], path, "betas") if "betas" in keys else None
            gender = _scalar_str(z["gender"], path, "gender") if "gender" in keys else "neutral"
        except ValueError as e:
            if isinstance(e, AmassFormatError):
                raise
            raise AmassFormatError(f"{path}: a field holds Python objects (needs pickle, refused): {e}") from None
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
        raise AmassFormatError(f"{path}: field 'poses' must be N x 72, 156 or 165, got {poses.shape}")
    n = poses.shape[0]
    if n == 0:
        raise AmassFormatError(f"{path}: field 'poses' has no frames")
    if trans.shape != (n, 3):
        raise AmassFormatError(f"{path}: field 'trans' must be {n} x 3 to match 'poses', got {trans.shape}")
    if fps_arr.size != 1 or not float(fps_arr.reshape(-1)[0]) > 0:
        raise AmassFormatError(f"{path}: field '{fps_key}' must be one positive number, got {fps_arr.reshape(-1)[:3]}")
    if betas is not None and betas.ndim not in (1, 2):
        raise AmassFormatError(f"{path}: field 'betas' must be 1-D (or N x B), got {betas.shape}")
    if gender not in skeleton.GENDERS:
        raise AmassFormatError(f"{path}: field 'gender' must be one of {', '.join(skeleton.GENDERS)}, got {gender!r}")
    fps = float(fps_arr.reshape(-1)[0])
    aa = torch.from_numpy(poses[:, :BODY_VALUES]).reshape(n, skeleton.NUM_JOINTS, 3)
    local = axis_angle_to_matrix(aa).float()
    b = None
    if betas is not None:
        b = torch.from_numpy(betas if betas.ndim == 1 else betas[0]).float()
    return Motion(local_rot=local, trans=torch.from_numpy(trans).float(), fps=fps, gender=gender, betas=b,
                  source=str(path), meta={"format": "amass", "model": POSE_WIDTHS[poses.shape[1]], "fps_key": fps_key})


def write_amass(path: str | Path, motion: Motion) -> None:
    """Write `motion` as an AMASS SMPL-H take: poses N x 156 (hands zero), trans, betas zeros(16)
    (the motion's own betas where given, padded/cut to 16), gender, mocap_framerate.

    `path` should end in .npz (numpy appends it otherwise)."""
    n = motion.num_frames
    poses = np.zeros((n, 156), dtype=np.float64)
    poses[:, :BODY_VALUES] = matrix_to_axis_angle(motion.local_rot.double()).reshape(n, BODY_VALUES).numpy()
    betas = np.zeros(16, dtype=np.float64)
    if motion.betas is not None:
        b = motion.betas.double().reshape(-1).numpy()[:16]
        betas[: b.shape[0]] = b
    np.savez(Path(path), poses=poses, trans=motion.trans.double().numpy(), betas=betas,
             gender=np.array(motion.gender), mocap_framerate=np.array(float(motion.fps)))
