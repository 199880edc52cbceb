"""Run MMD: reconstruct the full body from the active take on a worker thread, then key a new armature.

Interactive: a modal operator polls the worker with an event timer, so the UI keeps redrawing; progress
shows in the status bar and the header, Esc cancels. Headless (blender -b, scripts): the same job runs
synchronously, since timers never fire there. Blender data is only written on the main thread, after
the model has finished, so a cancelled or failed run leaves nothing behind.
"""
from __future__ import annotations

from pathlib import Path

import bpy

from .model_api import model
from . import deps, jobs, pipeline, preferences, rig, takes
from .ops_import import report_error
from .properties import RUN_DEVICE_ITEMS, VARIATION_HELP

_RUN_OPTIONS = ("steps", "seed", "overlap", "variation", "device")


class RunOptions:
    """The options of a model run (a mixin: Run MMD and Run MMD and Compare share them)."""

    take: bpy.props.StringProperty(name="Take", description="Take collection (default: the active take)")
    steps: bpy.props.IntProperty(name="Steps", default=0, min=0, description="Diffusion steps (0: model default)")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0)
    overlap: bpy.props.IntProperty(name="Window Overlap", default=-1, min=-1,
                                   description="Frames shared by consecutive windows (-1: model default)")
    variation: bpy.props.FloatProperty(name="Variation", default=-1.0, min=-1.0, max=1.0, precision=2,
                                       description=VARIATION_HELP)
    device: bpy.props.EnumProperty(name="Device", items=RUN_DEVICE_ITEMS, default="PREFS")


