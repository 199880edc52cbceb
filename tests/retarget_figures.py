"""The retarget figures in the README: every test rig, every frame of the bundled sample's SMPL result.

    python tests/retarget_figures.py            # model math (bpy-free) and, with bpy, Blender-evaluated bones

Not collected by pytest (the checks with thresholds are tests/mocap/test_target_retarget.py and
tests/blender/test_retarget_blender.py); this prints the measured values as Markdown tables.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
for p in (str(HERE.parent), str(HERE), str(HERE / "blender")):
    if p not in sys.path:
        sys.path.insert(0, p)

import rig_specs as RS  # noqa: E402
from model.body import skeleton  # noqa: E402
from model.mocap import target as T  # noqa: E402
from model.mocap import target_map as TM  # noqa: E402
from model.mocap.io import load_motion  # noqa: E402

SMPL = skeleton.JOINT_NAMES
ENDS = (20, 21, 7, 8)
LIMBS = (1, 2, 4, 5, 7, 8, 10, 11, 13, 14, 16, 17, 18, 19, 20, 21)


def _angle(a, b):
    c = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def measure(rm, heads, frames, names: dict[int, int], rest) -> tuple[float, float]:
    """(max wrist/ankle error cm, max limb direction error deg); names: SMPL joint -> bone column."""
    pos = max(float(np.linalg.norm(heads[:, names[j]] - rm.smpl_positions[:, j], axis=-1).max()) for j in ENDS)
    axes = T.smpl_bone_axes(rest)
    dirs = 0.0
    for j in LIMBS:
        if j not in names:
            continue
        c = rm.chords.get(j)
        if c is not None and c in names:
            d_t, d_s = heads[:, names[c]] - heads[:, names[j]], rm.smpl_positions[:, c] - rm.smpl_positions[:, j]
        else:
            d_t = frames[:, names[j], :, 1]
            d_s = np.einsum("nab,b->na", rm.smpl_rotations[:, j] @ T.R0.T, axes[j])
        dirs = max(dirs, float(_angle(d_t, d_s).max()))
    return 100 * pos, dirs


def math_table(motion, rest) -> None:
    lr, tr = motion.local_rot.double().numpy(), motion.trans.double().numpy()
    print(f"\nModel math, {motion.num_frames} frames (every frame), max over frames:\n")
    print("| rig | pose | detection | joints | wrist/ankle error (cm) | limb direction error (deg) | "
          "turn vs SMPL joint (deg) | quaternion sign flips |")
    print("|---|---|---|---|---|---|---|---|")
    for name in RS.ALL_RIGS:
        for apose in (False, True):
            spec = RS.build(name, apose=apose)
            rig = RS.to_rig(spec)
            det = TM.detect_target_map(rig)
            idx = TM.resolve_target_map(det.mapping, rig)
            rm = T.retarget_to_rig(lr, tr, rest, rig, idx, fps=motion.fps)
            wp = T.pose_rig(rig, {b: rm.rotations[:, i] for i, b in enumerate(rm.keyed)},
                            {rm.root_bone: rm.root_location})
            fr = T.bone_frames(wp)
            pos, dirs = measure(rm, wp[..., :3, 3], fr, idx, rest)
            turn = 0.0
            for j, b in idx.items():
                dt = fr[1:, b] @ np.swapaxes(fr[:-1, b], -1, -2)
                dg = rm.smpl_rotations[1:, j] @ np.swapaxes(rm.smpl_rotations[:-1, j], -1, -2)
                r = np.swapaxes(dt, -1, -2) @ dg
                turn = max(turn, float(np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1, 1))).max()))
            flips = int(np.sum(np.sum(rm.rotations[1:] * rm.rotations[:-1], -1) < 0))
            ok = "ok" if det.mapping == spec.expected else "DIFFERS"
            print(f"| {name} | {'A' if apose else 'T'} | {det.method} ({det.preset or '-'}) {ok} | {len(idx)} | "
                  f"{pos:.4f} | {dirs:.4f} | {turn:.4f} | {flips} |")
    spec = RS.build("mixamo", proportions={"arms": 1.15, "legs": 0.9, "spine": 1.1})
    rig = RS.to_rig(spec)
    idx = TM.resolve_target_map(spec.expected, rig)
    rm = T.retarget_to_rig(lr, tr, rest, rig, idx, fps=motion.fps)
    wp = T.pose_rig(rig, {b: rm.rotations[:, i] for i, b in enumerate(rm.keyed)}, {rm.root_bone: rm.root_location})
    heads = wp[..., :3, 3]
    err = {SMPL[j]: 100 * float(np.linalg.norm(heads[:, idx[j]] - rm.smpl_positions[:, j], axis=-1).max())
           for j in (20, 7, 15)}
    _, dirs = measure(rm, heads, T.bone_frames(wp), idx, rest)
    print(f"\nMixamo-named rig with other proportions (arms x1.15, legs x0.9, spine x1.1): limb directions "
          f"{dirs:.4f} deg; positions differ by design: left wrist {err['left_wrist']:.1f} cm, left ankle "
          f"{err['left_ankle']:.2f} cm, head {err['head']:.1f} cm")


def blender_table(motion) -> None:
    import bpy

    import mmd_blender
    from blender_rigs import build_armature, enable_rigify, rigify_rig
    from mmd_blender import retarget, rig

    if not hasattr(bpy.types.Scene, "vr_mocap"):
        mmd_blender.register()
    print(f"\nBlender 5.0 (bpy {bpy.app.version_string}), panel path (the panel's settings + the Retarget operator), bones as "
          f"Blender evaluates them, {motion.num_frames} frames:\n")
    print("| rig | solve | keyed bones | wrist/ankle error (cm) | limb direction error (deg) | retarget time (s) |")
    print("|---|---|---|---|---|---|")
    rows = [(n, False) for n in RS.ALL_RIGS] + [("cc_base", True), ("rigify (generated)", False)]
    for name, apose in rows:
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scene.render.fps, scene.render.fps_base = 60, 1.0
        scene.frame_start = scene.frame_current = 1
        src, _ = rig.add_result(scene, motion, name="sample", proxy_mesh=False)
        measure_names = None
        if name == "rigify (generated)":
            if not enable_rigify():
                print("| rigify (generated) | - | - | no Rigify in this Blender | - | - |")
                continue
            obj, _ = rigify_rig(scene)
            measure_names = {20: "DEF-hand.L", 21: "DEF-hand.R", 7: "DEF-foot.L", 8: "DEF-foot.R",
                             16: "DEF-upper_arm.L", 17: "DEF-upper_arm.R", 18: "DEF-forearm.L", 19: "DEF-forearm.R",
                             1: "DEF-thigh.L", 2: "DEF-thigh.R", 4: "DEF-shin.L", 5: "DEF-shin.R",
                             10: "DEF-toe.L", 11: "DEF-toe.R"}
        else:
            obj = build_armature(RS.build(name, apose=apose), scene)
        s = scene.vr_mocap.retarget
        s.source, s.target = src, obj
        t0 = time.perf_counter()
        bpy.ops.vrmocap.retarget()
        dt = time.perf_counter() - t0
        info = __import__("json").loads(obj.animation_data.action[retarget.ACTION_PROP])
        rig_data = retarget.read_rig(obj)
        idx = TM.resolve_target_map(info["mapping"], rig_data)
        mo, frame_start, rest, _ = retarget.source_motion(src, scene)
        rm = T.retarget_to_rig(mo.local_rot.double().numpy(), mo.trans.double().numpy(), rest, rig_data, idx, fps=mo.fps)
        frames = frame_start + np.arange(rm.num_frames)
        w = np.array(obj.matrix_world)
        wp = np.stack([w @ retarget._evaluated_matrices(scene, obj, f) for f in frames])
        names = {j: b for j, b in idx.items()}
        order = {pb.name: i for i, pb in enumerate(obj.pose.bones)}
        if measure_names:
            for j, b in measure_names.items():
                names[j] = order[b]
        pos, dirs = measure(rm, wp[..., :3, 3], T.bone_frames(wp), names, rest)
        label = f"{name}{' (A-pose)' if apose else ''}"
        keyed = len({fc.data_path.split('"')[1] for fc in retarget.anim.action_fcurves(obj)})
        print(f"| {label} | {info['solve']} | {keyed} | {pos:.4f} | {dirs:.4f} | {dt:.2f} |")


def main() -> int:
    motion = load_motion(HERE.parent / "assets" / "sample_take.bvh")
    rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()
    math_table(motion, rest)
    import importlib.util

    if importlib.util.find_spec("bpy") is None:
        print("\n(no bpy: Blender figures skipped)")
        return 0
    blender_table(motion)
    return 0


if __name__ == "__main__":
    sys.exit(main())
