"""Import operators: tracking files, scene objects, T-pose calibration, AMASS ground truth."""
from __future__ import annotations

import math
import traceback
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ImportHelper

from .model_api import model
from . import pipeline, rig, takes

# Values are model.tracking.recording's (lower-cased); tests check they stay in its CONVENTIONS / UNITS / presets.
CONVENTION_ITEMS = [
    ("AUTO", "Auto", "Detect from the file (metadata header, else gravity and handedness)"),
    ("UNITY", "Unity", "Y-up, left-handed, +Z forward (Unity / Quest apps)"),
    ("OPENXR", "OpenXR", "Y-up, right-handed, -Z forward (OpenXR, SteamVR/OpenVR, WebXR)"),
    ("BLENDER", "Blender", "Z-up, right-handed; devices X right, Y forward, Z up"),
    ("BLENDER_XR", "Blender XR", "Z-up world, camera-style devices (X right, Y up, -Z forward)"),
]
OBJECT_CONVENTION_ITEMS = [item for item in CONVENTION_ITEMS if item[0] in ("BLENDER", "BLENDER_XR")]
UNIT_ITEMS = [("AUTO", "Auto", "Detect from the head-hand distance"), ("M", "Metres", ""),
              ("CM", "Centimetres", ""), ("MM", "Millimetres", "")]
TIME_UNIT_ITEMS = [("AUTO", "Auto", "Detect from the column name or sample spacing"), ("S", "Seconds", ""),
                   ("MS", "Milliseconds", ""), ("US", "Microseconds", ""), ("NS", "Nanoseconds", ""),
                   ("FRAMES", "Frames", "Frame numbers at the file's rate")]
OFFSET_ITEMS = [("NONE", "None", "The file already holds head and wrist joint poses"),
                ("QUEST", "Meta Quest", "Quest HMD + controller grip poses -> head and wrist joints"),
                ("INDEX", "Valve Index / Vive", "OpenVR HMD + raw controller poses -> head and wrist joints")]
# files: detect them by default (model/tracking/detect.py; the report says what was chosen)
FILE_OFFSET_ITEMS = [("AUTO", "Auto", "Detect from the file: header, joint or device poses, a calibration T-pose, "
                                      "device names, head-to-hand geometry"), *OFFSET_ITEMS]


def report_error(op: bpy.types.Operator, ex: BaseException, path: str | Path | None = None) -> set[str]:
    """One ERROR line in the report; a traceback on the console only for what looks like a bug."""
    op.report({"ERROR"}, pipeline.error_line(ex, path))
    if not pipeline.is_expected_error(ex):
        traceback.print_exception(ex)
    return {"CANCELLED"}


def _finish_import(context: bpy.types.Context, take: pipeline.Take) -> bpy.types.Collection:
    coll = takes.add_take(context.scene, take)
    context.scene.vr_mocap.take = coll
    return coll


class VRMOCAP_OT_import_tracking(bpy.types.Operator, ImportHelper):
    """Import a VR tracking recording (head + two controllers) as the input of Run MMD"""

    bl_idname = "vrmocap.import_tracking"
    bl_label = "Import Tracking"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filter_glob: bpy.props.StringProperty(default="*.csv;*.tsv;*.txt;*.jsonl;*.json;*.bvh", options={"HIDDEN"})
    convention: bpy.props.EnumProperty(name="Convention", items=CONVENTION_ITEMS, default="AUTO")
    units: bpy.props.EnumProperty(name="Units", items=UNIT_ITEMS, default="AUTO")
    time_units: bpy.props.EnumProperty(name="Time Units", items=TIME_UNIT_ITEMS, default="AUTO")
    offsets: bpy.props.EnumProperty(name="Offsets", items=FILE_OFFSET_ITEMS, default="AUTO")

    def loader_options(self) -> dict[str, object]:
        return {"convention": self.convention.lower(), "units": self.units.lower(),
                "time_units": self.time_units.lower(), "offsets": self.offsets.lower(), "fps": pipeline.MODEL_FPS}

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            take = pipeline.load_tracking_take(self.filepath, **self.loader_options())
            coll = _finish_import(context, take)
        except Exception as ex:
            return report_error(self, ex, self.filepath)
        for w in take.warnings:
            self.report({"WARNING"}, f"{Path(self.filepath).name}: {w}")
        if pipeline.detection_line(take):
            self.report({"INFO"}, f"Detected: {pipeline.detection_line(take)}")
        self.report({"INFO"}, f"Imported {take.num_frames} frames ({take.duration:.1f} s) into {coll.name}")
        return {"FINISHED"}


