"""Per-scene settings (Scene.mmd): the active take, the run options the panel shows, the picked objects,
the heatmap's colour range and map, the ground-truth ghost's display, and the legend's colours."""
from __future__ import annotations

import bpy

from . import takes
from .preferences import DEVICE_ITEMS
from .model_api import model

RUN_DEVICE_ITEMS = [("PREFS", "Preferences", "Use the device set in the add-on preferences"), *DEVICE_ITEMS]
COLORMAP_ITEMS = [("VIRIDIS", "Viridis", "Perceptual, dark blue (low error) to yellow (high)"),
                  ("INFERNO", "Inferno", "Perceptual, black (low error) to pale yellow (high)")]
LEGEND_STEPS = 8  # colour boxes in the panel's legend


def _heatmap_update(_self: "MMDSceneSettings", context: bpy.types.Context) -> None:
    from . import heatmap

    heatmap.update_scene(context.scene)


def _ghost_update(self: "MMDSceneSettings", context: bpy.types.Context) -> None:
    from . import ghost

    for obj in ghost.ghosts(context.scene):
        ghost.set_display(obj, wire=self.ghost_wire, in_front=self.ghost_in_front)


def legend_colour(settings: "MMDSceneSettings", k: int) -> tuple[float, float, float]:
    """sRGB colour of legend box k: the map at the middle of that box's value range."""
    c = model.colormap.apply((k + 0.5) / LEGEND_STEPS, 0.0, 1.0, settings.heatmap_colormap.lower())
    return float(c[0]), float(c[1]), float(c[2])


def _legend_prop(k: int) -> bpy.props.FloatVectorProperty:
    # the setter ignores edits: the boxes only display the map
    return bpy.props.FloatVectorProperty(name=f"Legend {k}", subtype="COLOR_GAMMA", size=3, min=0.0, max=1.0,
                                         get=lambda self: legend_colour(self, k), set=lambda self, value: None,
                                         description="Colour of this error range (display only)")


def _is_take(_self: "MMDSceneSettings", coll: bpy.types.Collection) -> bool:
    return takes.is_take(coll)


def _is_object(_self: "MMDSceneSettings", obj: bpy.types.Object) -> bool:
    return obj.type != "ARMATURE"


class MMDSceneSettings(bpy.types.PropertyGroup):
    take: bpy.props.PointerProperty(name="Take", type=bpy.types.Collection, poll=_is_take,
                                    description="The imported tracking Run MMD reconstructs")
    steps: bpy.props.IntProperty(name="Steps", default=0, min=0, soft_max=1000,
                                 description="Diffusion steps (0: the model's default)")
    seed: bpy.props.IntProperty(name="Seed", default=0, min=0, description="Random seed of the sampler")
    overlap: bpy.props.IntProperty(name="Window Overlap", default=-1, min=-1, soft_max=196,
                                   description="Frames shared by consecutive windows (-1: the model's default)")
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


for _k in range(LEGEND_STEPS):
    MMDSceneSettings.__annotations__[f"legend_{_k}"] = _legend_prop(_k)


CLASSES = (MMDSceneSettings,)


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    bpy.types.Scene.mmd = bpy.props.PointerProperty(type=MMDSceneSettings)


def unregister() -> None:
    del bpy.types.Scene.mmd
    _unregister_classes()
