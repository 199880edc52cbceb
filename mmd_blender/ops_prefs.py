"""Preference operators: install PyTorch with pip (a subprocess of Blender's Python), check devices."""
from __future__ import annotations

import importlib
import importlib.util
import subprocess
import sys
from pathlib import Path

import bpy

from . import deps, preferences
from . import model_api


def install_commands(target: Path, variant: str, python: str | None = None) -> list[list[str]]:
    """The commands Install PyTorch runs, in order: bootstrap pip if Blender's Python lacks it, then pip."""
    cmds = []
    if importlib.util.find_spec("pip") is None:
        cmds.append(deps.ensurepip_command(python))
    cmds.append(deps.pip_install_command(target, variant=variant, python=python))
    return cmds


def online_access_allowed() -> bool:
    """bpy.app.online_access: the user's "Allow Online Access" (Blender 4.2+; older Blenders have no switch)."""
    return bool(getattr(bpy.app, "online_access", True))


class VRMOCAP_OT_install_torch(bpy.types.Operator):
    """Download and install PyTorch into a folder this extension owns (needs internet; can take minutes)"""

    bl_idname = "vrmocap.install_torch"
    bl_label = "Install PyTorch"
    bl_options = {"REGISTER", "INTERNAL"}

    _proc = None  # subprocess.Popen of the running pip (plain attribute, not an operator property)
    _timer = None

    def _start(self, context: bpy.types.Context) -> None:
        self._target = preferences.owned_site_packages(create=True)
        self._cmds = install_commands(self._target, preferences.settings(context).torch_variant)
        self._log_path = self._target.parent / "install-torch.log"
        self._log = open(self._log_path, "w", encoding="utf-8")
        self._next()

    def _next(self) -> bool:
        """Start the next command; False when none is left."""
        if not self._cmds:
            return False
        cmd = self._cmds.pop(0)
        self._log.write("+ " + " ".join(cmd) + "\n")
        self._log.flush()
        self._proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return True

    def _done(self) -> set[str]:
        self._log.close()
        rc = self._proc.returncode if self._proc is not None else 1
        if rc != 0:
            tail = _last_line(self._log_path)
            self.report({"ERROR"}, f"PyTorch installation failed (exit {rc}): {tail} (log: {self._log_path})")
            return {"CANCELLED"}
        preferences.activate_paths()
        importlib.invalidate_caches()
        info = deps.torch_info()
        if not info.available:
            self.report({"ERROR"}, f"pip finished but torch is still not importable (log: {self._log_path})")
            return {"CANCELLED"}
        self.report({"INFO"}, f"PyTorch {info.version} installed into {self._target}")
        return {"FINISHED"}

    def _refuse_offline(self) -> bool:
        """Blender's "Allow Online Access" is off (or overridden by --offline-mode): no download at all."""
        if online_access_allowed():
            return False
        self.report({"ERROR"}, "Install PyTorch needs to download it, but online access is disabled "
                               "(Preferences > System > Network > Allow Online Access); nothing was started. "
                               "Or point Existing PyTorch at a site-packages that has torch")
        return True

    def execute(self, context: bpy.types.Context) -> set[str]:
        if self._refuse_offline():
            return {"CANCELLED"}
        try:
            self._start(context)
            while True:
                self._proc.wait()
                if self._proc.returncode != 0 or not self._next():
                    break
        except OSError as ex:
            self.report({"ERROR"}, f"could not run pip: {ex}")
            return {"CANCELLED"}
        return self._done()

    def invoke(self, context: bpy.types.Context, _event: bpy.types.Event) -> set[str]:
        if bpy.app.background or context.window is None:
            return self.execute(context)
        if self._refuse_offline():
            return {"CANCELLED"}
        try:
            self._start(context)
        except OSError as ex:
            self.report({"ERROR"}, f"could not run pip: {ex}")
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.modal_handler_add(self)
        context.workspace.status_text_set("Installing PyTorch... (Esc to stop)")
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if event.type == "ESC" and event.value == "PRESS":
            self._proc.terminate()
            self._proc.wait()
            self._cmds = []
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        if self._proc.poll() is None:
            context.workspace.status_text_set(f"Installing PyTorch: {_last_line(self._log_path)[:100]}")
            return {"PASS_THROUGH"}
        if self._proc.returncode == 0 and self._next():
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        context.workspace.status_text_set(None)
        return self._done()


def _last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(encoding="utf-8", errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""


class VRMOCAP_OT_check_torch(bpy.types.Operator):
    """Import PyTorch now and list the devices it can use"""

    bl_idname = "vrmocap.check_torch"
    bl_label = "Check PyTorch"
    bl_options = {"REGISTER", "INTERNAL"}

    def execute(self, _context: bpy.types.Context) -> set[str]:
        preferences.activate_paths()
        try:
            torch = deps.require_torch()
        except deps.MissingTorch as ex:
            self.report({"ERROR"}, str(ex))
            return {"CANCELLED"}
        self.report({"INFO"}, f"PyTorch {torch.__version__} ({sys.version.split()[0]}): "
                              f"devices {', '.join(model_api.available_devices())}")
        return {"FINISHED"}


CLASSES = (VRMOCAP_OT_install_torch, VRMOCAP_OT_check_torch)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
