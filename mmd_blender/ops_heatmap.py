"""Ground truth and heatmap operators: benchmark in one click, import a ground truth for a result,
re-score, jump to the worst frame, export the errors (CSV) and the summary (JSON)."""
from __future__ import annotations

from pathlib import Path

import bpy
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import ghost, heatmap, pipeline, preferences, rig, takes
from .ops_import import report_error
from .ops_run import RunOptions, VRMOCAP_OT_run, _action_name
from .model_api import model

GT_GLOB = "*.npz;*.bvh"


def _take_ghost(scene: bpy.types.Scene, coll: bpy.types.Collection) -> bpy.types.Object | None:
    for obj in ghost.ghosts(scene):
        if obj.get("mmd_take") == coll:
            return obj
    return None


def _motion_of(obj: bpy.types.Object) -> object:
    """The exact motion kept on an armature (rig.store_motion) as a model.body.motion.Motion."""
    from . import deps

    stored = rig.stored_motion(obj)
    if stored is None:
        raise model.InputError(f"{obj.name} keeps no motion to score (made by an older version: run MMD again)")
    res, _start = stored
    torch = deps.require_torch()
    betas = torch.tensor(list(obj["mmd_betas"]), dtype=torch.float32) if "mmd_betas" in obj.keys() else None
    return model.Motion(res.local_rot, res.trans, res.fps,
                                              gender=str(obj.get("mmd_file_gender", "male")), betas=betas,
                                              source=str(obj.get("mmd_source", obj.name)))


def _select(context: bpy.types.Context, obj: bpy.types.Object) -> None:
    for o in context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj


class VRMOCAP_OT_benchmark(bpy.types.Operator, ImportHelper):
    """Benchmark mode in one click: load a ground-truth motion (AMASS .npz or full-body BVH), synthesise
    the headset and controller tracking from it, reconstruct, and show both bodies with the error heatmap"""

    bl_idname = "vrmocap.benchmark"
    bl_label = "Benchmark Ground Truth"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default=GT_GLOB, options={"HIDDEN"})

    def execute(self, context: bpy.types.Context) -> set[str]:
        scene = context.scene
        made = []
        try:
            take = pipeline.load_motion_take(self.filepath)
            coll = takes.add_take(scene, take)
            made.append(coll)
            scene.vr_mocap.take = coll
            s = scene.vr_mocap
            _rb, body, notes = heatmap.bodies(take.ground_truth, preferences.settings(context).smpl_models)
            for w in notes:
                self.report({"WARNING"}, w)
            g = ghost.add_ghost(scene, take.ground_truth, name=f"{take.name} ground truth",
                                frame_start=takes.frame_start_of(coll), proxy_mesh=s.proxy_mesh,
                                wire=s.ghost_wire, in_front=s.ghost_in_front, body=body)
            made.append(g.users_collection[0])
            g["mmd_take"] = coll
        except Exception as ex:
            for c in made:
                takes.remove_collection(c)
            return report_error(self, ex, self.filepath)
        # the reconstruction runs like Run MMD (modal with progress in the UI, synchronous headless)
        try:
            if bpy.app.background or context.window is None:
                return bpy.ops.vrmocap.run_compare(take=coll.name)
            return bpy.ops.vrmocap.run_compare("INVOKE_DEFAULT", take=coll.name)
        except RuntimeError as ex:  # its own report, re-raised by bpy.ops in background mode
            self.report({"ERROR"}, " ".join(str(ex).replace("Error:", "").split()))
            return {"CANCELLED"}


