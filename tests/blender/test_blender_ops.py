"""Operators in headless Blender: Run MMD (twice, cancelled, failing), error reports, preferences plumbing."""
from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

from blender_support import synthetic_motion

bpy = pytest.importorskip("bpy")

ALL_OPERATORS = ("import_tracking", "import_objects", "calibrate_tpose", "import_amass", "run", "install_torch",
                 "check_torch")


def add_ground_truth_take(scene, n: int = 200):
    from mmd_blender import pipeline, takes

    take = pipeline.take_from_motion(synthetic_motion(n=n), "walk", "/data/walk.npz")
    coll = takes.add_take(scene, take)
    scene.vr_mocap.take = coll
    return coll


def datablock_counts() -> dict[str, int]:
    return {k: len(getattr(bpy.data, k)) for k in ("actions", "objects", "armatures", "meshes", "collections")}


def keys_of(action) -> np.ndarray:
    from mmd_blender import anim, rig

    obj = next(o for o in bpy.data.objects if o.animation_data and o.animation_data.action == action)
    names = rig.bone_names(obj)
    return np.concatenate([anim.read_channels(anim.action_fcurves(obj), f'pose.bones["{n}"].rotation_quaternion', 4)[1]
                           for n in (names[0], names[20])], axis=1)  # pelvis, left wrist


def test_operators_registered(addon):
    for name in ALL_OPERATORS:
        assert getattr(bpy.ops.vrmocap, name).idname() == f"VRMOCAP_OT_{name}"
    for name in ALL_OPERATORS:
        cls = getattr(bpy.types, f"VRMOCAP_OT_{name}")
        if name not in ("install_torch", "check_torch"):
            assert {"REGISTER", "UNDO"} <= set(cls.bl_options), name


def test_take_is_shown_and_stored(scene):
    from mmd_blender import takes

    coll = add_ground_truth_take(scene, n=90)
    empties = sorted(o.name for o in coll.objects)
    assert empties == ["walk head", "walk left", "walk right"]
    head = takes.empty_for(coll, "head")
    scene.frame_set(1 + 45)
    dg = bpy.context.evaluated_depsgraph_get()
    stored = takes.load(coll)
    assert stored.num_frames == 90 and stored.fps == 60.0 and stored.kind == "ground_truth"
    assert np.allclose(np.array(head.evaluated_get(dg).matrix_world), stored.joints[45, 0], atol=1e-5)
    assert tuple(stored.sparse().shape) == (90, 54) and stored.devices is None


def test_run_twice_keeps_both_results(scene, tiny_model):
    add_ground_truth_take(scene)
    scene.frame_current = 10
    before = datablock_counts()
    assert bpy.ops.vrmocap.run(steps=2, seed=0) == {"FINISHED"}
    first = bpy.data.actions["walk"]
    first_keys = keys_of(first)
    first_obj = bpy.context.view_layer.objects.active
    assert first_obj.type == "ARMATURE" and first_obj.animation_data.action == first
    assert first_obj.users_collection[0].name.startswith("MMD walk")
    assert scene.frame_end >= 10 + 199
    # nothing selected: a second Run makes a second armature (with its rig selected it would add an action)
    first_obj.select_set(False)
    bpy.context.view_layer.objects.active = None
    assert bpy.ops.vrmocap.run(steps=2, seed=1) == {"FINISHED"}
    second_obj = bpy.context.view_layer.objects.active
    assert second_obj != first_obj and second_obj.animation_data.action.name == "walk.001"
    assert first_obj.animation_data.action == first and np.array_equal(keys_of(first), first_keys)
    after = datablock_counts()
    assert after["actions"] == before["actions"] + 2 and after["armatures"] == before["armatures"] + 2
    assert after["collections"] == before["collections"] + 2
    # keyed from the current frame, one key per scene frame
    frames = [kp.co[0] for kp in first_obj.animation_data.action.layers[0].strips[0]
              .channelbag(first_obj.animation_data.action_slot).fcurves[0].keyframe_points]
    assert frames[0] == 10 and frames[-1] == 10 + 199
    assert tiny_model.calls[-1][0] is None and tiny_model.calls[-1][1].lower() == "auto"


def test_run_options_from_panel_and_operator(scene, tiny_model, monkeypatch):
    from mmd_blender import pipeline

    add_ground_truth_take(scene, n=64)
    seen = {}
    real = pipeline.reconstruct

    def spy(take, rec, **kw):
        seen.update(kw)
        return real(take, rec, **kw)

    monkeypatch.setattr(pipeline, "reconstruct", spy)
    scene.vr_mocap.steps, scene.vr_mocap.seed, scene.vr_mocap.overlap, scene.vr_mocap.device = 3, 7, 4, "CPU"
    scene.vr_mocap.variation = 0.5
    assert bpy.ops.vrmocap.run() == {"FINISHED"}
    assert (seen["steps"], seen["seed"], seen["overlap"], seen["temperature"]) == (3, 7, 4, 0.5)
    assert tiny_model.calls[-1][1].lower() == "cpu"
    # operator values win; 0 / -1 = the model's defaults
    assert bpy.ops.vrmocap.run(steps=0, overlap=-1, seed=2, variation=-1) == {"FINISHED"}
    assert (seen["steps"], seen["seed"], seen["overlap"], seen["temperature"]) == (None, 2, None, None)


