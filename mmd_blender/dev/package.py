"""Build the self-contained extension zip: ``python -m mmd_blender.dev.package [-o dist/]``.

A staging folder gets the add-on modules, blender_manifest.toml, a copy of the ``model`` package as a
subpackage (with its data/ table), and the bundled assets; then Blender's own extension builder and
manifest validator (the ``blender --command extension build`` code, which ships inside the bpy wheel as
addons_core/bl_pkg/cli/blender_ext.py) is called in-process to write dist/mmd_blender-VERSION.zip.
Without the bpy module it falls back to a ``blender`` executable on PATH.
"""
from __future__ import annotations

import argparse
import importlib.util
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path
from types import ModuleType

ADDON_DIR = Path(__file__).resolve().parent.parent
ROOT = ADDON_DIR.parent
MANIFEST = ROOT / "blender_manifest.toml"
# What goes from assets/ into the zip: the weights with their metadata and licence, the sample recording.
ASSETS = ("mmd_weights.safetensors", "mmd_weights.json", "sample_vr_recording.csv", "body_mesh.npz",
          "body_mesh.LICENSE.txt", "LICENSE*")
_SKIP_DIRS = {"__pycache__", ".pytest_cache"}
_SKIP_SUFFIXES = {".pyc", ".pyo", ".so", ".dll", ".dylib", ".blend1"}
# Only runtime code ships, selected by folder: the add-on's top-level modules (mmd_blender/dev/ - build,
# demo, Blender benchmark - stays in the repository) and model/ without its development-only subpackages.
MODEL_DEV_ONLY = ("train", "bench", "corpus")


def _copy_tree(src: Path, dst: Path, skip_top: tuple[str, ...] = ()) -> None:
    """Copy a source package, leaving out caches, compiled objects, hidden files and the top-level
    folders named in skip_top."""
    for p in sorted(src.rglob("*")):
        rel = p.relative_to(src)
        if any(part in _SKIP_DIRS or part.startswith(".") for part in rel.parts) or rel.parts[0] in skip_top:
            continue
        if p.is_dir() or p.suffix in _SKIP_SUFFIXES:
            continue
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, dst / rel)


# The Blender Extensions Platform hosts add-ons under GPL-3.0-or-later with CC0 assets only
# (docs.blender.org/manual/en/latest/advanced/extensions/licenses.html): its build leaves out the CC BY-NC 4.0
# weights and the Bandai-derived samples; the user downloads the weights and sets Preferences > Weights.
PLATFORM_ASSETS = ("body_mesh.npz", "body_mesh.LICENSE.txt")
PLATFORM_LICENSE = ["SPDX:GPL-3.0-or-later"]
PLATFORM_TAGLINE = "Full-body animation from VR tracking (weights not included)"


def platform_manifest(text: str) -> str:
    """The manifest of the platform build: GPL-3.0-or-later (the MIT code is GPL-compatible and is
    distributed under GPL-3.0-or-later there), a tagline without the weights' licence."""
    out = []
    for line in text.splitlines():
        if line.startswith("license = "):
            line = "license = [" + ", ".join(f'"{x}"' for x in PLATFORM_LICENSE) + "]"
        elif line.startswith("tagline = "):
            line = f'tagline = "{PLATFORM_TAGLINE}"'
        out.append(line)
    return "\n".join(out) + "\n"


def stage(dest: Path, *, with_weights: bool = True, platform: bool = False) -> Path:
    """Lay the extension out in dest (which must not exist); returns dest. ``platform``: the Extensions
    Platform build (GPL-3.0-or-later manifest, CC0 assets only, no weights)."""
    model_src = ROOT / "model"
    rest_table = model_src / "data" / "smpl_rest_joints.json"
    if not rest_table.is_file():
        raise FileNotFoundError(f"{rest_table} is missing: run `python build.py setup` first")
    dest.mkdir(parents=True)
    for p in sorted(ADDON_DIR.iterdir()):
        if p.is_file() and p.suffix == ".py":
            shutil.copy2(p, dest / p.name)
    if platform:
        (dest / MANIFEST.name).write_text(platform_manifest(MANIFEST.read_text(encoding="utf-8")), encoding="utf-8")
    else:
        shutil.copy2(MANIFEST, dest / MANIFEST.name)
    _copy_tree(model_src, dest / "model", skip_top=MODEL_DEV_ONLY)
    assets = ROOT / "assets"
    for pattern in ASSETS:
        if not with_weights and pattern.startswith("mmd_weights"):
            continue
        if platform and pattern not in PLATFORM_ASSETS:
            continue
        for src in sorted(assets.glob(pattern)):
            if src.is_file():
                (dest / "assets").mkdir(exist_ok=True)
                shutil.copy2(src, dest / "assets" / src.name)
    return dest


