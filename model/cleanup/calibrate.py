"""Performer calibration: how tall the performer is, as one uniform scale of the SMPL skeleton.

The model and its training data (the Bandai takes retargeted to SMPL) know one body: the SMPL male
skeleton, whose head joint is 1.64 m above the floor when it stands. A shorter or taller performer is
modelled as that skeleton scaled uniformly about the SMPL origin (``Motion.scale``: rest joints =
scale * SMPL male; every bone, the arm span and the leg length scale alike; proportions do not change).
The tracking is shrunk by 1 / scale before the model sees it (so the model meets an SMPL-sized body)
and the result is scaled back: the head and hands stay exactly where they were tracked and the feet
reach the floor.

Where the scale comes from, in this order:
    height      typed in: the performer's standing height (sole to crown) / 1.75 m (the SMPL male
                template, the bundled CC0 body's 1.746 m);
    T-pose      the head joint's height in a calibration T-pose frame / 1.63 m (SMPL rest pose);
    standing    the head joint's standing height, the 95th percentile of its height over the take
                (people stand upright more than they stretch up) / 1.64 m.
The floor is the recording's z = 0 (Quest, SteamVR and OpenXR "stage" origins are on the floor). A take
whose head never gets within 0.9-2.3 m of it has another origin (seated, eye level): the scale stays 1
and the floor is put where an SMPL-sized standing body would have it, with a warning.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import OptionError

__all__ = ["Calibration", "calibrate_performer", "SMPL_STANDING_HEAD", "SMPL_TPOSE_HEAD", "SMPL_HEIGHT",
           "SCALE_RANGE"]

SMPL_STANDING_HEAD = 1.64  # m: head joint above the floor, SMPL male standing (the Bandai takes: 1.63-1.65)
SMPL_TPOSE_HEAD = 1.63     # m: the rest pose's head joint above its floor (ankles 0.11 m up)
SMPL_HEIGHT = 1.75         # m: SMPL male template height, sole to crown
SCALE_RANGE = (0.6, 1.3)   # 1.05 m .. 2.28 m tall


@dataclass
class Calibration:
    """The skeleton scale, the floor height (world z, metres) and how they were found."""

    scale: float = 1.0
    floor: float = 0.0
    how: str = "SMPL male size"
    warnings: list[str] = field(default_factory=list)


def calibrate_performer(head_z: np.ndarray, *, height: float | None = None, tpose_frame: int | None = None,
                        floor: float | None = None, scale: float | None = None) -> Calibration:
    """The performer's skeleton scale from the tracked head joint's height (N,) (world z, metres).

    ``height``: the performer's standing height in metres (typed in); ``tpose_frame``: a calibration
    T-pose frame; ``floor``: the floor's z (None: 0 if the head heights fit, else estimated);
    ``scale``: a scale given outright (only checked). See the module docstring.
    """
    z = np.asarray(head_z, dtype=np.float64).reshape(-1)
    z = z[np.isfinite(z)]
    if not len(z):
        raise OptionError("calibration: no head heights")
    lo, hi = SCALE_RANGE
    if scale is not None:
        if not lo <= scale <= hi:
            raise OptionError(f"scale must be within {lo:g}-{hi:g}, got {scale:g}")
        return Calibration(float(scale), 0.0 if floor is None else float(floor), f"scale {scale:g} given")
    if height is not None:
        if not lo * SMPL_HEIGHT <= height <= hi * SMPL_HEIGHT:
            raise OptionError(f"performer height must be within {lo * SMPL_HEIGHT:.2f}-{hi * SMPL_HEIGHT:.2f} m, "
                              f"got {height:g} m")
        s = height / SMPL_HEIGHT
        return Calibration(s, 0.0 if floor is None else float(floor),
                           f"performer height {height:.2f} m given (SMPL {SMPL_HEIGHT:.2f} m)")
    standing = float(np.percentile(z, 95))
    base = 0.0 if floor is None else float(floor)
    if not 0.9 <= standing - base <= 2.3:
        if floor is None:
            f = standing - SMPL_STANDING_HEAD
            return Calibration(1.0, f, "SMPL male size", [
                f"the head is {standing - base:.2f} m above z = 0 when standing: the tracking origin is not on "
                f"the floor (seated / eye-level origin?); kept the SMPL size and put the floor at z = {f:.2f} m "
                "(type the performer's height to scale the skeleton)"])
        raise OptionError(f"the head is {standing - base:.2f} m above the floor given ({base:g} m): not a person "
                          "standing on it")
    if tpose_frame is not None and 0 <= tpose_frame < len(z):
        s, how = (z[tpose_frame] - base) / SMPL_TPOSE_HEAD, (
            f"head joint {z[tpose_frame] - base:.3f} m above the floor in the T-pose (frame {tpose_frame}; "
            f"SMPL {SMPL_TPOSE_HEAD:.2f} m)")
    else:
        s, how = (standing - base) / SMPL_STANDING_HEAD, (
            f"standing head joint {standing - base:.3f} m above the floor (95th percentile; SMPL "
            f"{SMPL_STANDING_HEAD:.2f} m)")
    warnings = []
    if not lo <= s <= hi:
        warnings.append(f"performer scale {s:.2f} is outside {lo:g}-{hi:g} ({how}); clipped")
        s = float(np.clip(s, lo, hi))
    return Calibration(float(s), base, f"scale {s:.3f}: {how}", warnings)
