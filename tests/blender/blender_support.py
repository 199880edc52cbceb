"""Shared helpers for the Blender tests (not collected): the tiny model config, synthetic motion, recordings,
a hermetic Blender subprocess. The fixtures (addon, scene, tiny_model) are in tests/blender/conftest.py.

This module does not import bpy (the fixtures import it when first used); each test module does
``bpy = pytest.importorskip("bpy")`` itself. Tests that install the built extension do it in a subprocess
with their own throwaway user folder.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import torch

from helpers import ROOT  # noqa: F401  (re-exported for the Blender tests)

TINY = {"latent": 16, "window": 32, "blocks": [1, 1, 1, 1, 1], "steps": 2}


def synthetic_motion(n: int = 120, fps: float = 60.0, seed: int = 0):
    """A smooth, plausible-ish SMPL motion: standing, turning, swinging limbs, walking forward."""
    from model.geom import rotations as R
    from model.geom.frames import Y_UP_TO_Z_UP
    from model.body.motion import Motion

    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float64) / fps
    amp = torch.rand(22, 3, generator=g, dtype=torch.float64) * 0.5
    phase = torch.rand(22, 3, generator=g, dtype=torch.float64) * 6.28
    aa = amp * torch.sin(2 * math.pi * 0.8 * t[:, None, None] + phase)
    local = R.axis_angle_to_matrix(aa)
    turn = R.axis_angle_to_matrix(torch.stack([torch.zeros(n), torch.zeros(n), 0.7 * t], -1).double())
    local[:, 0] = turn @ torch.as_tensor(Y_UP_TO_Z_UP) @ local[:, 0]
    trans = torch.stack([0.3 * t, -0.8 * t, 0.02 * torch.sin(6 * t)], -1)
    return Motion(local, trans, fps, source="synthetic")


def joint_transforms(motion) -> "np.ndarray":
    """(N, 3, 4, 4) FK head / left wrist / right wrist world transforms of a motion."""
    import numpy as np

    from model.body import skeleton
    pos, rot = skeleton.forward_kinematics(motion.local_rot, motion.trans, skeleton.rest_joints(dtype=torch.float64))
    idx = list(skeleton.SPARSE_JOINTS)
    m = np.zeros((pos.shape[0], 3, 4, 4))
    m[..., :3, :3] = rot[:, idx].numpy()
    m[..., :3, 3] = pos[:, idx].numpy()
    m[..., 3, 3] = 1
    return m


def write_recording(path, motion, **kw) -> "np.ndarray":
    """What a headset + controllers would log for the motion (default: Unity axes, 72 Hz, Quest offsets)."""
    from model.tracking import recording as tracking
    j = joint_transforms(motion)
    args = dict(fmt="csv", convention="unity", rate_hz=72.0, offsets="quest", fps=motion.fps)
    args.update(kw)
    tracking.write_device_recording(j[:, 0], j[:, 1], j[:, 2], str(path), **args)
    return j


def run_blender_script(code: str, tmp: Path, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """Run Python code with bpy in a fresh process whose Blender user folder is tmp/user (hermetic)."""
    env = dict(os.environ)
    for key, sub in (("BLENDER_USER_RESOURCES", "user"), ("XDG_CACHE_HOME", "cache"), ("TMPDIR", "tmp")):
        (tmp / sub).mkdir(parents=True, exist_ok=True)
        env[key] = str(tmp / sub)
    env.pop("PYTHONPATH", None)  # the installed extension must not see the repository's packages
    env["OMP_NUM_THREADS"] = "1"
    script = tmp / "script.py"
    script.write_text(code)
    return subprocess.run([sys.executable, str(script), *args], cwd=tmp, env=env, capture_output=True, text=True,
                          timeout=timeout)