def blender_ext_module() -> ModuleType | None:
    """Blender's extension command implementation from the installed bpy wheel, or None."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    for base in spec.submodule_search_locations:
        for cand in sorted(Path(base).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py")):
            mod_spec = importlib.util.spec_from_file_location("_mmd_blender_ext", cand)
            module = importlib.util.module_from_spec(mod_spec)
            mod_spec.loader.exec_module(module)
            return module
    return None


def valid_tags_file() -> Path | None:
    """Blender's list of known extension tags (checked like the extensions platform does)."""
    spec = importlib.util.find_spec("bpy")
    for base in (spec.submodule_search_locations or []) if spec else []:
        for cand in sorted(Path(base).glob("*/scripts/modules/_bpy_internal/extensions/tags.py")):
            return cand
    return None


def build_zip(source: Path, out_dir: Path) -> Path:
    """Validate the manifest and write the zip with Blender's builder; returns the zip path."""
    manifest = tomllib.loads((source / "blender_manifest.toml").read_text(encoding="utf-8"))
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    ext = blender_ext_module()
    if ext is not None:
        messages: list[tuple[str, str]] = []

        def log(ty: str, data: object) -> bool:
            messages.append((ty, str(data)))
            return False  # never ask the builder to stop

        tags = valid_tags_file()
        ok = ext.subcmd_author.build(ext.MessageLogger(log), pkg_source_dir=str(source), pkg_output_dir=".",
                                     pkg_output_filepath=str(target), split_platforms=False,
                                     valid_tags_filepath=str(tags) if tags else "", verbose=False)
        errors = [m for ty, m in messages if ty in ("ERROR", "FATAL_ERROR")]
        if not ok or errors:
            raise RuntimeError("extension build failed: " + "; ".join(errors or ["unknown error"]))
        return target
    blender = shutil.which("blender")
    if blender is None:
        raise RuntimeError("neither the bpy module nor a `blender` executable is available to build the extension")
    subprocess.run([blender, "--command", "extension", "build", "--source-dir", str(source),
                    "--output-filepath", str(target)], check=True)
    return target


def build(out_dir: Path | None = None, *, with_weights: bool = True, platform: bool = False) -> Path:
    """Stage and build; returns the zip path (dist/mmd_blender-VERSION.zip by default; the platform
    build is dist/platform/mmd_blender-VERSION.zip)."""
    out_dir = Path(out_dir) if out_dir is not None else ROOT / "dist" / ("platform" if platform else "")
    with tempfile.TemporaryDirectory(prefix="mmd-ext-stage-") as tmp:
        src = stage(Path(tmp) / "mmd_blender", with_weights=with_weights and not platform, platform=platform)
        return build_zip(src, out_dir)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mmd_blender.dev.package", description=__doc__.splitlines()[0])
    p.add_argument("-o", "--output-dir", default=None, help="default: dist/ (the platform build: dist/platform/)")
    p.add_argument("--no-weights", action="store_true", help="leave the bundled weights out (small test builds)")
    p.add_argument("--platform", action="store_true",
                   help="the Blender Extensions Platform build: GPL-3.0-or-later, CC0 assets only, no weights")
    a = p.parse_args(argv)
    try:
        path = build(Path(a.output_dir) if a.output_dir else None, with_weights=not a.no_weights, platform=a.platform)
    except (OSError, RuntimeError, subprocess.CalledProcessError) as ex:
        print(f"error: {ex}", file=sys.stderr)
        return 1
    print(f"built {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
