"""Where the package's files are: bundled data beside the code, assets and splits beside the package.

In a checkout `model/` sits in the repository root (assets/, splits/ beside it); in the built extension it
is vendored as `mmd_blender/model/` with `mmd_blender/assets/` beside it, so the same relative paths hold.
"""
from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
DATA_DIR = PACKAGE_DIR / "data"              # smpl_rest_joints.json (copied in by build.py)
ASSETS_DIR = PACKAGE_DIR.parent / "assets"   # bundled weights, body mesh, sample recording
SPLITS_DIR = PACKAGE_DIR.parent / "splits"   # dataset split files (development checkout only)