class VRMOCAP_OT_import_objects(bpy.types.Operator):
    """Use three animated scene objects (head, left and right controller) over the scene frame range"""

    bl_idname = "vrmocap.import_objects"
    bl_label = "Tracking From Objects"
    bl_options = {"REGISTER", "UNDO"}

    head: bpy.props.StringProperty(name="Head", description="Object following the headset")
    left: bpy.props.StringProperty(name="Left Hand", description="Object following the left controller")
    right: bpy.props.StringProperty(name="Right Hand", description="Object following the right controller")
    offsets: bpy.props.EnumProperty(name="Offsets", items=OFFSET_ITEMS, default="NONE")
    convention: bpy.props.EnumProperty(name="Axes", items=OBJECT_CONVENTION_ITEMS, default="BLENDER",
                                       description="How the objects' local axes sit on the devices")

    def invoke(self, context: bpy.types.Context, _event: bpy.types.Event) -> set[str]:
        s = context.scene.vr_mocap
        for prop, obj in (("head", s.head_object), ("left", s.left_object), ("right", s.right_object)):
            if not getattr(self, prop) and obj is not None:
                setattr(self, prop, obj.name)
        return context.window_manager.invoke_props_dialog(self)

    def draw(self, context: bpy.types.Context) -> None:
        for prop in ("head", "left", "right"):
            self.layout.prop_search(self, prop, context.scene, "objects")
        self.layout.prop(self, "offsets")
        self.layout.prop(self, "convention")

    def execute(self, context: bpy.types.Context) -> set[str]:
        scene = context.scene
        try:
            objs = []
            for prop in ("head", "left", "right"):
                name = getattr(self, prop)
                obj = scene.objects.get(name) if name else None
                if obj is None:
                    raise model.InputError(f"pick the {prop} object (got {name!r})" if name else f"pick the {prop} object")
                objs.append(obj)
            times, mats = sample_world_matrices(context, objs)
            take = pipeline.take_from_matrices(times, mats[:, 0], mats[:, 1], mats[:, 2], name=objs[0].name,
                                               source=f"scene objects {', '.join(o.name for o in objs)}",
                                               offsets=self.offsets.lower(),
                                               convention=self.convention.lower())
            takes_coll = takes.add_take(scene, take, frame_start=scene.frame_start)
            scene.vr_mocap.take = takes_coll
        except Exception as ex:
            return report_error(self, ex)
        self.report({"INFO"}, f"Sampled {take.num_frames} frames from {', '.join(o.name for o in objs)}")
        return {"FINISHED"}


