"""The end-to-end Blender benchmark (mmd_blender/dev/bench_blender.py) on a short recording, tiny model."""
from __future__ import annotations

import pytest

bpy = pytest.importorskip("bpy")


def test_end_to_end_stages_are_timed(addon):
    from blender_support import TINY
    from mmd_blender.dev import bench_blender

    out = bench_blender.e2e(1.0, config=TINY, steps=1)
    assert out["status"] == "ok" and out["frames"] == 61
    assert {"parse", "inference", "key_input_empties", "key_armature"} <= set(out["stages"])
    assert all(v >= 0 for v in out["stages"].values()) and out["total_s"] > 0
    assert out["keyframes"] == out["fcurves"] * 61 > 0
