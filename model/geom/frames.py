"""Named frame conventions: the basis changes between the coordinate systems the project meets.

Numpy only (the tracking readers import this inside Blender, where torch may be missing). Every
constant is a (3, 3) float64 matrix C acting on column vectors: a point or direction with coordinates
p in the source frame has coordinates C @ p in the target frame, and a rotation R (or a global
orientation) expressed in the source frame becomes C @ R @ C.T (a world change) or C @ R (a root
orientation that already maps a body's own axes into the source world).

The target is always the project's world: Blender / AMASS, right-handed, +Z up, +Y pointing away
from Blender's front view (so a body standing in the SMPL rest pose faces -Y), +X to the viewer's right.

- ``Y_UP_TO_Z_UP``: any right-handed Y-up frame -> Z-up, (x, y, z) -> (x, -z, y); a +90 degree
  rotation about X (Rx(+90): +Y -> +Z, +Z -> -Y). Used for
    * SMPL's native axes (+X the body's left, +Y up, the body faces +Z): a body upright in the Z-up
      world, facing -Y, has root orientation ``Y_UP_TO_Z_UP`` (the turn AMASS root orientations carry);
    * BVH files (the usual Y-up axes), both full-body takes and tracking BVH;
    * OpenXR / SteamVR (OpenVR) / WebXR worlds (+X right, +Y up, -Z forward): -Z forward -> +Y.
- ``OPENXR_TO_BLENDER``: the same matrix under the name the tracking conventions use.
- ``UNITY_TO_BLENDER``: Unity's left-handed Y-up world (+X right, +Y up, +Z forward) -> Blender,
  (x, y, z) -> (x, z, y): a swap of Y and Z, i.e. a reflection (det -1), its own inverse; Unity's
  +Z forward becomes +Y.

The inverse of each rotation is its transpose (``Y_UP_TO_Z_UP.T`` takes Z-up back to Y-up).
"""
from __future__ import annotations

import numpy as np

__all__ = ["Y_UP_TO_Z_UP", "OPENXR_TO_BLENDER", "UNITY_TO_BLENDER"]

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

OPENXR_TO_BLENDER = Y_UP_TO_Z_UP

UNITY_TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
