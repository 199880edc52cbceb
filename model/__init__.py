"""Motion Mamba Diffusion (MMD) and everything around it that runs without Blender.

Never imports bpy: the Blender extension (mmd_blender/), the CLIs and the tests share this package.

Layers, each importing only from those before it (tests/test_layers.py enforces it):

    errors, paths,   the one bad-input hierarchy; where bundled files live; header-first text reading
    textfile
    geom/            rotations (torch and numpy twins), frame conventions
    body/            SMPL skeleton + FK, the one motion type, protocol features, body mesh
    mocap/           motion files: BVH, AMASS, retargeting any BVH skeleton to SMPL and SMPL onto any
                     humanoid armature, resampling
    tracking/        VR recordings: formats, conventions, units, device offsets, synthetic recordings
    cleanup/         post-processing of a Motion: performer scale, head/hand pins, foot contacts, smoothing, keys
    corpus/          the Bandai dataset cache, splits, training windows (development only)
    nn/              config, Mamba layers + scan kernels (nn/ops), denoisers, diffusion, weights, inference
    eval/            the paper's metrics, evaluation CLI, baselines, per-joint heatmap data
    train/, bench/   training and benchmark CLIs (development only)
    convert          file-to-file CLI and the armature layout math shared with the add-on

This module is the public API: every name in ``__all__`` is resolved on first use (PEP 562), so
``import model`` itself needs neither torch nor numpy; the add-on reaches the model only through it.
"""
from __future__ import annotations

import importlib
from typing import Any

# public name -> "module" (the name is an attribute of it) or "module:" (the name is the module itself)
_EXPORTS: dict[str, str] = {
    # errors (standard library only)
    "InputError": "errors", "MotionFormatError": "errors", "BVHError": "errors", "AmassFormatError": "errors",
    "JointMapError": "errors", "TrackingFormatError": "errors", "WeightsError": "errors", "OptionError": "errors",
    "is_input_error": "errors", "one_line": "errors",
    # modules used as namespaces
    "skeleton": "body.skeleton:", "colormap": "eval.colormap:", "heatmap": "eval.heatmap:",
    # geometry and body
    "axis_angle_to_matrix": "geom.rotations", "matrix_to_quaternion": "geom.rotations",
    "Motion": "body.motion", "sparse_from_globals": "body.features",
    "BodyMesh": "body.mesh", "load_body_mesh": "body.mesh", "smpl_body": "body.mesh",
    # motion files
    "load_motion": "mocap.io", "iter_motion_files": "mocap.io", "read_amass": "mocap.amass",
    "write_amass": "mocap.amass", "read_bvh": "mocap.bvh", "write_bvh": "mocap.bvh",
    # VR tracking
    "Tracking": "tracking.recording", "Offsets": "tracking.recording", "load_tracking": "tracking.recording",
    "apply_offsets": "tracking.recording", "calibrate_from_tpose": "tracking.recording",
    "offset_preset": "tracking.recording", "tracking_from_matrices": "tracking.recording",
    "write_tracking": "tracking.recording", "write_device_recording": "tracking.recording",
    "CONVENTIONS": "tracking.recording", "UNITS": "tracking.recording", "TIME_UNITS": "tracking.recording",
    "OFFSET_PRESETS": "tracking.recording", "remove_offsets": "tracking.recording",
    "detection_summary": "tracking.detect",
    # the network and inference
    "Reconstructor": "nn.inference", "Cancelled": "nn.inference",
    "available_devices": "nn.inference", "resolve_device": "nn.inference",
    "load_weights": "nn.weights", "save_weights": "nn.weights", "read_info": "nn.weights",
    "ModelConfig": "nn.network", "named_config": "nn.network", "build_denoiser": "nn.network",
    # evaluation
    "evaluate_motion": "eval.evaluate", "joint_errors": "eval.evaluate", "result_json": "eval.evaluate",
    "sparse_input": "eval.evaluate", "TABLE_HEADERS": "eval.metrics",
    # performer calibration and cleanup of a result
    "Calibration": "cleanup.calibrate", "calibrate_performer": "cleanup.calibrate",
    "CleanupOptions": "cleanup.clean", "CleanupReport": "cleanup.clean", "clean_motion": "cleanup.clean",
    "cleanup_metrics": "cleanup.clean", "sole_height": "cleanup.clean", "smooth_motion": "cleanup.smooth",
    "smooth_transforms": "cleanup.smooth", "DEFAULT_SIGMA_S": "cleanup.smooth",
    "key_handles": "cleanup.keys",
    # armature layout and conversion
    "RigLayout": "convert", "rig_layout": "convert", "rig_channels": "convert", "RigPose": "convert",
    "rig_pose": "convert", "rig_heads": "convert", "reduce_rig_keys": "convert", "key_fraction": "convert",
    "bone_names": "convert", "rig_groups": "convert", "BLENDER_NAMES": "convert", "ROOT_NAME": "convert",
    "make_quaternions_continuous": "convert", "motion_to_bvh": "convert", "resample": "convert",
    "Y_UP_TO_Z_UP": "geom.frames",
    # retargeting onto the animator's own armature (mocap/target.py, mocap/target_map.py)
    "TargetRig": "mocap.target", "RigMotion": "mocap.target", "retarget_to_rig": "mocap.target",
    "rotation_channels": "mocap.target", "pose_rig": "mocap.target",
    "continuous_quaternions": "mocap.target",
    "Detection": "mocap.target_map", "detect_target_map": "mocap.target_map", "resolve_target_map": "mocap.target_map",
    "check_target_map": "mocap.target_map", "read_target_map": "mocap.target_map",
    "write_target_map": "mocap.target_map", "target_map_names": "mocap.target_map",
    "target_map_properties": "mocap.target_map", "TARGET_REQUIRED": "mocap.target_map",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    target = _EXPORTS.get(name)
    if target is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module_name, _, whole = target.partition(":")
    module = importlib.import_module(f"{__name__}.{module_name}")
    value = module if target.endswith(":") else getattr(module, name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
