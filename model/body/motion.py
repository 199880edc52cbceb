"""The in-memory motion type every reader produces and every consumer takes."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..errors import InputError
from . import skeleton

Tensor = torch.Tensor


@dataclass
class Motion:
    """SMPL 22-joint motion in metres, AMASS world frame (Z-up, right-handed).

    local_rot: (N, 22, 3, 3) local joint rotations (joint 0 = root orientation in the world).
    trans: (N, 3) root translation with SMPL semantics (pelvis = rest[0] + trans).
    scale: a performer's skeleton is the SMPL one scaled uniformly about the SMPL origin (rest joints =
    scale * rest; model/cleanup/calibrate.py); 1 is the SMPL body itself (the protocol).
    """

    local_rot: Tensor
    trans: Tensor
    fps: float
    gender: str = "male"
    betas: Tensor | None = None
    source: str = ""                        # file path or take name: what the motion is of
    meta: dict = field(default_factory=dict)
    joints: Tensor | None = None            # (N, 22, 3) global joint positions, when already computed
    scale: float = 1.0                      # uniform skeleton scale: the rest joints are scale * the gender's


    def __post_init__(self) -> None:
        n = self.local_rot.shape[0]
        if self.local_rot.shape[1:] != (skeleton.NUM_JOINTS, 3, 3):
            raise InputError(f"{self.source or 'motion'}: local_rot must be (N, 22, 3, 3), got {tuple(self.local_rot.shape)}")
        if self.trans.shape != (n, 3):
            raise InputError(f"{self.source or 'motion'}: trans must be ({n}, 3), got {tuple(self.trans.shape)}")
        if self.fps <= 0:
            raise InputError(f"{self.source or 'motion'}: fps must be positive, got {self.fps}")
        if not 0.2 <= float(self.scale) <= 5.0:
            raise InputError(f"{self.source or 'motion'}: skeleton scale must be within 0.2-5, got {self.scale}")

    @property
    def num_frames(self) -> int:
        return int(self.local_rot.shape[0])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps

    def positions(self) -> Tensor:
        """(N, 22, 3) global joint positions: the stored ones, else by forward kinematics."""
        return self.joints if self.joints is not None else self.global_joints()[0]

    def rest_joints(self, dtype: torch.dtype | None = None) -> Tensor:
        """(22, 3) the skeleton this motion is for: the gender's SMPL rest joints times ``scale``."""
        gender = self.gender if self.gender in skeleton.GENDERS else "male"
        return skeleton.rest_joints(gender, dtype=dtype or self.local_rot.dtype) * float(self.scale)

    def global_joints(self, rest: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(N, 22, 3) positions and (N, 22, 3, 3) global rotations by forward kinematics."""
        if rest is None:
            rest = self.rest_joints()
        return skeleton.forward_kinematics(self.local_rot, self.trans, rest)
