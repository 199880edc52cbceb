"""Add-on preferences: PyTorch status and installation, device, custom weights, the user's SMPL models."""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import bpy

from . import deps
from . import model_api

ADDON_ID = __package__
DEVICE_ITEMS = [
    ("AUTO", "Auto", "CUDA when available, else CPU"),
    ("CPU", "CPU", "Run the model on the CPU"),
    ("CUDA", "CUDA", "Run the model on an NVIDIA GPU"),
]
VARIANT_ITEMS = [
    ("CPU", "CPU only", "PyTorch's CPU wheels (about 200 MB download)"),
    ("DEFAULT", "Default (PyPI)", "PyPI's default build: includes CUDA on Linux (several GB download)"),
]


def user_dir(sub: str, create: bool = False) -> Path:
    """A folder inside the extension's own user folder (bpy.utils.extension_path_user): everything the
    add-on writes by itself (pip-installed packages, the compiled scan kernel) goes there, nowhere else."""
    try:
        return Path(bpy.utils.extension_path_user(ADDON_ID, path=sub, create=create))
    except ValueError:  # registered from a development checkout, not as an extension
        return Path(bpy.utils.user_resource("SCRIPTS", path=f"mmd_blender/{sub}", create=create))


def owned_site_packages(create: bool = False) -> Path:
    """The folder the extension owns for pip-installed packages (created when asked to)."""
    return user_dir("site-packages", create=create)


def use_user_folders() -> None:
    """Point the model's caches at the extension's user folder (the CPU scan kernel is compiled once
    and kept: model/nn/ops/scan_cpu.py reads MMD_KERNEL_CACHE), unless the user set the variable."""
    import os

    os.environ.setdefault("MMD_KERNEL_CACHE", str(user_dir("kernels")))


def _torch_path_update(self: "VRMocapPreferences", _context: bpy.types.Context) -> None:
    activate_paths(self)


def activate_paths(prefs: "VRMocapPreferences | None" = None) -> list[str]:
    """Put the owned site-packages and the user's extra path on sys.path; returns what was added."""
    use_user_folders()
    added = []
    owned = owned_site_packages()
    if owned.is_dir() and deps.add_to_sys_path(owned):
        added.append(str(owned))
    prefs = prefs if prefs is not None else get_prefs()
    if prefs is not None and prefs.torch_path:
        sp = deps.site_packages_of(bpy.path.abspath(prefs.torch_path))
        if sp is not None and deps.add_to_sys_path(sp):
            added.append(str(sp))
    return added


class VRMocapPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    device: bpy.props.EnumProperty(name="Device", items=DEVICE_ITEMS, default="AUTO",
                                   description="Where the model runs")
    torch_path: bpy.props.StringProperty(
        name="Existing PyTorch", subtype="DIR_PATH", update=_torch_path_update,
        description="A site-packages folder or virtual environment that has torch for this Python version")
    torch_variant: bpy.props.EnumProperty(name="Build", items=VARIANT_ITEMS, default="CPU",
                                          description="Which PyTorch build Install PyTorch downloads")
    weights: bpy.props.StringProperty(name="Weights", subtype="FILE_PATH",
                                      description="Custom .safetensors weights (empty: the bundled ones)")
    smpl_models: bpy.props.StringProperty(
        name="SMPL Models", subtype="DIR_PATH",
        description="Folder with your own licensed SMPL / SMPL-H / SMPL-X model files in .npz format "
                    "(e.g. SMPL_MALE.npz, smplh/female/model.npz); .pkl files are not read. Empty: the bundled "
                    "CC0 body. Needs the smplx package")

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        info = deps.torch_info()
        box = layout.box()
        if info.available:
            box.label(text=f"PyTorch {info.version} found ({info.location})", icon="CHECKMARK")
        else:
            box.label(text="PyTorch is not installed: the model cannot run", icon="ERROR")
        row = box.row()
        row.prop(self, "torch_variant")
        row.operator("vrmocap.install_torch", icon="IMPORT")
        if not getattr(bpy.app, "online_access", True):
            box.label(text="Online access is off (Preferences > System > Network): Install PyTorch will not download",
                      icon="INFO")
        box.label(text=f"Installs into {owned_site_packages()}")
        box.prop(self, "torch_path")
        col = layout.column()
        col.prop(self, "device")
        if "torch" in sys.modules:
            col.label(text="Available: " + ", ".join(model_api.available_devices()))
        else:
            col.operator("vrmocap.check_torch", icon="VIEWZOOM")
        col.prop(self, "weights")
        box = layout.box()
        box.prop(self, "smpl_models")
        if self.smpl_models:
            import importlib.util

            if importlib.util.find_spec("smplx") is None:
                box.label(text="smplx is not installed: the bundled body is used (pip install --no-deps smplx)",
                          icon="ERROR")
            box.label(text="SMPL-family models are licensed separately: use them under their own terms", icon="INFO")
        if deps.bundled_weights() is None:
            layout.label(text="No weights bundled (Extensions Platform build): download mmd_weights.safetensors "
                              "(CC BY-NC 4.0, non-commercial) from the project's releases and set Weights", icon="ERROR")
        layout.label(text="Code: MIT (GPL-3.0-or-later in the platform build). Bundled weights, if any: CC BY-NC 4.0 "
                          "(non-commercial use only). Bundled body mesh: CC0 (MakeHuman)", icon="INFO")


@dataclass(frozen=True)
class Settings:
    """The preferences as plain values, with defaults when the add-on is not registered as an extension."""

    device: str = "AUTO"
    weights: str = ""
    torch_variant: str = "CPU"
    smpl_models: str = ""


def get_prefs(context: bpy.types.Context | None = None) -> VRMocapPreferences | None:
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def settings(context: bpy.types.Context | None = None) -> Settings:
    p = get_prefs(context)
    if p is None:
        return Settings()
    return Settings(device=p.device, weights=bpy.path.abspath(p.weights) if p.weights else "",
                    torch_variant=p.torch_variant,
                    smpl_models=bpy.path.abspath(p.smpl_models) if p.smpl_models else "")


CLASSES = (VRMocapPreferences,)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
