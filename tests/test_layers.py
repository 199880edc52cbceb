"""The architecture, enforced: model/'s layers import only downwards, no import cycles (lazy imports
included), no bpy under model/, and the add-on reaches the model only through mmd_blender/model_api.py."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "model"
ADDON = ROOT / "mmd_blender"

# Lower layers first; a module may import its own layer and the ones before it.
LAYERS = [("errors", "paths", "textfile"), ("geom",), ("body",), ("mocap",), ("tracking",), ("cleanup",), ("corpus",), ("nn",), ("eval",),
          ("train", "bench"), ("convert",)]
RANK = {name: i for i, names in enumerate(LAYERS) for name in names}


def module_name(path: Path, root: Path, package: str) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([package, *parts])


def imports(path: Path, name: str) -> list[tuple[str, int]]:
    """(absolute module, line) of every import statement in a file, wherever it is (lazy ones too)."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = base[:len(base) - node.level + 1]
                mod = ".".join(pkg + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno))
            # "from . import x" names submodules
            out += [(f"{mod}.{a.name}", node.lineno) for a in node.names]
    return out


def model_files() -> dict[str, Path]:
    return {module_name(p, MODEL, "model"): p for p in MODEL.rglob("*.py")}


def existing(mod: str, known: dict[str, Path]) -> str | None:
    """The longest prefix of mod that is a module of the package (or None)."""
    parts = mod.split(".")
    while parts:
        m = ".".join(parts)
        if m in known:
            return m
        parts.pop()
    return None


def layer(mod: str) -> int | None:
    parts = mod.split(".")
    return RANK.get(parts[1]) if len(parts) > 1 else None


def test_model_layers_import_only_downwards():
    known = model_files()
    bad = []
    for name, path in known.items():
        own = layer(name)
        if own is None:  # model/__init__.py: the facade resolves names lazily by string
            continue
        for mod, line in imports(path, name):
            if mod.split(".")[0] in ("bpy", "mmd_blender", "bmesh", "mathutils"):
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {mod} (model/ never imports Blender or the add-on)")
            target = existing(mod, known) if mod.startswith("model") else None
            if target is None or target == "model":
                continue
            if layer(target) is None or layer(target) > own:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {name} (layer {own}) imports {target} "
                           f"(layer {layer(target)})")
    assert not bad, "\n".join(bad)


def test_no_import_cycles_in_model():
    known = model_files()
    graph: dict[str, set[str]] = {}
    for name, path in known.items():
        deps = set()
        for mod, _ in imports(path, name):
            t = existing(mod, known) if mod.startswith("model") else None
            if t and t != name and t != "model" and not name.startswith(t + "."):
                deps.add(t)
        graph[name] = deps
    # a package's __init__ importing its own modules is not a cycle with them importing siblings
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in graph.get(n, ()):
            if state.get(m) == 1:
                cycles.append(" -> ".join(stack[stack.index(m):] + [m]))
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_addon_reaches_the_model_only_through_its_door():
    bad = []
    for path in ADDON.rglob("*.py"):
        rel = path.relative_to(ROOT)
        if path.name in ("model_api.py", "deps.py") or "dev" in path.relative_to(ADDON).parts:
            continue  # the door, the package locator, and development tools (not shipped)
        text = path.read_text()
        if "model_module(" in text or "import_module(" in text:
            bad.append(f"{rel}: string import")
        name = module_name(path, ADDON, "mmd_blender")
        for mod, line in imports(path, name):
            if mod == "model" or mod.startswith(("model.", "mmd_blender.model.")) or mod == "mmd_blender.model":
                bad.append(f"{rel}:{line}: imports {mod} (use: from .model_api import model)")
            if mod.startswith("mmd_blender.dev"):
                bad.append(f"{rel}:{line}: runtime code imports the development tools ({mod})")
    assert not bad, "\n".join(bad)


def test_the_facade_resolves_every_public_name_without_torch_at_import():
    import subprocess
    import sys
    code = ("import sys, model; assert 'torch' not in sys.modules, 'import model pulled in torch'; "
            "missing = [n for n in model.__all__ if getattr(model, n, None) is None]; assert not missing, missing")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
