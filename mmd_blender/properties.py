"""Per-scene settings (Scene.vr_mocap): the active take, the run options the panel shows, the picked objects,
the heatmap's colour range and map, the ground-truth ghost's display, and the legend's colours."""
from __future__ import annotations

import bpy

from . import retarget_props, takes
from .preferences import DEVICE_ITEMS
from .model_api import model

RUN_DEVICE_ITEMS = [("PREFS", "Preferences", "Use the device set in the add-on preferences"), *DEVICE_ITEMS]
VARIATION_HELP = ("Sampler noise scale: 0 gives one result whatever the seed (the most accurate), 1 the "
                  "diffusion's full variety, a different motion per seed (-1: the model's default)")
COLORMAP_ITEMS = [("VIRIDIS", "Viridis", "Perceptual, dark blue (low error) to yellow (high)"),
                  ("INFERNO", "Inferno", "Perceptual, black (low error) to pale yellow (high)")]
LEGEND_STEPS = 8  # colour boxes in the panel's legend


def _heatmap_update(_self: "VRMocapSceneSettings", context: bpy.types.Context) -> None:
    from . import heatmap

    heatmap.update_scene(context.scene)


def _ghost_update(self: "VRMocapSceneSettings", context: bpy.types.Context) -> None:
    from . import ghost

    for obj in ghost.ghosts(context.scene):
        ghost.set_display(obj, wire=self.ghost_wire, in_front=self.ghost_in_front)


def legend_colour(settings: "VRMocapSceneSettings", k: int) -> tuple[float, float, float]:
    """sRGB colour of legend box k: the map at the middle of that box's value range."""
    c = model.colormap.apply((k + 0.5) / LEGEND_STEPS, 0.0, 1.0, settings.heatmap_colormap.lower())
    return float(c[0]), float(c[1]), float(c[2])


def _legend_prop(k: int) -> bpy.props.FloatVectorProperty:
    # the setter ignores edits: the boxes only display the map
    return bpy.props.FloatVectorProperty(name=f"Legend {k}", subtype="COLOR_GAMMA", size=3, min=0.0, max=1.0,
                                         get=lambda self: legend_colour(self, k), set=lambda self, value: None,
                                         description="Colour of this error range (display only)")


def _is_take(_self: "VRMocapSceneSettings", coll: bpy.types.Collection) -> bool:
    return takes.is_take(coll)


def _is_object(_self: "VRMocapSceneSettings", obj: bpy.types.Object) -> bool:
    return obj.type != "ARMATURE"


