"""Loading motion files of any supported kind into a `Motion` at a chosen frame rate.

    load_motion(path, joint_map=None, fps=60.0) -> Motion      .npz (AMASS) or .bvh (full body)
    iter_motion_files(paths) -> list[Path]                     files and folders (recursive)

`MotionFormatError` (a ValueError) is what every reader raises for bad input; the message is one
line naming the file and the line or field at fault. The readers (and `Motion`, which needs
torch) are imported lazily so that `model.bvh` / `model.amass` can import this module for the
exception without a cycle, and `model.bvh` imports without torch.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Iterable

from ..errors import MotionFormatError

if TYPE_CHECKING:  # pragma: no cover - model.motion imports torch; the readers import it when they run
    from ..body.motion import Motion

SUPPORTED_SUFFIXES = (".npz", ".bvh")
# AMASS folders hold per-subject body-shape files beside the takes; they are not motions.
_SKIP_NAMES = {"shape.npz"}


def load_motion(path: str | Path, joint_map: str | Path | dict | None = None,
                fps: float | None = 60.0) -> Motion:
    """Read `path` (.npz AMASS or .bvh full-body, which is retargeted to SMPL) and resample to `fps`.

    `joint_map` only applies to BVH (a built-in name, a JSON file or a dict; None = auto-detect).
    `fps=None` keeps the file's own frame rate.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        from .amass import read_amass
        motion = read_amass(path)
    elif suffix == ".bvh":
        from .retarget import retarget_file
        motion = retarget_file(path, joint_map=joint_map)
    else:
        raise MotionFormatError(f"{path}: unsupported file type {path.suffix!r} (expected .npz or .bvh)")
    if fps is not None and abs(motion.fps - fps) > 1e-9:
        from .resample import resample_motion
        motion = resample_motion(motion, fps)
    return motion


def iter_motion_files(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """Expand files and folders (recursively) into a sorted, de-duplicated list of .npz/.bvh files.

    Files named explicitly must exist and have a supported suffix; inside folders other files are
    ignored, as are AMASS ``shape.npz`` files.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    found: list[Path] = []
    for p in paths:
        p = Path(p).expanduser()
        if p.is_dir():
            found += sorted(f for f in p.rglob("*")
                            if f.is_file() and f.suffix.lower() in SUPPORTED_SUFFIXES and f.name not in _SKIP_NAMES)
        elif p.is_file():
            if p.suffix.lower() not in SUPPORTED_SUFFIXES:
                raise MotionFormatError(f"{p}: unsupported file type {p.suffix!r} (expected .npz or .bvh)")
            found.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    seen: set[Path] = set()
    out = []
    for f in found:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            out.append(f)
    return out