class VRMOCAP_OT_run(RunOptions, bpy.types.Operator):
    """Reconstruct a full-body SMPL animation from the active tracking take (Esc cancels)"""

    bl_idname = "vrmocap.run"
    bl_label = "Run MMD"
    bl_options = {"REGISTER", "UNDO"}

    _job = None  # jobs.Job while running (a plain attribute: annotations here would be read as properties)
    _timer = None

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return context.scene is not None and hasattr(context.scene, "vr_mocap")

    # ---- setup shared by both paths

    def _fill_from_scene(self, context: bpy.types.Context) -> None:
        """Options not given to the operator come from the panel (Scene.vr_mocap)."""
        s = context.scene.vr_mocap
        for name in _RUN_OPTIONS:
            if not self.properties.is_property_set(name):
                setattr(self, name, getattr(s, name))

    def _prepare(self, context: bpy.types.Context) -> jobs.Job:
        """Validate everything that can fail fast, then build the job (not started)."""
        deps.require_torch()
        scene = context.scene
        coll = bpy.data.collections.get(self.take) if self.take else scene.vr_mocap.take
        if self.take and coll is None:
            raise model.InputError(f"no collection named {self.take!r}")
        if not takes.is_take(coll):
            raise model.InputError("no tracking take: import a tracking file (or objects) first")
        take = takes.load(coll)
        prefs = preferences.settings(context)
        device = prefs.device if self.device == "PREFS" else self.device
        deps.require_torch()
        model.resolve_device(device)
        steps = self.steps or None
        overlap = None if self.overlap < 0 else self.overlap
        temperature = None if self.variation < 0 else self.variation
        seed = self.seed
        weights = prefs.weights or None
        self._take = take
        s = scene.vr_mocap
        active = context.view_layer.objects.active if context.view_layer else None
        self._target = active if s.onto_selected and rig.is_ours(active) else None
        finish = pipeline.Finish(calibrate=s.calibrate, height=s.performer_height or None, feet=s.feet, pin=s.pin,
                                 smooth_s=s.smooth_sigma if s.smooth else 0.0)
        if self._target is not None:  # keyed for that rig's own skeleton
            finish.scale, finish.height = rig.scale_of(self._target), None

        def work(progress, cancel):
            rec = pipeline.reconstructor(weights, device)
            return pipeline.run_take(take, rec, finish, steps=steps, seed=seed, overlap=overlap,
                                     temperature=temperature, progress=progress, cancel=cancel)

        return jobs.Job(work, name="mmd-run")

    def _finish(self, context: bpy.types.Context, job: jobs.Job) -> set[str]:
        """Main thread: turn the job's outcome into scene data or a report."""
        if job.error is not None:
            if isinstance(job.error, pipeline.cancelled_type()) or job.cancel_event.is_set():
                self.report({"WARNING"}, "MMD cancelled: nothing was written")
                return {"CANCELLED"}
            return report_error(self, job.error)
        if job.cancel_event.is_set():
            self.report({"WARNING"}, "MMD cancelled: nothing was written")
            return {"CANCELLED"}
        result, raw, cal, report = job.result
        scene = context.scene
        s = scene.vr_mocap
        keys = {"in_place": s.in_place, "reduce_tol": s.key_tolerance if s.reduce_keys else None,
                "raw": raw if raw is not result else None, "raw_action": s.smooth or s.reduce_keys}
        try:
            name = _action_name(self._take)
            target = getattr(self, "_target", None)
            if target is not None and target.name in scene.objects:
                obj = target
                action = rig.key_result(scene, obj, result, name=name, **keys)
            else:
                obj, action = rig.add_result(scene, result, name=name, proxy_mesh=s.proxy_mesh,
                                             rig_options={"naming": s.naming.lower(), "root": s.root_bone}, **keys)
        except Exception as ex:
            return report_error(self, ex)
        for line in pipeline.finish_lines(self._take, result, cal, report):
            if line.startswith("warning:"):
                self.report({"WARNING"}, line[len("warning: "):])
            else:
                self.report({"INFO"}, f"MMD: {line}")
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"MMD: {action.name} on {obj.name}, {len(result.trans)} frames at {result.fps:g} fps")
        return {"FINISHED"}

    # ---- synchronous path (scripts, background mode)

    def execute(self, context: bpy.types.Context) -> set[str]:
        self._fill_from_scene(context)
        try:
            job = self._prepare(context)
        except Exception as ex:
            return report_error(self, ex)
        return self._finish(context, job.run_here())

    # ---- interactive path

    def invoke(self, context: bpy.types.Context, _event: bpy.types.Event) -> set[str]:
        if bpy.app.background or context.window is None:
            return self.execute(context)
        self._fill_from_scene(context)
        try:
            self._job = self._prepare(context)
        except Exception as ex:
            return report_error(self, ex)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 1000)
        wm.modal_handler_add(self)
        self._job.start()
        self._status(context, "MMD: loading the model... (Esc to cancel)")
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            if not job.cancel_event.is_set():
                job.cancel()
                self._status(context, "MMD: cancelling...")
            return {"RUNNING_MODAL"}
        if event.type == "TIMER":
            done, total = job.progress
            if total and not job.cancel_event.is_set():
                context.window_manager.progress_update(int(1000 * done / total))
                self._status(context, f"MMD: {self._take.name} step {done}/{total} "
                                      f"({100 * done // total}%), Esc to cancel")
            if job.done:
                return self._end(context)
        return {"PASS_THROUGH"}

    def _end(self, context: bpy.types.Context) -> set[str]:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        self._status(context, None)
        return self._finish(context, self._job)

    def cancel(self, context: bpy.types.Context) -> None:
        """Blender is closing the operator (e.g. file load): stop the worker and wait for it."""
        if self._job is not None:
            self._job.cancel()
            self._job.wait(5.0)
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        context.window_manager.progress_end()
        self._status(context, None)

    @staticmethod
    def _status(context: bpy.types.Context, text: str | None) -> None:
        if context.workspace is not None:
            context.workspace.status_text_set(text)
        if context.area is not None:
            context.area.header_text_set(text)


def _action_name(take: pipeline.Take) -> str:
    """Actions are named after the input file (Blender adds .001, .002 ... so nothing is overwritten)."""
    src = take.source
    if src and not src.startswith("scene objects"):
        return Path(src).stem
    return take.name


CLASSES = (VRMOCAP_OT_run,)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