class VRMOCAP_OT_run_compare(RunOptions, bpy.types.Operator):
    """Reconstruct a ground-truth take and score it against its ghost (heatmap, metrics)"""

    bl_idname = "vrmocap.run_compare"
    bl_label = "Run MMD and Compare"
    bl_options = {"REGISTER", "UNDO"}
    # Run MMD's options (RunOptions) and its worker / modal machinery, reused as they are (a registered
    # operator cannot be subclassed: Blender then refuses the parent's poll); only preparing and finishing differ.

    _job = None
    _timer = None
    poll = VRMOCAP_OT_run.poll
    execute = VRMOCAP_OT_run.execute
    invoke = VRMOCAP_OT_run.invoke
    modal = VRMOCAP_OT_run.modal
    cancel = VRMOCAP_OT_run.cancel
    _fill_from_scene = VRMOCAP_OT_run._fill_from_scene
    _end = VRMOCAP_OT_run._end
    _status = VRMOCAP_OT_run._status

    def _prepare(self, context: bpy.types.Context):
        job = VRMOCAP_OT_run._prepare(self, context)
        coll = bpy.data.collections.get(self.take) if self.take else context.scene.vr_mocap.take
        self._coll = coll
        self._ghost = _take_ghost(context.scene, coll)
        if self._ghost is None:
            raise model.InputError(f"{coll.name} has no ground-truth ghost to compare with (use Benchmark Ground Truth)")
        # the ghost keeps the ground truth exactly: the model gets model.eval.evaluate's protocol input
        self._take.ground_truth = _motion_of(self._ghost)
        return job

    def _finish(self, context: bpy.types.Context, job) -> set[str]:
        if job.error is not None or job.cancel_event.is_set():
            return VRMOCAP_OT_run._finish(self, context, job)
        scene = context.scene
        result = job.result[1]  # (result, raw, calibration, report): the benchmark scores the model's own output
        try:
            start = takes.frame_start_of(self._coll)
            evaluation = pipeline.evaluate_result(result, self._take.ground_truth)
            recon_body = None
            if preferences.settings(context).smpl_models:
                recon_body, _gt_body, notes = heatmap.bodies(self._take.ground_truth,
                                                             preferences.settings(context).smpl_models)
                evaluation.warnings += notes
            obj, _action = rig.add_result(scene, result, name=_action_name(self._take), frame_start=start,
                                          proxy_mesh=scene.vr_mocap.proxy_mesh, body=recon_body,
                                          rig_options=rig.SMPL_RIG)  # the benchmark compares SMPL joints
            heatmap.attach(scene, obj, self._ghost, evaluation, start, source=self._take.source)
        except Exception as ex:
            return report_error(self, ex)
        _select(context, obj)
        heatmap.show_in_viewports(context)
        for w in evaluation.warnings:
            self.report({"WARNING"}, w)
        m = evaluation.metrics
        self.report({"INFO"}, f"MMD: {obj.name} against {self._ghost.name}: MPJPE {m['mpjpe']:.2f} cm, "
                              f"MPJRE {m['mpjre']:.2f} deg, jitter {m['jitter']:.2f}")
        return {"FINISHED"}


class VRMOCAP_OT_import_ground_truth(bpy.types.Operator, ImportHelper):
    """Import a ground-truth motion (AMASS .npz or full-body BVH) as a ghost armature aligned with the
    active reconstruction, and score the reconstruction against it"""

    bl_idname = "vrmocap.import_ground_truth"
    bl_label = "Import Ground Truth"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default=GT_GLOB, options={"HIDDEN"})
    reconstruction: bpy.props.StringProperty(
        name="Reconstruction", description="Armature to score (default: the active one, or the scene's only one)")

    def execute(self, context: bpy.types.Context) -> set[str]:
        scene = context.scene
        made = []
        try:
            recon = _target_reconstruction(context, self.reconstruction)
            motion = pipeline.load_ground_truth(self.filepath)
            stored = rig.stored_motion(recon) if recon is not None else None
            start = stored[1] if stored is not None else float(scene.frame_current)
            s = scene.vr_mocap
            body = None
            if preferences.settings(context).smpl_models:
                _rb, body, notes = heatmap.bodies(motion, preferences.settings(context).smpl_models)
                for w in notes:
                    self.report({"WARNING"}, w)
            g = ghost.add_ghost(scene, motion, name=f"{Path(self.filepath).stem} ground truth", frame_start=start,
                                proxy_mesh=s.proxy_mesh, wire=s.ghost_wire, in_front=s.ghost_in_front, body=body)
            made.append(g.users_collection[0])
            if recon is not None:
                if stored is None:
                    raise model.InputError(f"{recon.name} keeps no motion to score (made by an older version)")
                evaluation = pipeline.evaluate_result(stored[0], motion)
                heatmap.attach(scene, recon, g, evaluation, start, source=str(self.filepath))
                heatmap.show_in_viewports(context)
                for w in evaluation.warnings:
                    self.report({"WARNING"}, w)
        except Exception as ex:
            for c in made:
                takes.remove_collection(c)
            return report_error(self, ex, self.filepath)
        if recon is None:
            self.report({"INFO"}, f"Imported {g.name} (no reconstruction to score yet)")
        else:
            m = heatmap.metrics_of(recon)
            self.report({"INFO"}, f"{recon.name} against {g.name}: MPJPE {m['mpjpe']:.2f} cm")
        return {"FINISHED"}


def _target_reconstruction(context: bpy.types.Context, name: str) -> bpy.types.Object | None:
    """The armature to score: named, else the active one (or its parent), else the scene's only result."""
    scene = context.scene
    if name:
        obj = scene.objects.get(name)
        if obj is None or obj.type != "ARMATURE":
            raise model.InputError(f"no armature named {name!r}")
        return obj
    obj = context.active_object
    for cand in (obj, getattr(obj, "parent", None)):
        if cand is not None and cand.type == "ARMATURE" and cand.get(ghost.ROLE) != "ground_truth" \
                and rig.MOTION_PROP in cand.keys():
            return cand
    found = [o for o in scene.objects if o.type == "ARMATURE" and o.get(ghost.ROLE) != "ground_truth"
             and rig.MOTION_PROP in o.keys()]
    return found[0] if len(found) == 1 else None