def test_cancel_leaves_no_half_written_action(scene, tiny_model, monkeypatch):
    """The cancel event is set while the model runs (as Esc does): the run stops and writes nothing."""
    add_ground_truth_take(scene, n=1200)  # ~45 windows: several batches, so a batch boundary to stop at
    real_run = tiny_model.run
    stopped = {}

    def run(sparse, *, cancel=None, progress=None, **kw):
        def progress_then_cancel(done, total):
            if progress:
                progress(done, total)
            if done >= 1:
                cancel.set()  # what the modal operator's Esc handler does

        try:
            return real_run(sparse, cancel=cancel, progress=progress_then_cancel, **kw)
        except BaseException as ex:
            stopped["by"] = type(ex).__name__
            raise

    monkeypatch.setattr(tiny_model, "run", run)
    before = datablock_counts()
    assert bpy.ops.vrmocap.run(steps=2) == {"CANCELLED"}
    assert stopped["by"] == "Cancelled"
    assert datablock_counts() == before


def test_failure_while_writing_removes_partial_result(scene, tiny_model, monkeypatch):
    from mmd_blender import rig

    add_ground_truth_take(scene, n=64)
    before = datablock_counts()

    def broken_mesh(obj, coll):
        raise ValueError("disk full")

    monkeypatch.setattr(rig, "add_proxy_mesh", broken_mesh)
    with pytest.raises(RuntimeError, match="disk full"):
        bpy.ops.vrmocap.run()
    assert datablock_counts() == before


def test_run_without_take_is_one_clear_error(scene, tiny_model):
    with pytest.raises(RuntimeError) as err:
        bpy.ops.vrmocap.run()
    msg = str(err.value).strip()
    assert "no tracking take" in msg and "\n" not in msg and "Traceback" not in msg


def test_missing_torch_is_reported_by_every_operator(scene, monkeypatch, tmp_path):
    from mmd_blender import deps

    coll = add_ground_truth_take(scene, n=40)
    bad = tmp_path / "rec.csv"
    bad.write_text("time,head_pos_x\n0,1\n")
    npz = tmp_path / "gt.npz"
    np.savez(npz, poses=np.zeros((2, 156)))

    def no_torch():
        raise deps.MissingTorch("PyTorch is not available: open Preferences > Add-ons > MMD for Blender and "
                                "press Install PyTorch")

    monkeypatch.setattr(deps, "require_torch", no_torch)
    calls = {
        "run": lambda: bpy.ops.vrmocap.run(),
        "import_tracking": lambda: bpy.ops.vrmocap.import_tracking(filepath=str(bad)),
        "import_amass": lambda: bpy.ops.vrmocap.import_amass(filepath=str(npz)),
        "calibrate_tpose": lambda: bpy.ops.vrmocap.calibrate_tpose(frame=1),
        "import_objects": lambda: bpy.ops.vrmocap.import_objects(head=coll.objects[0].name, left=coll.objects[1].name,
                                                             right=coll.objects[2].name),
    }
    for name, call in calls.items():
        with pytest.raises(RuntimeError) as err:
            call()
        msg = str(err.value).strip()
        assert "PyTorch is not available" in msg and "Install PyTorch" in msg, name
        assert msg.count("\n") == 0 and "Traceback" not in msg, name


def test_device_that_is_not_there_is_reported(scene, tiny_model, monkeypatch):
    import torch

    add_ground_truth_take(scene, n=40)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(RuntimeError, match="not available here"):
        bpy.ops.vrmocap.run(device="CUDA")


def test_pip_command_construction(addon, tmp_path):
    from mmd_blender import deps, ops_prefs

    cmd = deps.pip_install_command(tmp_path / "sp", variant="CPU", python="/blender/python")
    assert cmd[:4] == ["/blender/python", "-m", "pip", "install"]
    assert cmd[cmd.index("--target") + 1] == str(tmp_path / "sp")
    assert "torch" in cmd and "safetensors" in cmd and "numpy" not in cmd
    assert cmd[cmd.index("--extra-index-url") + 1] == deps.TORCH_CPU_INDEX
    assert "--extra-index-url" not in deps.pip_install_command(tmp_path, variant="DEFAULT")
    with pytest.raises(ValueError):
        deps.pip_install_command(tmp_path, variant="ROCM")
    cmds = ops_prefs.install_commands(tmp_path / "sp", "CPU", python=sys.executable)
    assert cmds[-1][:3] == [sys.executable, "-m", "pip"]


