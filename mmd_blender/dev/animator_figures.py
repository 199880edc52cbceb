"""The README's "Animator workflow" figures: ``python -m mmd_blender.dev.animator_figures [--json OUT]``.

Bundled weights, CPU, seed 0, against the ground truth assets/sample_take.bvh (the take the bundled
recording was made from) and a copy of the recording made by a performer 0.88 times as tall
(``python -m model.tracking.synth assets/sample_take.bvh --scale 0.88``, written to a temporary folder).
No bpy: the same pipeline (mmd_blender/pipeline.py) the add-on and ``mmd_convert`` run.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from .. import pipeline
from ..model_api import model

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "assets" / "sample_vr_recording.csv"
TAKE = ROOT / "assets" / "sample_take.bvh"


def _metrics(take, rec, finish, gt) -> dict:
    result, raw, cal, report = pipeline.run_take(take, rec, finish, seed=0)
    m = pipeline.evaluate_result(result, gt).metrics
    out = {"scale": cal.scale, "mpjpe": m["mpjpe"], "hand_pe": m["hand_pe"], "lower_pe": m["lower_pe"],
           "jitter": m["jitter"]}
    out.update(model.cleanup_metrics(result, report.contacts if report.contacts.size else None, take.joints))
    return out, result, raw


def _worst_joint(motion) -> dict:
    """The joint with the most jerk (mean over frames, 10^2 m/s^3, as the jitter metric): where a cleanup
    step that snaps (an IK flip) shows, which the all-joint mean dilutes."""
    from model.body import skeleton
    from model.eval.metrics import JITTER_UNIT, jerk

    per_joint = jerk(motion.global_joints()[0], float(motion.fps)).mean(dim=0) / JITTER_UNIT
    j = int(per_joint.argmax())
    return {"joint": skeleton.JOINT_NAMES[j], "jitter": float(per_joint[j])}


def figures() -> dict:
    import torch

    torch.set_num_threads(1)
    rec = pipeline.reconstructor(None, "cpu")
    gt1 = model.load_motion(TAKE, fps=60.0)
    out: dict = {"detection": {}, "offsets": {}, "feet": {}, "smoothing": {}, "keys": {}}
    # A: defaults that work
    auto = pipeline.load_tracking_take(SAMPLE)
    out["detection"] = {"line": pipeline.detection_line(auto), "warnings": auto.warnings}
    for off in ("auto", "none", "quest", "index"):
        take = auto if off == "auto" else pipeline.load_tracking_take(SAMPLE, offsets=off)
        raw_fin = pipeline.Finish(calibrate=False, feet=False, pin=False)
        out["offsets"][off] = {"raw_mpjpe": _metrics(take, rec, raw_fin, gt1)[0]["mpjpe"],
                               "default_mpjpe": _metrics(take, rec, pipeline.Finish(), gt1)[0]["mpjpe"]}
    # B, C: the sample and a 0.88 performer
    with tempfile.TemporaryDirectory() as tmp:
        short = Path(tmp) / "sample_x088.csv"
        from model.tracking import synth

        synth.main([str(TAKE), "-o", str(short), "--scale", "0.88"])
        for name, path, s in (("sample", SAMPLE, 1.0), ("x0.88", short, 0.88)):
            gt = model.Motion(gt1.local_rot, gt1.trans * s, 60.0, scale=s)
            take = pipeline.load_tracking_take(path)
            rows = {}
            for label, fin in (("no calibration, no cleanup", pipeline.Finish(calibrate=False, feet=False, pin=False)),
                               ("calibrated, no cleanup", pipeline.Finish(feet=False, pin=False)),
                               ("locking off (--no-feet)", pipeline.Finish(feet=False)),
                               ("default (locking on)", pipeline.Finish())):
                rows[label] = _metrics(take, rec, fin, gt)[0]
            out["feet"][name] = rows
    # D: smoothing and key reduction on the default result
    base, result, _ = _metrics(auto, rec, pipeline.Finish(), gt1)
    sigma = model.DEFAULT_SIGMA_S
    smooth, sresult, _ = _metrics(auto, rec, pipeline.Finish(smooth_s=sigma), gt1)
    out["smoothing"] = {"sigma_s": sigma, "jitter_off": base["jitter"], "jitter_on": smooth["jitter"],
                        "jitter_cut": 1 - smooth["jitter"] / base["jitter"], "mpjpe_off": base["mpjpe"],
                        "mpjpe_on": smooth["mpjpe"], "hand_pe_off": base["hand_pe"],
                        "hand_pe_on": smooth["hand_pe"], "wrist_cm_on": smooth.get("wrist_cm"),
                        "worst_joint_off": _worst_joint(result), "worst_joint_on": _worst_joint(sresult)}
    out["smoothing"]["sweep"] = {}
    for s in (0.02, 0.03, 0.04, 0.05, 0.1):
        m = _metrics(auto, rec, pipeline.Finish(smooth_s=s), gt1)[0]
        out["smoothing"]["sweep"][f"{s:g}"] = {"jitter_cut": 1 - m["jitter"] / base["jitter"],
                                               "mpjpe_rise": m["mpjpe"] - base["mpjpe"], "hand_pe": m["hand_pe"]}
    lay = model.rig_layout(result.rest_joints().double(), naming="blender", root=True, lift=True)
    import numpy as np

    from model.cleanup import keys as K

    for label, motion in (("default", result), (f"default + smoothing {sigma:g} s", sresult)):
        pose = model.rig_pose(motion.local_rot, motion.trans, lay, fps=motion.fps)
        keys, slope = model.reduce_rig_keys(pose, lay, tol=0.005)
        dense = pose.flat()
        approx = dense.copy()
        for (_, _, cols), kk in zip(model.rig_groups(pose), keys):
            approx[:, cols] = K.hermite(kk, dense[kk][:, cols], slope[kk][:, cols], len(dense))
        err = np.linalg.norm(model.rig_heads(pose.with_flat(approx), lay) - model.rig_heads(pose, lay), axis=-1).max()
        out["keys"][label] = {"kept": model.key_fraction(pose, keys), "max_error_cm": float(err * 100)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    res = figures()
    print(json.dumps(res, indent=1, default=float))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
