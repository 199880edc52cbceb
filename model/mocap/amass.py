"""AMASS .npz motions: reading (SMPL-H and SMPL-X) and writing (SMPL-H layout).

An AMASS take holds ``poses`` (N x 156 for SMPL-H, N x 165 for SMPL-X; plain SMPL N x 72 is also
accepted), ``trans`` (N x 3), ``betas``, ``gender`` (often a 0-d str or bytes array) and the frame
rate as ``mocap_framerate`` (SMPL-H) or ``mocap_frame_rate`` (SMPL-X). The body is the first 66
pose values: root orientation + 21 joints, axis-angle. AMASS is Z-up, metres, and the root
orientation already carries the Y-up -> Z-up turn, which is exactly the `Motion` convention.
Files are read with allow_pickle=False; problems raise `AmassFormatError` naming file and field.
"""
from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from ..body import skeleton
from ..body.motion import Motion
from ..errors import AmassFormatError
from ..geom.resample import check_duration, check_rate
from ..geom.rotations import axis_angle_to_matrix, matrix_to_axis_angle

POSE_WIDTHS = {72: "smpl", 156: "smplh", 165: "smplx"}
BODY_VALUES = skeleton.NUM_JOINTS * 3  # 66
FPS_KEYS = ("mocap_framerate", "mocap_frame_rate")


POSE_LIMIT = 100.0     # |axis-angle| in radians (16 turns): beyond this a value is garbage, not a pose
TRANS_LIMIT = 1e4      # |root translation| in metres
BETAS_LIMIT = 100.0    # |shape coefficient| (real bodies lie within about +-5)
MAX_FIELD_BYTES = 1 << 32  # 4 GiB: no AMASS field comes near it


def _err(path: Path, msg: str, key: str | None = None) -> AmassFormatError:
    return AmassFormatError(msg if key is None else f"field {key!r} {msg}", path=path)


def _scalar_str(value: np.ndarray, path: Path, key: str) -> str:
    """A 0-d (or one-element) str/bytes array -> lower-case str."""
    if value.dtype.kind not in "US":
        raise _err(path, f"must be a string, got dtype {value.dtype}", key)
    if value.size != 1:
        raise _err(path, f"must hold one string, got shape {value.shape}", key)
    v = value.reshape(()).item()
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    return str(v).strip().lower()


def _finite(a: np.ndarray, path: Path, key: str, limit: float | None = None) -> np.ndarray:
    if a.dtype.kind not in "fiu":
        raise _err(path, f"must be numeric, got dtype {a.dtype}", key)
    with np.errstate(over="ignore", invalid="ignore"):
        a = a.astype(np.float64)
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise _err(path, f"has a NaN/inf value at index {tuple(int(i) for i in bad)}", key)
    if limit is not None and a.size and float(np.abs(a).max()) > limit:
        bad = np.unravel_index(int(np.abs(a).argmax()), a.shape)
        raise _err(path, f"value {float(a[bad]):.6g} at index {tuple(int(i) for i in bad)} is out of range "
                   f"(|value| <= {limit:g})", key)
    return a


_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error,
                NotImplementedError, KeyError, RuntimeError)


def _member(z, key: str, path: Path) -> np.ndarray:
    """One array of an open .npz, its header checked against the stored size before anything is allocated."""
    name = key + ".npy" if key + ".npy" in z.zip.namelist() else key
    try:
        info = z.zip.getinfo(name)
        with z.zip.open(name) as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        count = 1
        for d in shape:
            count *= int(d)
        need = count * (dtype.itemsize if not dtype.hasobject else 1)
        if dtype.hasobject:
            raise _err(path, "holds Python objects (needs pickle, refused)", key)
        if need > info.file_size or need > MAX_FIELD_BYTES:
            raise _err(path, f"claims shape {tuple(shape)} ({need:,} bytes) but the archive holds "
                       f"{info.file_size:,} bytes for it (corrupt or truncated)", key)
        return z[key]
    except AmassFormatError:
        raise
    except _READ_ERRORS as e:
        raise _err(path, f"cannot be read ({type(e).__name__}: {e}); the archive is corrupt or truncated", key) from None


def _open_npz(path: Path):
    with open(path, "rb") as f:
        magic = f.read(6)
    if not magic:
        raise _err(path, "file is empty (not an .npz archive)")
    if magic == b"\x93NUMPY":
        raise _err(path, "is a single .npy array, not an .npz archive of AMASS fields")
    if not magic.startswith(b"PK"):
        raise _err(path, f"not an .npz archive (a zip file starts with 'PK', this one with {magic[:4]!r})")
    try:
        z = np.load(path, allow_pickle=False)
    except EOFError:
        raise _err(path, "file is empty (not an .npz archive)") from None
    except ValueError as e:  # object arrays need pickle; text or other non-archives
        raise _err(path, f"not a plain .npz archive ({e})") from None
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, KeyError, RuntimeError) as e:
        raise _err(path, f"not a readable .npz archive ({type(e).__name__}: {e}; truncated?)") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise _err(path, "is a single .npy array, not an .npz archive of AMASS fields")
    return z


def read_amass(path: str | Path) -> Motion:
    """Read an AMASS SMPL-H / SMPL-X take into a `Motion` (body joints only, float32)."""
    path = Path(path)
    z = _open_npz(path)
    with z:
        keys = set(z.files)
        missing = [k for k in ("poses", "trans") if k not in keys]
        if not any(k in keys for k in FPS_KEYS):
            missing.append(" or ".join(FPS_KEYS))
        if missing:
            raise _err(path, f"missing field(s) {', '.join(missing)} (has: {', '.join(sorted(keys))})")
        fps_key = next(k for k in FPS_KEYS if k in keys)
        fps_arr = _finite(_member(z, fps_key, path), path, fps_key)
        if fps_arr.size != 1 or not float(fps_arr.reshape(-1)[0]) > 0:
            raise _err(path, f"must be one positive number, got {fps_arr.reshape(-1)[:3]}", fps_key)
        fps = check_rate(float(fps_arr.reshape(-1)[0]), "the frame rate", error=AmassFormatError, path=path,
                         field=f"field {fps_key!r}")
        poses = _finite(_member(z, "poses", path), path, "poses", POSE_LIMIT)
        trans = _finite(_member(z, "trans", path), path, "trans", TRANS_LIMIT)
        betas = _finite(_member(z, "betas", path), path, "betas", BETAS_LIMIT) if "betas" in keys else None
        gender = _scalar_str(_member(z, "gender", path), path, "gender") if "gender" in keys else "neutral"
    if poses.ndim != 2 or poses.shape[1] not in POSE_WIDTHS:
        raise _err(path, f"must be N x 72, 156 or 165, got {poses.shape}", "poses")
    n = poses.shape[0]
    if n == 0:
        raise _err(path, "has no frames", "poses")
    if trans.shape != (n, 3):
        raise _err(path, f"must be {n} x 3 to match 'poses', got {trans.shape}", "trans")
    check_duration((n - 1) / fps, f"{n} frames at {fps:g} fps", error=AmassFormatError, path=path)
    if betas is not None:
        if betas.ndim not in (1, 2):
            raise _err(path, f"must be 1-D (or N x B), got {betas.shape}", "betas")
        if betas.size == 0:
            raise _err(path, f"is empty (shape {betas.shape})", "betas")
    if gender not in skeleton.GENDERS:
        raise _err(path, f"must be one of {', '.join(skeleton.GENDERS)}, got {gender!r}", "gender")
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