def test_site_packages_paths(addon, tmp_path):
    from mmd_blender import deps, preferences

    venv = tmp_path / "venv"
    sp = venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    sp.mkdir(parents=True)
    assert deps.site_packages_of(venv) == sp
    assert deps.site_packages_of(sp) == sp
    assert deps.site_packages_of(tmp_path / "nope") is None
    owned = preferences.owned_site_packages(create=True)
    preferences.activate_paths()
    assert owned.is_dir() and str(owned) in sys.path
    try:
        assert deps.add_to_sys_path(sp) and not deps.add_to_sys_path(sp)
        assert sys.path[-1] == str(sp)  # appended: Blender's own numpy stays first
    finally:
        deps.remove_from_sys_path(sp)
    info = deps.torch_info()
    assert info.available and info.version.startswith("2.")


def test_job_runs_on_a_thread_and_cancels():
    from mmd_blender.jobs import Job

    main = threading.get_ident()

    def work(progress, cancel):
        for i in range(100):
            progress(i + 1, 100)
            if cancel.is_set():
                raise KeyboardInterrupt("stopped")
            time.sleep(0.005)
        return threading.get_ident()

    job = Job(work).start()
    while job.progress[0] < 3:
        time.sleep(0.002)
    job.cancel()
    assert job.wait(5)
    assert isinstance(job.error, KeyboardInterrupt) and job.progress[0] < 100
    ok = Job(lambda p, c: threading.get_ident()).start()
    assert ok.wait(5) and ok.result != main and ok.error is None
    here = Job(lambda p, c: threading.get_ident()).run_here()
    assert here.done and here.result == main


class _Recorder:
    """Stands in for the window manager / workspace / area of an interactive session."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        return lambda *a, **k: self.calls.append((name, a))


def _modal_harness(scene, job, take):
    """The interactive Run MMD operator's modal logic, driven by hand (timers never fire headless)."""
    from types import SimpleNamespace

    from mmd_blender.ops_run import VRMOCAP_OT_run

    class Harness:
        modal = VRMOCAP_OT_run.modal
        _end = VRMOCAP_OT_run._end
        _finish = VRMOCAP_OT_run._finish
        _status = staticmethod(VRMOCAP_OT_run._status)

        def report(self, kind, msg):
            self.reports.append((set(kind), msg))

    h = Harness()
    h.reports, h._job, h._timer, h._take = [], job, object(), take
    wm, ws, area = _Recorder(), _Recorder(), _Recorder()
    ctx = SimpleNamespace(scene=scene, view_layer=bpy.context.view_layer, window_manager=wm, workspace=ws,
                          area=area)
    return h, ctx, wm, ws


@pytest.mark.parametrize("press_esc", [False, True])
def test_modal_progress_and_escape(scene, tiny_model, press_esc):
    from types import SimpleNamespace

    from mmd_blender import jobs, pipeline, takes

    coll = add_ground_truth_take(scene, n=1200)
    take = takes.load(coll)
    gate = threading.Event()

    def work(progress, cancel):
        def slow(done, total):
            progress(done, total)
            gate.wait(5)  # hold the worker until the test has looked at the progress

        return pipeline.run_take(take, tiny_model, steps=1, progress=slow, cancel=cancel)

    job = jobs.Job(work).start()
    h, ctx, wm, ws = _modal_harness(scene, job, take)
    timer_handle = h._timer
    timer, esc = SimpleNamespace(type="TIMER", value="NOTHING"), SimpleNamespace(type="ESC", value="PRESS")
    before = datablock_counts()
    while job.progress[1] == 0:
        time.sleep(0.005)
    assert h.modal(ctx, timer) == {"PASS_THROUGH"}  # still running: the UI keeps handling events
    assert any(c[0] == "progress_update" for c in wm.calls)
    assert any(c[0] == "status_text_set" and c[1][0] and "Esc to cancel" in c[1][0] for c in ws.calls)
    if press_esc:
        assert h.modal(ctx, esc) == {"RUNNING_MODAL"} and job.cancel_event.is_set()
    gate.set()
    result = None
    for _ in range(2000):
        result = h.modal(ctx, timer)
        if result != {"PASS_THROUGH"}:
            break
        time.sleep(0.005)
    assert ("progress_end", ()) in wm.calls and ("event_timer_remove", (timer_handle,)) in wm.calls
    assert ws.calls[-1] == ("status_text_set", (None,))  # status bar restored
    if press_esc:
        assert result == {"CANCELLED"} and datablock_counts() == before
        assert any("cancelled" in m for _, m in h.reports)
    else:
        assert result == {"FINISHED"} and datablock_counts()["actions"] == before["actions"] + 1
