"""Headless batch conversion (the mmd_convert command function) and ``python -m model.convert``."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import model.tracking.recording  # noqa: F401
from blender_support import ROOT, TINY, synthetic_motion, write_recording

bpy = pytest.importorskip("bpy")


@pytest.mark.slow
def test_one_minute_recording_converts_headless_and_bad_files_are_skipped(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import anim, cli

    good = tmp_path / "in" / "minute.csv"
    good.parent.mkdir()
    write_recording(good, synthetic_motion(n=3601), rate_hz=60.0)  # 60 s at 60 fps, Unity axes, Quest poses
    bad = tmp_path / "in" / "garbage.csv"
    bad.write_text("not,a,recording\n1,2,3\n")
    missing = tmp_path / "in" / "missing.jsonl"
    out = tmp_path / "out"
    rc = cli.main([str(good), str(bad), str(missing), "-o", str(out), "--steps", "1", "--quiet"])
    text = capsys.readouterr()
    assert rc == 1, text.out + text.err
    table = text.out.splitlines()
    row = next(line for line in table if line.startswith("minute.csv"))
    assert " ok " in row and " 3601 " in row and "minute.blend" in row
    for name in ("garbage.csv", "missing.jsonl"):
        line = next(line for line in table if line.startswith(name))
        assert "FAILED" in line
        assert sum(name in e for e in text.err.splitlines()) == 1  # one error line per bad file
    assert "Traceback" not in text.err
    assert table[-1] == "1 converted, 2 failed"
    # the saved file holds the input empties and the keyed armature
    bpy.ops.wm.open_mainfile(filepath=str(out / "minute.blend"))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    curves = anim.action_fcurves(arm)
    assert arm.animation_data.action.name == "minute" and len(curves) == 98  # 22 quaternions, pelvis + root location, root turn
    assert all(len(c.keyframe_points) == 3601 for c in curves)
    assert len([o for o in bpy.data.objects if o.type == "EMPTY"]) == 3


def test_folder_input_fps_and_exports(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli

    src = tmp_path / "takes"
    src.mkdir()
    write_recording(src / "a.csv", synthetic_motion(n=121))
    write_recording(src / "b.jsonl", synthetic_motion(n=61, seed=3), fmt="jsonl", convention="openxr")
    (src / "notes.md").write_text("ignored")
    out = tmp_path / "out"
    rc = cli.main([str(src), "-o", str(out), "--fps", "30", "--export", "blend,fbx,npz", "--quiet", "--seed", "4",
                   "--convention", "auto", "--offsets", "quest"])
    text = capsys.readouterr()
    assert rc == 0, text.out + text.err
    assert sorted(p.name for p in out.iterdir()) == ["a.blend", "a.fbx", "a.npz", "b.blend", "b.fbx", "b.npz"]
    assert (out / "a.fbx").stat().st_size > 10_000
    npz = np.load(out / "a.npz")
    assert npz["poses"].shape == (61, 156) and float(npz["mocap_framerate"]) == 30.0
    row = next(line for line in text.out.splitlines() if line.startswith("a.csv"))
    assert " 61 " in row  # 2 s at 30 fps, both ends included
    assert text.out.splitlines()[-1] == "2 converted, 0 failed"


def test_bvh_export_reads_back_as_the_same_motion(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli
    from model.mocap import bvh
    write_recording(tmp_path / "w.csv", synthetic_motion(n=60))
    rc = cli.main([str(tmp_path / "w.csv"), "-o", str(tmp_path / "o"), "--export", "bvh", "--quiet"])
    text = capsys.readouterr()
    assert rc == 0, text.out + text.err
    b = bvh.read_bvh(tmp_path / "o" / "w.bvh")
    assert b.num_joints == 22 and b.names[0] == "pelvis" and abs(b.fps - 60) < 1e-6 and abs(b.num_frames - 60) <= 1
    pos, _ = bvh.forward_kinematics(b)
    knee, ankle = b.names.index("left_knee"), b.names.index("left_ankle")
    shin = np.linalg.norm(pos[:, ankle] - pos[:, knee], axis=-1)
    assert np.allclose(shin, shin[0], atol=1e-5) and 0.3 < shin[0] < 0.5  # rigid SMPL bones, metres


def test_usage_errors(addon, capsys):
    from mmd_blender import cli

    assert cli.main(["x.csv", "-o", "out", "--export", "obj"]) == 2
    assert "unknown export format" in capsys.readouterr().err
    assert cli.main(["x.csv", "-o", "out", "--variation", "2"]) == 2
    assert "--variation must be in 0..1, got 2" in capsys.readouterr().err
    assert cli.main([]) == 2
    assert cli.main(["--help"]) == 0


def test_command_is_registered(addon):
    """register() hands mmd_convert to Blender (invoked as blender -b -c mmd_convert)."""
    import mmd_blender

    assert mmd_blender._cli_handle is not None


def test_summary_table_format():
    from pathlib import Path

    from mmd_blender.cli import Row, summary_table

    t = summary_table([Row(Path("a.csv"), True, 10, 1.25, ["/x/a.blend"]), Row(Path("long_name.bvh"), error="bad")])
    lines = t.splitlines()
    assert lines[0].split() == ["file", "status", "frames", "time", "result"]
    assert lines[2].split() == ["a.csv", "ok", "10", "1.2s", "a.blend"]
    assert lines[3].split()[:2] == ["long_name.bvh", "FAILED"] and lines[3].endswith("bad")
    assert lines[-1] == "1 converted, 1 failed"


def test_model_convert_cli_writes_amass_npz(tmp_path):
    """python -m model.convert (no Blender): tracking file -> SMPL-H npz, here with an untrained model file."""
    from model.mocap import amass
    from model.nn.inference import Reconstructor
    from model.nn.weights import save_weights

    rec = Reconstructor.random(TINY)
    weights = save_weights(tmp_path / "tiny.safetensors", rec.model, rec.cfg, rec.mean, rec.std)
    write_recording(tmp_path / "rec.csv", synthetic_motion(n=90), rate_hz=60.0)
    out = tmp_path / "rec.npz"
    proc = subprocess.run([sys.executable, "-m", "model.convert", str(tmp_path / "rec.csv"), "-o", str(out),
                           "--weights", str(weights), "--device", "cpu", "--steps", "1"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = np.load(out)
    assert data["poses"].shape == (90, 156) and np.all(data["poses"][:, 66:] == 0)
    assert data["trans"].shape == (90, 3) and float(data["mocap_framerate"]) == 60.0
    assert np.all(data["betas"] == 0)
    back = amass.read_amass(out)
    assert back.num_frames == 90


@pytest.mark.slow
def test_model_convert_cli_bad_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("nothing useful\n")
    proc = subprocess.run([sys.executable, "-m", "model.convert", str(bad), "-o", str(tmp_path / "x.npz"),
                           "--device", "cpu"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "bad.csv" in lines[0]
