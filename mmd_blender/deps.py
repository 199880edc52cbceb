"""Where the extension's Python dependencies come from: the vendored ``model`` package and PyTorch.

No bpy at import time. Blender ships numpy but not torch, so torch lives either in a folder the extension
owns (filled by the "Install PyTorch" button, which runs pip in a subprocess) or in an existing
site-packages / virtual environment the user points the preferences at.
"""
from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

PACKAGE_DIR = Path(__file__).resolve().parent
# Inside the built extension the model package is vendored as a subpackage; in a development checkout
# it is the repository's top-level ``model`` package beside this folder.
VENDORED = (PACKAGE_DIR / "model" / "__init__.py").is_file()
TORCH_PACKAGES = ("torch", "safetensors", "tqdm")
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"


class MissingTorch(RuntimeError):
    """PyTorch cannot be imported; the message says what to do."""


def model_package() -> ModuleType:
    """The ``model`` package: the copy inside the extension, else the repository's (development checkout).

    Importing it is cheap (its public names load on first use); only mmd_blender.model_api calls this.
    """
    if VENDORED:
        return importlib.import_module(f"{__package__}.model")
    repo = str(PACKAGE_DIR.parent)
    if repo not in sys.path and (PACKAGE_DIR.parent / "model" / "__init__.py").is_file():
        sys.path.append(repo)  # the checkout linked into Blender as an extension, for development
    return importlib.import_module("model")


def assets_dir() -> Path:
    """Bundled assets (weights, sample recording): beside the vendored model, or the repository's assets/."""
    return PACKAGE_DIR / "assets" if VENDORED else PACKAGE_DIR.parent / "assets"


def bundled_weights() -> Path | None:
    p = assets_dir() / "mmd_weights.safetensors"
    return p if p.is_file() else None


@dataclass(frozen=True)
class TorchInfo:
    available: bool
    version: str
    location: str


def torch_info() -> TorchInfo:
    """Cheap check for the UI: is torch findable on sys.path, and which version (does not import it)."""
    if "torch" in sys.modules:
        mod = sys.modules["torch"]
        return TorchInfo(True, getattr(mod, "__version__", "?"), str(Path(getattr(mod, "__file__", "")).parent))
    importlib.invalidate_caches()
    try:
        spec = importlib.util.find_spec("torch")
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        return TorchInfo(False, "", "")
    try:
        version = importlib.metadata.version("torch")
    except importlib.metadata.PackageNotFoundError:
        version = "?"
    origin = spec.origin or (list(spec.submodule_search_locations or [""])[0])
    return TorchInfo(True, version, str(Path(origin).parent))


def require_torch() -> ModuleType:
    """Import torch or raise MissingTorch with a one-line explanation."""
    try:
        import torch
    except Exception as ex:  # ImportError, or a broken install raising OSError / RuntimeError
        detail = " ".join(str(ex).split())
        raise MissingTorch(
            "PyTorch is not available"
            + (f" ({detail})" if detail and not isinstance(ex, ModuleNotFoundError) else "")
            + ": open Preferences > Add-ons > MMD for Blender and press Install PyTorch, "
              "or point it at an existing site-packages"
        ) from None
    return torch


def site_packages_of(path: str | Path) -> Path | None:
    """A site-packages folder, or a virtual environment's (lib/pythonX.Y/site-packages or Lib/site-packages)."""
    p = Path(path).expanduser()
    if not p.is_dir():
        return None
    if p.name in ("site-packages", "dist-packages") or (p / "torch").is_dir():
        return p
    ver = f"python{sys.version_info.major}.{sys.version_info.minor}"
    for cand in (p / "lib" / ver / "site-packages", p / "Lib" / "site-packages", p / "lib" / "site-packages"):
        if cand.is_dir():
            return cand
    found = sorted(p.glob("lib/python3*/site-packages"))
    return found[0] if found else None


def add_to_sys_path(path: str | Path) -> bool:
    """Append a folder to sys.path once (appended, so Blender's own numpy keeps priority)."""
    s = str(Path(path))
    if s in sys.path:
        return False
    sys.path.append(s)
    importlib.invalidate_caches()
    return True


def remove_from_sys_path(path: str | Path) -> None:
    s = str(Path(path))
    while s in sys.path:
        sys.path.remove(s)


def pip_install_command(target: str | Path, *, variant: str = "CPU", python: str | None = None,
                        packages: tuple[str, ...] = TORCH_PACKAGES) -> list[str]:
    """The pip command the Install PyTorch button runs (as a subprocess of Blender's own Python).

    variant "CPU" takes PyTorch's CPU-only wheels (much smaller download), "DEFAULT" lets PyPI pick
    (CUDA builds on Linux). numpy is not installed: Blender's bundled one must stay the one loaded.
    """
    cmd = [python or sys.executable, "-m", "pip", "install", "--disable-pip-version-check", "--no-input",
           "--upgrade", "--target", str(target), *packages]
    if variant == "CPU":
        cmd += ["--extra-index-url", TORCH_CPU_INDEX]
    elif variant != "DEFAULT":
        raise ValueError(f"unknown PyTorch variant {variant!r}")
    return cmd


def ensurepip_command(python: str | None = None) -> list[str]:
    """Blender's Python may come without pip: this bootstraps it (no network needed)."""
    return [python or sys.executable, "-m", "ensurepip", "--upgrade"]
