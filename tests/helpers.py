"""Shared, bpy-free helpers for the tests (not collected: the name does not start with test_).

tests/conftest.py puts the repository root and tests/ on sys.path, so a test does ``from helpers import ROOT``.
Fixtures live in conftest.py files; Blender-only helpers live in tests/blender/blender_support.py.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
DATA = TESTS / "data"
SHARED = ROOT.parent / "shared"
SAMPLES = SHARED / "data" / "samples"


def random_rot(n, seed=0):
    """n random rotation matrices (float64), reproducible by seed."""
    import torch

    from model.geom import rotations as R

    g = torch.Generator().manual_seed(seed)
    return R.axis_angle_to_matrix(torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.5)


def synthetic_smpl_model(path: Path, kind: str = "smpl", seed: int = 0) -> dict[str, np.ndarray]:
    """A tiny SMPL-format model (the .npz layout of the real files): a cube per joint, 24 joints
    (22 body + 2 hands), mixed weights near the joints, random shape directions, no pose correctives."""
    from model.body import skeleton

    rng = np.random.default_rng(seed)
    rest = skeleton.rest_joints("male").double().numpy()
    parents = list(skeleton.PARENTS) + [20, 21]
    joints = np.concatenate([rest, rest[[20, 21]] + [[0.08, 0, 0], [-0.08, 0, 0]]])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * 0.02
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    v, f, w = [], [], []
    jreg = np.zeros((24, 24 * 8))
    for j in range(24):
        base = 8 * j
        v += list(joints[j] + corners)
        for q in quads:
            f += [(base + q[0], base + q[1], base + q[2]), (base + q[0], base + q[2], base + q[3])]
        for k in range(8):
            row = np.zeros(24)
            p = parents[j]
            if k % 2 and p >= 0:
                row[j], row[p] = 0.7, 0.3
            else:
                row[j] = 1.0
            w.append(row)
        jreg[j, base:base + 8] = 1.0 / 8
    n = len(v)
    kintree = np.array([[4294967295] + parents[1:], list(range(24))], dtype=np.int64)
    data = {"v_template": np.asarray(v), "f": np.asarray(f, dtype=np.uint32),
            "shapedirs": rng.normal(scale=0.01, size=(n, 3, 10)), "posedirs": np.zeros((n, 3, 207)),
            "J_regressor": jreg, "weights": np.asarray(w), "kintree_table": kintree}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **data)
    return data
