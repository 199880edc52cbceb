"""Fixtures for the Blender tests, and the `blender` marker on everything collected under tests/blender/.

bpy can be imported once per process, so the add-on (from the development checkout) is registered once
and each test starts from an empty file. Nothing here imports bpy at import time: without bpy, each test
module's own ``pytest.importorskip("bpy")`` skips it, and ``-m "not blender"`` deselects the rest.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # `import blender_support` from the test modules
    sys.path.insert(0, str(HERE))

from blender_support import TINY  # noqa: E402


@pytest.hookimpl(tryfirst=True)  # before the -m deselection
def pytest_collection_modifyitems(config, items):
    # this hook sees the whole session's items: mark only the ones under tests/blender/
    for item in items:
        if HERE in Path(str(item.path)).resolve().parents:
            item.add_marker(pytest.mark.blender)


@pytest.fixture(scope="session")
def addon():
    """The development add-on, registered once for the whole session."""
    bpy = pytest.importorskip("bpy")
    import mmd_blender

    if not hasattr(bpy.types.Scene, "vr_mocap"):
        mmd_blender.register()
    torch.set_num_threads(1)
    return mmd_blender


@pytest.fixture
def scene(addon):
    """An empty file at 60 fps, current frame 1."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base = 60, 1.0
    sc.frame_start = sc.frame_current = 1
    return sc


@pytest.fixture
def tiny_model(monkeypatch, addon):
    """Every reconstructor the add-on asks for is an untrained tiny model (fast, deterministic)."""
    from mmd_blender import pipeline
    from model.nn.inference import Reconstructor

    rec = Reconstructor.random(TINY, seed=0, device="cpu")
    calls = []

    def fake(weights=None, device="auto"):
        calls.append((weights, device))
        return rec

    monkeypatch.setattr(pipeline, "reconstructor", fake)
    rec.calls = calls
    return rec
