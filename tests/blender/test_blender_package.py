"""The built extension zip: Blender's validator accepts it, it installs into a throwaway user folder,
enables, and runs from its own vendored copy of the model package."""
from __future__ import annotations

import json
import tomllib
import zipfile
from pathlib import Path

import pytest

from blender_support import ROOT, TINY, run_blender_script

pytest.importorskip("bpy")  # the scripts below run in a Blender (bpy) subprocess

INSTALL_SCRIPT = r'''
import json, sys
import bpy, addon_utils

zip_path, out_path = sys.argv[1], sys.argv[2]
res = {}
res["install"] = sorted(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                                 enable_on_install=True))
name = "bl_ext.user_default.mmd_blender"
res["enabled"] = name in bpy.context.preferences.addons
res["operators"] = sorted(n for n in dir(bpy.ops.vrmocap))
prefs = bpy.context.preferences.addons[name].preferences
res["prefs_device"] = prefs.device
ext = sys.modules[name]
from importlib import import_module
deps = import_module(name + ".deps")
pipeline = import_module(name + ".pipeline")
res["vendored"] = deps.VENDORED
model = import_module(name + ".model_api").model
skeleton = model.skeleton
res["model_module"] = skeleton.__name__
res["rest_file"] = str(skeleton.rest_joints_file())
res["site_packages"] = str(import_module(name + ".preferences").owned_site_packages())

# a tiny end-to-end run inside the installed extension (untrained model, synthetic ground truth)
rec = model.Reconstructor.random(json.loads(sys.argv[3]), seed=0, device="cpu")
pipeline.reconstructor = lambda weights=None, device="auto": rec
torch = deps.require_torch()
Motion = model.Motion
local = torch.eye(3).repeat(90, 22, 1, 1)
local[:, 0] = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
motion = Motion(local, torch.zeros(90, 3), 60.0)
takes = import_module(name + ".takes")
take = pipeline.take_from_motion(motion, "synthetic", "synthetic.npz")
bpy.context.scene.vr_mocap.take = takes.add_take(bpy.context.scene, take)
res["run"] = sorted(bpy.ops.vrmocap.run(steps=1))
res["actions"] = sorted(a.name for a in bpy.data.actions)
cli = import_module(name + ".cli")
res["cli_missing_file"] = cli.main(["/nonexistent/take.csv", "-o", out_path, "--quiet"])
res["top_level_model_imported"] = "model" in sys.modules
json.dump(res, open(out_path + "/result.json", "w"))
'''


@pytest.fixture(scope="module")
def built_zip(tmp_path_factory) -> Path:
    from mmd_blender.dev import package

    return package.build(tmp_path_factory.mktemp("dist"))


def test_zip_layout_and_manifest(built_zip):
    with zipfile.ZipFile(built_zip) as z:
        names = set(z.namelist())
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    assert {"__init__.py", "blender_manifest.toml", "ops_run.py", "cli.py", "model/__init__.py",
            "model/body/skeleton.py", "model/nn/inference.py", "model/nn/ops/scan_kernel.c",
            "model/data/smpl_rest_joints.json", "model_api.py"} <= names
    # runtime code only, selected by folder: no training, dataset, benchmark or development modules
    assert not any(n.startswith(("model/train/", "model/bench/", "model/corpus/", "dev/")) for n in names)
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    weights = ROOT / "assets" / "mmd_weights.safetensors"
    assert ("assets/mmd_weights.safetensors" in names) == weights.is_file()
    assert manifest["id"] == "mmd_blender" and manifest["schema_version"] == "1.0.0"
    assert manifest["blender_version_min"] == "4.2.0"
    assert "SPDX:MIT" in manifest["license"] and "CC BY-NC 4.0" in manifest["tagline"]
    assert manifest["permissions"]["files"] == "Import/export tracking and animation files"
    assert manifest["permissions"]["network"] == "Download PyTorch when you press Install PyTorch"


def test_blender_validator_rejects_a_bad_manifest(tmp_path):
    from mmd_blender.dev import package

    src = package.stage(tmp_path / "stage", with_weights=False)
    text = (src / "blender_manifest.toml").read_text().replace('tagline = "', 'tagline = "Ends with a dot.')
    text = text.replace('(weights: CC BY-NC 4.0)"', '(weights: CC BY-NC 4.0)."')
    (src / "blender_manifest.toml").write_text(text)
    with pytest.raises(RuntimeError, match="tagline"):
        package.build_zip(src, tmp_path / "out")


@pytest.mark.slow
def test_zip_installs_enables_and_runs_from_the_vendored_model(built_zip, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    proc = run_blender_script(INSTALL_SCRIPT, tmp_path, str(built_zip), str(out), json.dumps(TINY))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert res["install"] == ["FINISHED"] and res["enabled"]
    assert {"run", "import_tracking", "import_objects", "import_amass", "calibrate_tpose",
            "install_torch", "check_torch"} <= set(res["operators"])
    assert res["prefs_device"] == "AUTO"
    assert res["vendored"] and res["model_module"] == "bl_ext.user_default.mmd_blender.model.body.skeleton"
    assert str(tmp_path / "user") in res["rest_file"] and "mmd_blender/model/data" in res["rest_file"]
    assert res["site_packages"].startswith(str(tmp_path / "user"))
    assert res["run"] == ["FINISHED"] and "synthetic" in res["actions"]
    assert res["cli_missing_file"] == 1
    assert not res["top_level_model_imported"]


NO_TORCH_SCRIPT = r'''
import importlib.abc, json, sys


class NoTorch(importlib.abc.MetaPathFinder):
    """Make torch unimportable, as in a stock Blender."""

    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, NoTorch())
import bpy
from importlib import import_module

zip_path, out_path = sys.argv[1], sys.argv[2]
res = {"install": sorted(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                                   enable_on_install=True))}
name = "bl_ext.user_default.mmd_blender"
res["enabled"] = name in bpy.context.preferences.addons
res["torch_available"] = import_module(name + ".deps").torch_info().available
errors = {}
for op, kw in (("run", {}), ("import_tracking", {"filepath": out_path + "/x.csv"}),
               ("import_amass", {"filepath": out_path + "/x.npz"})):
    try:
        getattr(bpy.ops.vrmocap, op)(**kw)
        errors[op] = "no error"
    except RuntimeError as ex:
        errors[op] = str(ex)
res["errors"] = errors
res["cli"] = import_module(name + ".cli").main([out_path + "/x.csv", "-o", out_path, "--quiet"])
json.dump(res, open(out_path + "/result.json", "w"))
'''


def test_without_torch_every_operator_says_so(built_zip, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    proc = run_blender_script(NO_TORCH_SCRIPT, tmp_path, str(built_zip), str(out))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert res["install"] == ["FINISHED"] and res["enabled"] and not res["torch_available"]
    for op, msg in res["errors"].items():
        msg = msg.strip()
        assert msg.startswith("Error: PyTorch is not available") and "Install PyTorch" in msg, (op, msg)
        assert "\n" not in msg and "Traceback" not in msg, op
    assert res["cli"] == 1
    assert "PyTorch is not available" in proc.stderr and "Traceback" not in proc.stderr
