"""The add-on's one door to the model: every module of mmd_blender reaches ``model`` through this.

    from .model_api import model
    model.load_tracking(path)        # names listed in model.__all__

``model`` is the vendored copy inside the extension or the repository's package in a checkout
(deps.model_package). Its names resolve on first use, so importing this needs no torch: the add-on
registers and draws its panels without it; the operators that run the network import torch then.
"""
from __future__ import annotations

from . import deps

model = deps.model_package()


def available_devices() -> list[str]:
    """Devices torch can run on here; ["cpu"] when torch is missing or broken."""
    try:
        deps.require_torch()
        return list(model.available_devices())
    except deps.MissingTorch:
        return ["cpu"]


__all__ = ["model", "available_devices"]
