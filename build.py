#!/usr/bin/env python3
"""Project entry points for a fresh machine.

    python build.py setup       create .venv and install everything (idempotent)
    python build.py test        setup, then run every test (hermetic temp folders)
    python build.py demo        setup, then convert the bundled VR recording to out/demo.blend + PNG
    python build.py extension   build the self-contained Blender extension zip into dist/
    python build.py bench       setup, then run the benchmarks (model.bench, then mmd_blender.dev.bench_blender)

Only the standard library is used here, so this runs with any Python >= 3.11.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
SHARED = ROOT.parent / "shared"
# torch first and pinned: on our machines this takes a CPU build from local disk instead of a CUDA download.
TORCH = "torch==2.13.0"
REQUIREMENTS = ["numpy>=1.24,<2", "tqdm>=4.60", "safetensors>=0.4", "pytest>=7", "matplotlib>=3.7", "bpy==5.0.1",
                "hypothesis==6.*"]  # the fuzz suite (tests/fuzz); 6.173.3 when this was written
# optional: the real SMPL body when a user has licensed SMPL model files (pure Python; torch/numpy already here)
NO_DEPS = ["smplx==0.1.28"]
REST_JOINTS = "smpl_rest_joints.json"


def venv_python() -> Path:
    return VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def run(cmd: list[str | Path], **kw) -> int:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.call([str(c) for c in cmd], **kw)


def setup() -> Path:
    """Create .venv and install the pinned dependencies unless the stamp says they are already there."""
    py = venv_python()
    if not py.exists():
        if run([sys.executable, "-m", "venv", VENV]) != 0:
            sys.exit("could not create .venv")
    stamp = VENV / ".mmd-setup"
    want = hashlib.sha256("\n".join([TORCH, *REQUIREMENTS, *NO_DEPS]).encode()).hexdigest()
    if not stamp.exists() or stamp.read_text() != want:
        pip = [py, "-m", "pip", "install", "--disable-pip-version-check", "-q"]
        if run([*pip, TORCH]) != 0 or run([*pip, *REQUIREMENTS]) != 0 or run([*pip, "--no-deps", *NO_DEPS]) != 0:
            sys.exit("dependency installation failed")
        stamp.write_text(want)
    copy_shared_data()
    return py


def copy_shared_data() -> None:
    """Place the SMPL rest-joint table inside the package (ignored by git) so the extension zip is self-contained."""
    src = SHARED / "data" / REST_JOINTS
    dst = ROOT / "model" / "data" / REST_JOINTS
    if src.is_file() and (not dst.is_file() or dst.read_bytes() != src.read_bytes()):
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)


def hermetic_env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    for key, sub in (("BLENDER_USER_RESOURCES", "blender"), ("XDG_CACHE_HOME", "cache"), ("TMPDIR", "tmp")):
        (tmp / sub).mkdir(parents=True, exist_ok=True)
        env[key] = str(tmp / sub)
    env["PYTHONPATH"] = str(ROOT)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def cmd_test(args: list[str]) -> int:
    py = setup()
    with tempfile.TemporaryDirectory(prefix="mmd-test-") as tmp:
        rc = run([py, "-m", "pytest", "-q", *args], cwd=ROOT, env=hermetic_env(Path(tmp)))
    return 0 if rc == 5 and args else rc  # 5 = no tests collected, only acceptable for a filtered run


def cmd_demo(args: list[str]) -> int:
    py = setup()
    with tempfile.TemporaryDirectory(prefix="mmd-demo-") as tmp:
        env = hermetic_env(Path(tmp))
        return run([py, "-m", "mmd_blender.dev.demo", *args], cwd=ROOT, env=env)


def cmd_extension(args: list[str]) -> int:
    py = setup()
    with tempfile.TemporaryDirectory(prefix="mmd-ext-") as tmp:
        return run([py, "-m", "mmd_blender.dev.package", *args], cwd=ROOT, env=hermetic_env(Path(tmp)))


def cmd_bench(args: list[str]) -> int:
    py = setup()
    with tempfile.TemporaryDirectory(prefix="mmd-bench-") as tmp:
        env = hermetic_env(Path(tmp))
        rc = run([py, "-m", "model.bench", *args], cwd=ROOT, env=env)
        # the end-to-end Blender stage (recording -> keyed armature) lives with the add-on
        return rc or run([py, "-m", "mmd_blender.dev.bench_blender"], cwd=ROOT, env=env)


COMMANDS = {
    "setup": lambda a: (setup(), 0)[1],
    "test": cmd_test,
    "demo": cmd_demo,
    "extension": cmd_extension,
    "bench": cmd_bench,
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in COMMANDS:
        print(__doc__)
        return 2
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
