"""End-to-end speed in Blender: a tracking CSV -> take -> reconstruction -> keyed armature, per stage.

    python -m mmd_blender.dev.bench_blender [--seconds 60] [--config mmd | --weights W] [--json OUT]

The model-only benchmark is ``python -m model.bench`` (no bpy); ``python build.py bench`` runs both.
Development tool: not shipped in the extension zip.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def synthetic_tracking(model, seconds: float, fps: float = 60.0):
    """A smooth, deterministic head + wrists recording (joint poses, Blender world) as a model.Tracking."""
    from model.geom.rotations_np import axis_rotation

    n = int(round(seconds * fps)) + 1
    t = np.arange(n) / fps
    rot = axis_rotation("z", 25.0 * np.sin(0.4 * t)) @ axis_rotation("x", 90.0)  # upright, facing world -Y

    def pose(pos: np.ndarray) -> np.ndarray:
        m = np.tile(np.eye(4), (n, 1, 1))
        m[:, :3, :3] = rot
        m[:, :3, 3] = pos
        return m

    sway = np.stack([0.05 * np.sin(0.5 * t), 0.05 * np.cos(0.3 * t), 1.6 + 0.02 * np.sin(2.0 * t)], axis=1)
    swing = 0.15 * np.sin(1.3 * t)
    left = sway + np.stack([0.25 + 0 * t, -0.2 + swing, -0.45 + 0.1 * np.cos(1.3 * t)], axis=1)
    right = sway + np.stack([-0.25 + 0 * t, -0.2 - swing, -0.45 - 0.1 * np.cos(1.3 * t)], axis=1)
    return model.Tracking(times=t, head=pose(sway), left=pose(left), right=pose(right), fps=fps, source="synthetic")


def e2e(seconds: float = 60.0, *, config: dict | str | None = "mmd", weights: str | Path | None = None,
        steps: int = 5, device: str = "cpu") -> dict[str, Any]:
    """Seconds per stage of recording -> keyed armature (model load and CSV writing timed apart)."""
    t0 = time.perf_counter()
    import bpy

    from mmd_blender import anim, pipeline, rig, takes
    from mmd_blender.model_api import model

    stages: dict[str, float] = {"import_bpy_and_addon": time.perf_counter() - t0}
    with tempfile.TemporaryDirectory(prefix="mmd-bench-") as tmp:
        csv = Path(tmp) / "recording.csv"
        t = time.perf_counter()
        model.write_tracking(synthetic_tracking(model, seconds), csv, "csv", convention="openxr")
        stages["write_csv_setup"] = time.perf_counter() - t
        t = time.perf_counter()
        rec = (model.Reconstructor(weights, device=device) if weights else
               model.Reconstructor.random(config, seed=0, device=device))
        rec.run(_warm_input(rec), steps=1)
        stages["model_load_once"] = time.perf_counter() - t
        t = time.perf_counter()
        take = pipeline.load_tracking_take(csv)
        stages["parse"] = time.perf_counter() - t
        t = time.perf_counter()
        result = pipeline.reconstruct(take, rec, steps=steps)
        stages["inference"] = time.perf_counter() - t
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scene.render.fps, scene.render.fps_base = 60, 1.0
        scene.frame_start = scene.frame_current = scene.frame_end = 1
        t = time.perf_counter()
        takes.add_take(scene, take, frame_start=1)
        stages["key_input_empties"] = time.perf_counter() - t
        t = time.perf_counter()
        obj, _action = rig.add_result(scene, result, name="bench", frame_start=1, proxy_mesh=True)
        stages["key_armature"] = time.perf_counter() - t
        fcurves = sum(1 for _ in anim.action_fcurves(obj))
    total = sum(stages[k] for k in ("parse", "inference", "key_input_empties", "key_armature"))
    return {"status": "ok", "seconds": seconds, "config": config if isinstance(config, str) else "custom",
            "weights": str(weights) if weights else None, "frames": take.num_frames, "fcurves": fcurves,
            "keyframes": fcurves * take.num_frames, "stages": stages, "total_s": total, "target_s": 10.0}


def _warm_input(rec):
    import torch
    return torch.zeros(rec.cfg.window, 54)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mmd_blender.dev.bench_blender", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the synthetic recording")
    ap.add_argument("--config", default="mmd", help="model config for random weights (default: mmd)")
    ap.add_argument("--weights", default=None, help="a weights file instead of random weights")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    out = e2e(args.seconds, config=args.config, weights=args.weights, steps=args.steps)
    st = out["stages"]
    print(f"== end to end ({args.weights or args.config}): {args.seconds:g} s recording ({out['frames']} frames, "
          f"{out['keyframes']} keys) -> keyed armature: {out['total_s']:.2f} s (target 10 s)\n   "
          + ", ".join(f"{k} {v:.2f}s" for k, v in st.items()), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
