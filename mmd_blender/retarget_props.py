"""Settings of the Retarget panel (Scene.vr_mocap.retarget): the MMD result to read, the target armature, the
editable joint mapping (one row per SMPL joint, a bone name or empty = unmapped) and what detection said.

Registered by properties.py before the scene settings that point at it."""
from __future__ import annotations

import bpy

from .model_api import model


def _is_result(_self, obj: bpy.types.Object) -> bool:
    from . import retarget

    return retarget.is_result(obj)


def _is_target(_self, obj: bpy.types.Object) -> bool:
    from . import retarget

    return obj.type == "ARMATURE" and not retarget.is_result(obj)


def _target_update(self: "VRMocapRetargetSettings", context: bpy.types.Context) -> None:
    """A newly picked target gets its mapping detected (the list stays as it is if detection fails)."""
    from . import ops_retarget

    if self.target is not None and self.mapped_for != self.target.name:
        ops_retarget.fill_detected(self, self.target)


class VRMocapRetargetJoint(bpy.types.PropertyGroup):
    """One row of the mapping: an SMPL joint and the target bone that plays it."""

    joint: bpy.props.StringProperty(name="SMPL Joint", description="SMPL joint (model.skeleton.JOINT_NAMES)")
    bone: bpy.props.StringProperty(name="Bone", description="The target bone for this joint (empty: unmapped)")


class VRMocapRetargetSettings(bpy.types.PropertyGroup):
    source: bpy.props.PointerProperty(name="Source", type=bpy.types.Object, poll=_is_result,
                                      description="The MMD result armature whose motion is retargeted")
    target: bpy.props.PointerProperty(name="Target", type=bpy.types.Object, poll=_is_target, update=_target_update,
                                      description="Your character's armature (Rigify, Mixamo, Unreal, Unity, "
                                                  "Auto-Rig Pro, CC, any humanoid)")
    joints: bpy.props.CollectionProperty(type=VRMocapRetargetJoint)
    mapped_for: bpy.props.StringProperty(name="Mapped For", description="The armature the list was made for")
    detected: bpy.props.StringProperty(name="Detected", description="How the mapping was found")
    scale_root: bpy.props.BoolProperty(name="Scale Root Motion", default=True,
                                       description="Scale the root motion by the leg-length ratio (target / SMPL)")
    show_mapping: bpy.props.BoolProperty(name="Show Mapping", default=True)

    def mapping(self) -> dict[str, str]:
        """The list as {smpl_joint: bone} (unmapped rows left out): the importers' joint-map format."""
        return {row.joint: row.bone for row in self.joints if row.bone}

    def set_mapping(self, mapping: dict[str, str], target_name: str, detected: str) -> None:
        self.joints.clear()
        for name in model.skeleton.JOINT_NAMES:
            row = self.joints.add()
            row.joint, row.bone = name, mapping.get(name, "")
        self.mapped_for = target_name
        self.detected = detected


CLASSES = (VRMocapRetargetJoint, VRMocapRetargetSettings)