def sample_world_matrices(context: bpy.types.Context, objects: list[bpy.types.Object],
                          fps: float = pipeline.MODEL_FPS) -> tuple[np.ndarray, np.ndarray]:
    """World matrices of objects over the scene frame range at ``fps`` (sub-frames), scale removed.

    Returns times (N,) in seconds from the start frame and matrices (N, len(objects), 4, 4).
    """
    scene = context.scene
    scene_fps = takes.scene_fps(scene)
    span = (scene.frame_end - scene.frame_start) / scene_fps
    if span <= 0:
        raise model.InputError("the scene frame range must span more than one frame")
    n = int(math.floor(span * fps + 1e-6)) + 1
    times = np.arange(n) / fps
    mats = np.empty((n, len(objects), 4, 4))
    keep = (scene.frame_current, scene.frame_subframe)
    try:
        for k, t in enumerate(times):
            f = scene.frame_start + t * scene_fps
            whole = math.floor(f)
            scene.frame_set(int(whole), subframe=float(f - whole))
            dg = context.evaluated_depsgraph_get()
            for i, obj in enumerate(objects):
                mats[k, i] = np.array(obj.evaluated_get(dg).matrix_world.normalized())
    finally:
        scene.frame_set(keep[0], subframe=keep[1])
    return times, mats


class VRMOCAP_OT_calibrate_tpose(bpy.types.Operator):
    """Re-derive the headset / controller offsets from a frame where the user stands in a T-pose"""

    bl_idname = "vrmocap.calibrate_tpose"
    bl_label = "Calibrate From T-Pose Frame"
    bl_options = {"REGISTER", "UNDO"}

    frame: bpy.props.IntProperty(name="Frame", description="Scene frame of the T-pose (default: current)",
                                 default=-1)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return takes.is_take(context.scene.vr_mocap.take)

    def execute(self, context: bpy.types.Context) -> set[str]:
        scene = context.scene
        coll = scene.vr_mocap.take
        try:
            if not takes.is_take(coll):
                raise model.InputError("no tracking take: import a tracking file first")
            take = takes.load(coll)
            frame = scene.frame_current if self.frame < 0 else self.frame
            index = round((frame - takes.frame_start_of(coll)) / takes.scene_fps(scene) * take.fps)
            new = pipeline.calibrate_take(take, index)
            takes.replace_take(coll, new, scene)
        except Exception as ex:
            return report_error(self, ex)
        self.report({"INFO"}, f"Calibrated {coll.name} from frame {frame}")
        return {"FINISHED"}


class VRMOCAP_OT_import_amass(bpy.types.Operator, ImportHelper):
    """Benchmark mode: import an AMASS .npz motion and synthesise the VR input from it"""

    bl_idname = "vrmocap.import_amass"
    bl_label = "Import AMASS Ground Truth"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: bpy.props.StringProperty(default="*.npz", options={"HIDDEN"})
    show_ground_truth: bpy.props.BoolProperty(name="Ground Truth Armature", default=True,
                                              description="Also add the original motion, to compare with")

    def execute(self, context: bpy.types.Context) -> set[str]:
        scene = context.scene
        made = []
        try:
            take = pipeline.load_motion_take(self.filepath)
            made.append(_finish_import(context, take))
            if self.show_ground_truth:
                gt = take.ground_truth
                res = model.Motion(gt.local_rot, gt.trans, float(gt.fps), source=take.name)
                rig.add_result(scene, res, name=f"{take.name} ground truth", proxy_mesh=scene.vr_mocap.proxy_mesh,
                               gender=gt.gender if gt.gender in ("male", "female", "neutral") else "male")
        except Exception as ex:
            for coll in made:
                takes.remove_collection(coll)
            return report_error(self, ex, self.filepath)
        self.report({"INFO"}, f"Imported {take.num_frames} frames of ground truth from {Path(self.filepath).name}")
        return {"FINISHED"}


CLASSES = (VRMOCAP_OT_import_tracking, VRMOCAP_OT_import_objects, VRMOCAP_OT_calibrate_tpose, VRMOCAP_OT_import_amass)


def menu_import(self: bpy.types.Menu, _context: bpy.types.Context) -> None:
    self.layout.operator(VRMOCAP_OT_import_tracking.bl_idname, text="VR Tracking for MMD (.csv, .jsonl, .bvh)")
    self.layout.operator(VRMOCAP_OT_import_amass.bl_idname, text="AMASS Ground Truth for MMD (.npz)")


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    _unregister_classes()
