"""Test-suite root. The folders mirror the code: geom/ body/ mocap/ tracking/ corpus/ nn/ (nn/ops/) eval/
train/ bench/ test model/<same>; blender/ holds every test that needs bpy (the mmd_blender add-on and the
Blender side of the heatmaps); tests at this level check the repository as a whole (test_layers.py).
Fixtures live in conftest.py files, shared bpy-free helpers in helpers.py (``from helpers import ROOT``),
Blender-only helpers in blender/blender_support.py; no test module imports another. tests/data/ holds
the checked-in fixture files (helpers.DATA, or the data_dir fixture). Test basenames are unique across
folders (no __init__.py files; pytest's default "prepend" import mode imports each file by its basename).

Lanes:
    python build.py test                          everything (Blender tests included; minutes)
    pytest -m "not slow and not blender"          the fast lane (< 30 s; needs no bpy: the blender modules skip)
    pytest tests/<folder>                         one area, e.g. pytest tests/mocap

Markers (declared in pyproject.toml):
    blender   needs bpy: applied to everything under tests/blender/ by tests/blender/conftest.py
    slow      takes more than ~2 s
    cuda      needs a CUDA GPU: skipped here when torch sees none
"""
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
for _p in (str(TESTS), str(ROOT)):  # ROOT first: `import model` / `import mmd_blender`; tests/: `import helpers`
    if _p not in sys.path:
        sys.path.insert(0, _p)

from helpers import DATA, SAMPLES, SHARED  # noqa: E402,F401  (kept here for old `conftest.ROOT`-style users)


@pytest.hookimpl(tryfirst=True)  # before the -m deselection
def pytest_collection_modifyitems(config, items):
    cuda_items = [it for it in items if it.get_closest_marker("cuda")]
    if not cuda_items:
        return
    import torch

    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="needs a CUDA GPU (torch.cuda.is_available() is False)")
        for it in cuda_items:
            it.add_marker(skip)


@pytest.fixture(scope="session")
def samples_dir() -> Path:
    if not SAMPLES.is_dir():
        pytest.skip(f"{SAMPLES} not present")
    return SAMPLES


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """tests/data (fixtures files checked into the repository)."""
    return DATA
