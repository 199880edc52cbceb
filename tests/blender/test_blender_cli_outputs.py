"""mmd_convert never replaces an input, replaces existing outputs only with --overwrite (else NAME.001, ...),
lists every skipped path, refuses NaN weights before writing anything, and runs without registration."""
from __future__ import annotations

import hashlib
import os
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from blender_support import ROOT, TINY, run_blender_script, synthetic_motion, write_recording

bpy = pytest.importorskip("bpy")


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def _summary(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _gt(path: Path, n: int = 61) -> Path:
    from model.mocap import amass

    amass.write_amass(path, synthetic_motion(n=n, seed=2))
    return path


def test_converting_into_the_input_folder_leaves_every_input_byte_identical(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli

    d = tmp_path / "takes"
    d.mkdir()
    write_recording(d / "a.csv", synthetic_motion(n=61))
    _gt(d / "a.npz")  # the ground truth beside its recording: same stem, and .npz is the export format
    before = _digest(d)
    rc = cli.main([str(d), "-o", str(d), "--export", "npz", "--quiet", "--steps", "1"])
    text = capsys.readouterr()
    assert rc == 0, text.out + text.err
    after = _digest(d)
    assert {k: after[k] for k in before} == before  # every input byte-identical
    assert sorted(set(after) - set(before)) == ["a.001.npz", "a.002.npz"]
    lines = _summary(text.out)
    assert any(ln.startswith("a.csv") and "a.001.npz" in ln for ln in lines)
    assert any(ln.startswith("a.npz") and "a.002.npz" in ln for ln in lines)
    assert lines[-1] == "2 converted, 0 failed"


def test_reruns_write_new_names_unless_overwrite(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli

    write_recording(tmp_path / "w.csv", synthetic_motion(n=61))
    out = tmp_path / "out"
    args = [str(tmp_path / "w.csv"), "-o", str(out), "--export", "npz,bvh", "--quiet", "--steps", "1"]
    assert cli.main(args) == 0
    (out / "w.npz").write_bytes(b"an older result the user keeps")
    first = _digest(out)
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert _digest(out).items() >= first.items()  # nothing replaced
    assert sorted(_digest(out)) == ["w.001.bvh", "w.001.npz", "w.bvh", "w.npz"]
    assert "w.001.npz, w.001.bvh" in text
    assert cli.main(args + ["--overwrite"]) == 0
    assert sorted(_digest(out)) == ["w.001.bvh", "w.001.npz", "w.bvh", "w.npz"]  # no w.002: replaced
    assert np.load(out / "w.npz")["poses"].shape == (61, 156)


def test_skipped_paths_are_listed_with_the_reason(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli

    d = tmp_path / "in"
    d.mkdir()
    write_recording(d / "a.csv", synthetic_motion(n=61))
    (d / "notes.md").write_text("not a recording")
    (d / "folder.csv").mkdir()
    os.symlink("loop.csv", d / "loop.csv")  # a link to itself
    os.symlink("missing.jsonl", d / "gone.jsonl")
    rc = cli.main([str(d), "-o", str(tmp_path / "o"), "--export", "npz", "--quiet", "--steps", "1"])
    text = capsys.readouterr().out
    assert rc == 0, text
    rows = {ln.split()[0]: ln for ln in _summary(text)[2:-1]}
    assert " ok " in rows["a.csv"]
    assert "skipped" in rows["folder.csv"] and "a folder" in rows["folder.csv"]
    assert "skipped" in rows["loop.csv"] and "looping symbolic link" in rows["loop.csv"]
    assert "skipped" in rows["gone.jsonl"] and "broken" in rows["gone.jsonl"]
    assert "skipped" in rows["notes.md"] and "not an input type (.md" in rows["notes.md"]
    assert _summary(text)[-1] == "1 converted, 0 failed"


def test_nan_weights_are_refused_before_anything_is_written(addon, tmp_path, capsys):
    from mmd_blender import cli, pipeline
    from model.nn.inference import Reconstructor
    from model.nn.weights import save_weights

    rec = Reconstructor.random(TINY)
    with torch.no_grad():
        next(rec.model.parameters()).fill_(float("nan"))
    weights = save_weights(tmp_path / "nan.safetensors", rec.model, rec.cfg, rec.mean, rec.std)
    write_recording(tmp_path / "w.csv", synthetic_motion(n=61))
    out = tmp_path / "o"
    pipeline.clear_cache()
    rc = cli.main([str(tmp_path / "w.csv"), "-o", str(out), "--export", "npz,bvh", "--weights", str(weights),
                   "--device", "cpu", "--quiet"])
    text = capsys.readouterr()
    assert rc == 1
    err = [ln for ln in text.err.splitlines() if ln.strip()]
    assert len(err) == 1 and "nan.safetensors" in err[0] and "NaN" in err[0] and "Traceback" not in text.err
    assert not out.exists() or not any(out.iterdir())


def test_a_model_output_with_nan_fails_the_file_and_writes_nothing(addon, tiny_model, tmp_path, capsys,
                                                                    monkeypatch):
    from mmd_blender import cli

    monkeypatch.setattr(tiny_model, "mean", torch.full_like(tiny_model.mean, float("nan")))
    write_recording(tmp_path / "w.csv", synthetic_motion(n=61))
    out = tmp_path / "o"
    rc = cli.main([str(tmp_path / "w.csv"), "-o", str(out), "--export", "npz,bvh,blend", "--quiet", "--steps", "1"])
    text = capsys.readouterr()
    assert rc == 1
    row = next(ln for ln in text.out.splitlines() if ln.startswith("w.csv"))
    assert "FAILED" in row and "NaN" in row and "Traceback" not in text.err
    assert not any(out.iterdir())


def test_a_bad_ground_truth_is_named_not_the_input(addon, tiny_model, tmp_path, capsys):
    from mmd_blender import cli

    write_recording(tmp_path / "rec.csv", synthetic_motion(n=61))
    gt = _gt(tmp_path / "gt.npz")
    gt.write_bytes(gt.read_bytes()[:300])  # truncated
    rc = cli.main([str(tmp_path / "rec.csv"), "--gt", str(gt), "-o", str(tmp_path / "o"), "--quiet", "--no-render",
                   "--steps", "1"])
    text = capsys.readouterr()
    assert rc == 1
    row = next(ln for ln in text.out.splitlines() if ln.startswith("rec.csv"))
    assert "FAILED" in row and "ground truth" in row and "gt.npz" in row and "rec.csv:" not in row


@pytest.mark.slow
def test_cli_main_with_gt_works_without_registration(tmp_path):
    """cli.main from a plain script (add-on never registered): --gt used to fail on scene.vr_mocap after the whole run."""
    write_recording(tmp_path / "rec.csv", synthetic_motion(n=61))
    _gt(tmp_path / "gt.npz")
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        import bpy
        from mmd_blender import cli, pipeline
        from model.nn.inference import Reconstructor
        assert not hasattr(bpy.types.Scene, "vr_mocap")
        rec = Reconstructor.random({TINY!r}, seed=0, device="cpu")
        pipeline.reconstructor = lambda weights=None, device="auto": rec
        rc = cli.main([{str(tmp_path / 'rec.csv')!r}, "--gt", {str(tmp_path / 'gt.npz')!r}, "-o",
                       {str(tmp_path / 'o')!r}, "--quiet", "--no-render", "--steps", "1"])
        print("RC", rc)
    """)
    proc = run_blender_script(code, tmp_path)
    assert "RC 0" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (tmp_path / "o" / "rec_metrics.json").is_file() and (tmp_path / "o" / "rec_errors.csv").is_file()
