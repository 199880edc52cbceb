"""Living beside other add-ons and on the Extensions Platform: no shared sidebar tab, operator prefix or
property names (mmd_tools, the MikuMikuDance add-on, also calls its tab "MMD"), File > Export entries,
online access honoured, user files only in the extension's user folder, a platform build Blender accepts."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

from blender_support import ROOT, TINY, synthetic_motion

bpy = pytest.importorskip("bpy")

# what mmd_tools registers (its sidebar tab and RNA properties), for the clash checks
MMD_TOOLS_CATEGORY = "MMD"
MMD_TOOLS_OBJECT_PROPS = ("mmd_type", "mmd_root", "mmd_rigid", "mmd_joint", "mmd_camera")


def _our_panels():
    import mmd_blender.panels as panels

    return [c for c in panels.CLASSES]


def test_no_sidebar_tab_operator_prefix_or_property_is_shared_with_mmd_tools(addon):
    class MMDTOOLS_PT_stub(bpy.types.Panel):  # what mmd_tools' sidebar panels look like
        bl_idname = "MMDTOOLS_PT_stub"
        bl_label = "MMD Tools stub"
        bl_space_type = "VIEW_3D"
        bl_region_type = "UI"
        bl_category = MMD_TOOLS_CATEGORY

        def draw(self, context):
            self.layout.label(text="stub")

    bpy.utils.register_class(MMDTOOLS_PT_stub)
    try:
        theirs = {c.bl_category for c in bpy.types.Panel.__subclasses__()
                  if getattr(c, "bl_idname", "").startswith("MMDTOOLS_") and hasattr(c, "bl_category")}
        ours = {getattr(c, "bl_category", None) for c in _our_panels()}
        assert theirs == {MMD_TOOLS_CATEGORY} and not ours & theirs, (ours, theirs)
        assert all(c.bl_space_type == "VIEW_3D" for c in _our_panels())
    finally:
        bpy.utils.unregister_class(MMDTOOLS_PT_stub)
    import mmd_blender

    ops = [c for m in mmd_blender._modules() for c in getattr(m, "CLASSES", ()) if issubclass(c, bpy.types.Operator)]
    assert ops and not any(c.bl_idname.split(".")[0] in ("mmd", "mmd_tools") for c in ops)
    assert not hasattr(bpy.types.Scene, "mmd") and hasattr(bpy.types.Scene, "vr_mocap")
    for prop in MMD_TOOLS_OBJECT_PROPS:
        assert prop not in bpy.types.Object.bl_rna.properties.keys() or not hasattr(bpy.types.Object, prop)


def test_result_armatures_use_no_mmd_tools_property_names(scene):
    from mmd_blender import rig

    obj, _ = rig.add_result(scene, synthetic_motion(n=20), name="names", proxy_mesh=True)
    for o in (obj, *obj.children):
        assert not set(o.keys()) & set(MMD_TOOLS_OBJECT_PROPS), sorted(o.keys())


def test_file_export_entries_write_amass_and_bvh(scene, tmp_path):
    from mmd_blender import ops_export, rig
    from model.mocap import amass, bvh

    assert ops_export.menu_export in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    motion = synthetic_motion(n=30)
    obj, _ = rig.add_result(scene, motion, name="exp", proxy_mesh=False)
    bpy.context.view_layer.objects.active = obj
    npz, bvh_path = tmp_path / "m.npz", tmp_path / "m.bvh"
    assert bpy.ops.vrmocap.export_amass(filepath=str(npz)) == {"FINISHED"}
    assert bpy.ops.vrmocap.export_bvh(filepath=str(bvh_path)) == {"FINISHED"}
    back = amass.read_amass(npz)
    assert back.num_frames == 30 and np.allclose(back.trans.numpy(), motion.trans.numpy(), atol=1e-6)
    b = bvh.read_bvh(bvh_path)
    assert b.num_joints == 22 and b.names[0] == "pelvis"


def test_install_pytorch_refuses_offline_and_starts_nothing(addon, monkeypatch):
    from mmd_blender import ops_prefs

    started = []
    monkeypatch.setattr(ops_prefs.subprocess, "Popen", lambda *a, **k: started.append(a))
    assert not bpy.app.online_access  # bpy as a module runs offline unless told otherwise
    with pytest.raises(RuntimeError, match="online access is disabled"):
        bpy.ops.vrmocap.install_torch()
    assert started == []


@pytest.fixture(scope="module")
def platform_zip(tmp_path_factory) -> Path:
    from mmd_blender.dev import package

    return package.build(tmp_path_factory.mktemp("platform"), platform=True)


def test_platform_build_is_gpl_with_cc0_assets_only(platform_zip):
    with zipfile.ZipFile(platform_zip) as z:
        names = set(z.namelist())
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"] and "website" not in manifest
    assert sorted(n for n in names if n.startswith("assets/")) == ["assets/body_mesh.LICENSE.txt", "assets/body_mesh.npz"]
    assert "network" in manifest["permissions"]  # Install PyTorch, only with online access allowed
    # the self-hosted build keeps its licences and has no website field either
    full = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert "website" not in full and "SPDX:CC-BY-NC-4.0" in full["license"]


FILES_SCRIPT = r'''
import json, sys
import bpy
from importlib import import_module

zip_path, out_path, tiny = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
res = {"install": sorted(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                                   enable_on_install=True))}
name = "bl_ext.user_default.mmd_blender"
pipeline = import_module(name + ".pipeline")
model = import_module(name + ".model_api").model
rec = model.Reconstructor.random(tiny, seed=0, device="cpu")
pipeline.reconstructor = lambda weights=None, device="auto": rec
res["no_weights"] = import_module(name + ".deps").bundled_weights() is None
res["kernel_cache"] = __import__("os").environ.get("MMD_KERNEL_CACHE", "")
res["user_dir"] = bpy.utils.extension_path_user(name, create=False)
cli = import_module(name + ".cli")
res["cli"] = cli.main([out_path + "/rec.csv", "-o", out_path + "/converted", "--quiet", "--device", "cpu"])
json.dump(res, open(out_path + "/result.json", "w"))
'''


@pytest.mark.slow
def test_platform_build_installs_and_writes_only_into_its_user_folder(platform_zip, tmp_path):
    """Install, convert a recording (the CPU scan kernel gets compiled and cached): nothing lands in HOME
    or the XDG cache; the add-on's own files are in extension_path_user."""
    from blender_support import write_recording

    out = tmp_path / "out"
    out.mkdir()
    write_recording(out / "rec.csv", synthetic_motion(n=90), rate_hz=60.0)
    env = dict(os.environ)
    for key, sub in (("BLENDER_USER_RESOURCES", "user"), ("XDG_CACHE_HOME", "cache"), ("HOME", "home"),
                     ("TMPDIR", "tmp")):
        (tmp_path / sub).mkdir()
        env[key] = str(tmp_path / sub)
    env.pop("PYTHONPATH", None)
    env.pop("MMD_KERNEL_CACHE", None)
    env["OMP_NUM_THREADS"] = "1"
    script = tmp_path / "script.py"
    script.write_text(FILES_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(platform_zip), str(out), json.dumps(TINY)], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert res["install"] == ["FINISHED"] and res["no_weights"] and res["cli"] == 0
    assert res["kernel_cache"].startswith(res["user_dir"]) and res["user_dir"].startswith(str(tmp_path / "user"))
    stray = [str(p.relative_to(tmp_path)) for sub in ("home", "cache") for p in (tmp_path / sub).rglob("*") if p.is_file()]
    assert stray == [], stray
    assert any(Path(res["kernel_cache"]).glob("scan_*")), "the compiled kernel is kept in the user folder"
