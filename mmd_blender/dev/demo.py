"""The demo: ``python -m mmd_blender.dev.demo`` (what ``python build.py demo`` runs).

Converts the bundled VR recording (assets/sample_vr_recording.csv: Unity axes, 72 Hz, Meta Quest poses)
into out/demo.blend and a Workbench render out/demo.png (camera framing the body, a floor, studio light),
and prints where they are. Without bundled weights it says so and uses an untrained model, so the
plumbing still shows (the motion then is not meaningful).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from ..model_api import model

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = "sample_vr_recording.csv"


def _register_addon():
    """Register this add-on (development checkout) unless it already is."""
    import bpy

    import mmd_blender

    if not hasattr(bpy.types.Scene, "vr_mocap"):
        mmd_blender.register()


def build_scene(recording: Path, rec, *, fps: float = 30.0, steps: int | None = None, seed: int = 0,
                convention: str = "unity", offsets: str = "quest"):
    """Fresh file with the recording's empties, the reconstructed armature + body, a floor and a camera."""
    import bpy

    from .. import pipeline, rig, takes

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = max(1, round(fps)), max(1, round(fps)) / fps
    scene.frame_start = scene.frame_current = scene.frame_end = 1
    take = pipeline.load_tracking_take(recording, convention=convention, offsets=offsets)
    scene.vr_mocap.take = takes.add_take(scene, take)
    result = pipeline.reconstruct(take, rec, steps=steps, seed=seed)
    obj, _action = rig.add_result(scene, result, name=take.name, proxy_mesh=True)
    joints = _joint_track(result, fps)
    _stage(scene, joints)
    return scene, obj, take


def _joint_track(result, fps: float):
    """(N, 22, 3) joint positions of the result at the scene rate (for floor and camera placement)."""
    from .. import deps, pipeline

    torch = deps.require_torch()
    res = pipeline.resample_result(result, fps)
    pos, _ = model.skeleton.forward_kinematics(res.local_rot.double(), res.trans.double(),
                                         model.skeleton.rest_joints(dtype=torch.float64))
    return pos.numpy()


def _stage(scene, joints) -> None:
    """Floor under the feet, a camera framing the body at the middle frame, Workbench studio look."""
    import numpy as np

    from .. import staging

    mid = joints.shape[0] // 2
    scene.frame_current = scene.frame_start + mid
    feet = joints[:, [7, 8, 10, 11]].reshape(-1, 3)
    staging.add_floor(scene, np.concatenate([joints[mid], feet]), rgba=(0.7, 0.72, 0.75, 1.0), margin=4.0,
                      below=0.04)
    staging.add_camera(scene, joints[mid], floor_z=float(feet[:, 2].min()) - 0.04, forward=staging.facing(joints[mid]),
                       yaw_deg=30.0)
    staging.studio_look(scene, color_type="OBJECT", world=(0.06, 0.07, 0.09))


def render_png(scene, path: Path, width: int = 1280, height: int = 720) -> Path:
    """Workbench still of the current frame."""
    from .. import staging

    return staging.render_png(scene, path, width, height)


def _make_stand_in_recording(path: Path) -> Path:
    """A synthetic Quest-style recording (until the bundled sample exists): someone walking and waving."""
    import numpy as np
    import torch

    n, fps = 600, 60.0
    t = torch.arange(n, dtype=torch.float64) / fps
    aa = torch.zeros(n, 22, 3, dtype=torch.float64)
    swing = torch.sin(2 * math.pi * 0.9 * t)
    aa[:, 16, 2] = -1.2 + 0.2 * swing  # arms down-ish, swinging
    aa[:, 17, 2] = 1.2 - 0.2 * swing
    aa[:, 1, 0], aa[:, 2, 0] = 0.4 * swing, -0.4 * swing
    aa[:, 4, 0], aa[:, 5, 0] = 0.3 * (1 + swing), 0.3 * (1 - swing)
    local = model.axis_angle_to_matrix(aa)
    local[:, 0] = torch.as_tensor(model.Y_UP_TO_Z_UP)
    trans = torch.stack([torch.zeros(n), -0.7 * t, torch.zeros(n)], -1).double()
    pos, g = model.skeleton.forward_kinematics(local, trans, model.skeleton.rest_joints(dtype=torch.float64))
    idx = list(model.skeleton.SPARSE_JOINTS)
    m = np.zeros((n, 3, 4, 4))
    m[..., :3, :3], m[..., :3, 3], m[..., 3, 3] = g[:, idx].numpy(), pos[:, idx].numpy(), 1
    path.parent.mkdir(parents=True, exist_ok=True)
    model.write_device_recording(m[:, 0], m[:, 1], m[:, 2], str(path), fmt="csv", convention="unity",
                                    rate_hz=72.0, offsets="quest", fps=fps)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mmd_blender.dev.demo", description=__doc__.splitlines()[0])
    p.add_argument("-i", "--input", default=None, help=f"recording (default: assets/{SAMPLE})")
    p.add_argument("-o", "--output-dir", default=str(ROOT / "out"))
    p.add_argument("--weights", default=None, help="weights (default: the bundled ones)")
    p.add_argument("--random", action="store_true", help="use an untrained model (plumbing check)")
    p.add_argument("--device", default="auto")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", default="1280x720", help="render size WxH")
    a = p.parse_args(argv)

    import bpy  # noqa: F401  (the Blender module: fail early and clearly if it is missing)

    from .. import deps, pipeline

    _register_addon()
    out = Path(a.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    recording = Path(a.input) if a.input else deps.assets_dir() / SAMPLE
    if not recording.is_file():
        if a.input:
            print(f"error: {recording} not found", file=sys.stderr)
            return 1
        recording = _make_stand_in_recording(out / "stand_in_recording.csv")
        print(f"note: assets/{SAMPLE} is not there yet; using a synthetic recording: {recording}")
    if a.random or (a.weights is None and deps.bundled_weights() is None):
        if not a.random:
            print("warning: no bundled weights (assets/mmd_weights.safetensors); using an UNTRAINED model, "
                  "the motion will not be meaningful", file=sys.stderr)
        rec = model.Reconstructor.random(seed=a.seed)
    else:
        rec = pipeline.reconstructor(a.weights, a.device)
    w, h = (int(v) for v in a.size.lower().split("x"))
    try:
        scene, obj, take = build_scene(recording, rec, fps=a.fps, steps=a.steps, seed=a.seed)
        blend = out / "demo.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(blend), check_existing=False)
        png = render_png(scene, out / "demo.png", w, h)
    except Exception as ex:
        print(f"error: {pipeline.error_line(ex, recording)}", file=sys.stderr)
        return 1
    print(f"input:  {recording} ({take.num_frames} frames at {take.fps:g} fps)")
    print(f"blend:  {blend}")
    print(f"render: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