class VRMocapSceneSettings(bpy.types.PropertyGroup):
    take: bpy.props.PointerProperty(name="Take", type=bpy.types.Collection, poll=_is_take,
                                    description="The imported tracking Run MMD reconstructs")
    steps: bpy.props.IntProperty(name="Steps", default=0, min=0, soft_max=1000,
                                 description="Diffusion steps (0: the model's default)")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0, description="Random seed of the sampler")
    overlap: bpy.props.IntProperty(name="Window Overlap", default=-1, min=-1, soft_max=196,
                                   description="Frames shared by consecutive windows (-1: the model's default)")
    variation: bpy.props.FloatProperty(name="Variation", default=-1.0, min=-1.0, max=1.0, precision=2,
                                       description=VARIATION_HELP)
    device: bpy.props.EnumProperty(name="Device", items=RUN_DEVICE_ITEMS, default="PREFS")
    proxy_mesh: bpy.props.BoolProperty(name="Body Mesh", default=True,
                                       description="Add a simple skinned body mesh so the result renders")
    head_object: bpy.props.PointerProperty(name="Head", type=bpy.types.Object, poll=_is_object)
    left_object: bpy.props.PointerProperty(name="Left Hand", type=bpy.types.Object, poll=_is_object)
    right_object: bpy.props.PointerProperty(name="Right Hand", type=bpy.types.Object, poll=_is_object)
    heatmap_min: bpy.props.FloatProperty(name="Min", default=0.0, min=0.0, soft_max=50.0, precision=1,
                                         update=_heatmap_update, description="Error (cm) at the bottom of the map")
    heatmap_max: bpy.props.FloatProperty(name="Max", default=15.0, min=0.1, soft_max=100.0, precision=1,
                                         update=_heatmap_update, description="Error (cm) at the top of the map")
    heatmap_colormap: bpy.props.EnumProperty(name="Colour Map", items=COLORMAP_ITEMS, default="VIRIDIS",
                                             update=_heatmap_update)
    heatmap_bones: bpy.props.BoolProperty(name="Colour Bones", default=True, update=_heatmap_update,
                                          description="Colour the reconstruction's bones by their error too")
    ghost_wire: bpy.props.BoolProperty(name="Wire Ghost", default=False, update=_ghost_update,
                                       description="Show the ground truth as wireframe")
    ghost_in_front: bpy.props.BoolProperty(name="Ghost In Front", default=True, update=_ghost_update,
                                           description="Draw the ground-truth armature in front of everything")
    benchmark_compare: bpy.props.BoolProperty(
        name="Ground Truth Armature", default=True,
        description="Benchmark: also add the ground truth as a ghost armature and score the result against it")
    # performer, cleanup and rig (pipeline.Finish, rig.create_armature / write_motion)
    calibrate: bpy.props.BoolProperty(name="Fit Performer Size", default=True,
                                      description="Scale the SMPL skeleton to the performer (from the head's standing "
                                                  "height, a T-pose, or the height typed in) so the feet reach the floor")
    performer_height: bpy.props.FloatProperty(name="Height", default=0.0, min=0.0, soft_max=2.2, unit="LENGTH",
                                              description="The performer's standing height (0: from the tracking)")
    feet: bpy.props.BoolProperty(name="Plant Feet", default=True,
                                 description="Find foot contacts, pin planted feet with leg IK, keep the floor")
    pin: bpy.props.BoolProperty(name="Follow Head & Hands", default=True,
                                description="Head and wrists exactly on the tracking (arm IK)")
    smooth: bpy.props.BoolProperty(name="Smooth", default=False,
                                   description="Zero-phase low-pass on rotations and root (the raw result is kept)")
    smooth_sigma: bpy.props.FloatProperty(name="Sigma", default=0.03, min=0.005, max=1.0, unit="TIME_ABSOLUTE",
                                          description="Gaussian standard deviation in seconds (0.03: the documented "
                                                      "setting)")
    reduce_keys: bpy.props.BoolProperty(name="Reduce Keys", default=False,
                                        description="Few Bezier keys within a position tolerance instead of a key per "
                                                    "frame (the raw result is kept)")
    key_tolerance: bpy.props.FloatProperty(name="Tolerance", default=0.005, min=0.0005, soft_max=0.05, unit="LENGTH",
                                           precision=4, description="Largest bone position change key reduction allows")
    naming: bpy.props.EnumProperty(name="Bone Names", default="BLENDER",
                                   items=[("BLENDER", "Blender", "thigh.L, upper_arm.R ...: pose mirroring pairs them"),
                                          ("SMPL", "SMPL", "left_hip, right_shoulder ...: the SMPL joint names")])
    root_bone: bpy.props.BoolProperty(name="Root Bone", default=True,
                                      description="A root bone at the origin carries the ground position and the turn")
    in_place: bpy.props.BoolProperty(name="In Place", default=False,
                                     description="The root stays at the origin (it keeps the turn)")
    onto_selected: bpy.props.BoolProperty(name="Add to Selected Rig", default=True,
                                          description="With one of this add-on's armatures active, Run adds a new "
                                                      "action to it (the previous one stays as an NLA track)")
    retarget: bpy.props.PointerProperty(type=retarget_props.VRMocapRetargetSettings,
                                        description="Retargeting onto your own armature (the Retarget panel)")


for _k in range(LEGEND_STEPS):
    VRMocapSceneSettings.__annotations__[f"legend_{_k}"] = _legend_prop(_k)


CLASSES = (*retarget_props.CLASSES, VRMocapSceneSettings)


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    bpy.types.Scene.vr_mocap = bpy.props.PointerProperty(type=VRMocapSceneSettings)


def unregister() -> None:
    del bpy.types.Scene.vr_mocap
    _unregister_classes()
