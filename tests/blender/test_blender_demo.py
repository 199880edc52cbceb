"""The demo writes a .blend and a Workbench render of the reconstructed body."""
from __future__ import annotations

import numpy as np
import pytest

import model.tracking.recording  # noqa: F401
from blender_support import synthetic_motion, write_recording

bpy = pytest.importorskip("bpy")


@pytest.mark.slow
def test_demo_writes_blend_and_png(addon, tmp_path, capsys):
    from mmd_blender.dev import demo

    rec = tmp_path / "quest.csv"
    write_recording(rec, synthetic_motion(n=90))
    out = tmp_path / "out"
    assert demo.main(["-i", str(rec), "-o", str(out), "--random", "--size", "160x90", "--steps", "1"]) == 0
    printed = capsys.readouterr().out
    assert str(out / "demo.blend") in printed and str(out / "demo.png") in printed
    img = bpy.data.images.load(str(out / "demo.png"))
    assert tuple(img.size) == (160, 90)
    px = np.empty(160 * 90 * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    rgb = px.reshape(-1, 4)[:, :3]
    assert rgb.std() > 0.02  # not a blank frame: body, floor and background differ
    bpy.ops.wm.open_mainfile(filepath=str(out / "demo.blend"))
    names = {o.type for o in bpy.data.objects}
    assert {"ARMATURE", "MESH", "CAMERA", "EMPTY"} <= names
    assert bpy.context.scene.render.engine == "BLENDER_WORKBENCH" and bpy.context.scene.camera is not None


def test_demo_missing_input_is_one_line(addon, tmp_path, capsys):
    from mmd_blender.dev import demo

    assert demo.main(["-i", str(tmp_path / "nope.csv"), "-o", str(tmp_path), "--random"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.csv" in err[0]