class VRMOCAP_OT_compare(bpy.types.Operator):
    """Score a reconstruction against a ground-truth ghost again (heatmap, metrics)"""

    bl_idname = "vrmocap.compare"
    bl_label = "Score Against Ground Truth"
    bl_options = {"REGISTER", "UNDO"}

    reconstruction: bpy.props.StringProperty(name="Reconstruction", description="Default: the active armature")
    ground_truth: bpy.props.StringProperty(name="Ground Truth", description="Default: its ghost, or the only one")

    def execute(self, context: bpy.types.Context) -> set[str]:
        scene = context.scene
        try:
            recon = _target_reconstruction(context, self.reconstruction)
            if recon is None:
                raise model.InputError("select the reconstruction armature to score")
            if self.ground_truth:
                gt = scene.objects.get(self.ground_truth)
                if gt is None or gt.get(ghost.ROLE) != "ground_truth":
                    raise model.InputError(f"no ground-truth armature named {self.ground_truth!r}")
            else:
                gt = ghost.ghost_of(recon)
                if gt is None:
                    found = ghost.ghosts(scene)
                    if len(found) != 1:
                        raise model.InputError("pick the ground truth to compare with")
                    gt = found[0]
            stored = rig.stored_motion(recon)
            if stored is None:
                raise model.InputError(f"{recon.name} keeps no motion to score")
            evaluation = pipeline.evaluate_result(stored[0], _motion_of(gt))
            heatmap.attach(scene, recon, gt, evaluation, stored[1], source=str(gt.get("mmd_source", "")))
            heatmap.show_in_viewports(context)
        except Exception as ex:
            return report_error(self, ex)
        self.report({"INFO"}, f"{recon.name}: MPJPE {evaluation.metrics['mpjpe']:.2f} cm")
        return {"FINISHED"}


class VRMOCAP_OT_jump_worst_frame(bpy.types.Operator):
    """Go to the frame with the highest mean joint error"""

    bl_idname = "vrmocap.jump_worst_frame"
    bl_label = "Jump to Worst Frame"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return context.scene is not None and heatmap.active_heatmap(context) is not None

    def execute(self, context: bpy.types.Context) -> set[str]:
        obj = heatmap.active_heatmap(context)
        if obj is None:
            self.report({"ERROR"}, "no heatmap in the scene")
            return {"CANCELLED"}
        s = heatmap.summary_of(obj)
        frame = heatmap.scene_frame(obj, context.scene, int(s["worst_frame"]))
        context.scene.frame_set(frame)
        self.report({"INFO"}, f"Frame {frame}: mean error {s['worst_frame_cm']:.2f} cm")
        return {"FINISHED"}


class _HeatmapExport(ExportHelper):
    """File export of the active heatmap: a subclass sets filename_ext, suffix and write()."""

    suffix = ""

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return context.scene is not None and heatmap.active_heatmap(context) is not None

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        obj = heatmap.active_heatmap(context)
        if obj is not None and not self.filepath:
            stem = bpy.path.clean_name(obj.name.removeprefix("MMD "))
            self.filepath = str(Path(bpy.path.abspath("//") or Path.home()) / f"{stem}{self.suffix}{self.filename_ext}")
        return super().invoke(context, event)

    def write(self, context: bpy.types.Context) -> Path:
        raise NotImplementedError

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            path = self.write(context)
        except Exception as ex:
            return report_error(self, ex, self.filepath)
        self.report({"INFO"}, f"Wrote {path}")
        return {"FINISHED"}


class VRMOCAP_OT_export_errors(bpy.types.Operator, _HeatmapExport):
    """Export the per-frame per-joint position errors (cm) as CSV"""

    bl_idname = "vrmocap.export_errors"
    bl_label = "Export Errors (CSV)"
    filename_ext = ".csv"
    suffix = "_errors"
    filter_glob: bpy.props.StringProperty(default="*.csv", options={"HIDDEN"})

    def write(self, context: bpy.types.Context) -> Path:
        return heatmap.export_csv(heatmap.active_heatmap(context), context.scene, self.filepath)


class VRMOCAP_OT_export_summary(bpy.types.Operator, _HeatmapExport):
    """Export the take's metrics (model.eval.evaluate's keys), worst joints and frames as JSON"""

    bl_idname = "vrmocap.export_summary"
    bl_label = "Export Summary (JSON)"
    filename_ext = ".json"
    suffix = "_summary"
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})

    def write(self, context: bpy.types.Context) -> Path:
        return heatmap.export_json(heatmap.active_heatmap(context), self.filepath)


CLASSES = (VRMOCAP_OT_benchmark, VRMOCAP_OT_run_compare, VRMOCAP_OT_import_ground_truth, VRMOCAP_OT_compare,
           VRMOCAP_OT_jump_worst_frame, VRMOCAP_OT_export_errors, VRMOCAP_OT_export_summary)


def menu_import(self: bpy.types.Menu, _context: bpy.types.Context) -> None:
    self.layout.operator(VRMOCAP_OT_benchmark.bl_idname, text="Benchmark Ground Truth for MMD (.npz, .bvh)")


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    heatmap.register()


def unregister() -> None:
    heatmap.unregister()
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    _unregister_classes()
