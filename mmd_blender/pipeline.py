"""The steps every front end shares (operators, the headless batch command, the demo), without bpy.

A *take* is one input recording as the extension keeps it: per-frame world transforms of the SMPL head
and wrist joints (Blender Z-up metres; what the model sees and what the empties show), the raw device
poses and device->joint offsets they came from (so a T-pose calibration can redo the offsets), its
frame rate and its source. A *result* is the reconstructed SMPL motion.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import deps
from .model_api import model

TRACKING_SUFFIXES = (".csv", ".tsv", ".txt", ".jsonl", ".json", ".bvh")
MOTION_SUFFIXES = (".npz",)
INPUT_SUFFIXES = TRACKING_SUFFIXES + MOTION_SUFFIXES
MODEL_FPS = 60.0  # the rate the model runs at (Reconstructor.fps); takes are made at it

Progress = Callable[[int, int], None]


@dataclass
class Take:
    """One input recording, ready for the model."""

    name: str
    source: str
    fps: float
    joints: np.ndarray                # (N, 3, 4, 4) head, left wrist, right wrist joint world transforms
    devices: np.ndarray | None = None  # (N, 3, 4, 4) device poses before offsets (None: ground truth)
    offsets: dict | None = None        # model.tracking.recording.Offsets.to_dict() turning devices into joints
    kind: str = "tracking"             # or "ground_truth" (benchmark mode: input synthesised by FK)
    warnings: list[str] = field(default_factory=list)
    ground_truth: Any = None           # model.body.motion.Motion in benchmark mode
    info: dict = field(default_factory=dict)  # what the loader detected (Tracking.info: convention, offsets, ...)

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps

    def sparse(self) -> Any:
        """(N, 54) float32 torch tensor: the model input (model.body.features.sparse_from_globals).

        A ground-truth take that still holds its motion gets exactly the protocol input of
        ``python -m model.eval`` (model.eval.evaluate.sparse_input), so both report the same metrics.
        """
        torch = deps.require_torch()
        if self.ground_truth is not None and self.ground_truth.num_frames == self.num_frames:
            return model.sparse_input(self.ground_truth)
        m = torch.from_numpy(np.ascontiguousarray(self.joints, dtype=np.float64))
        return model.sparse_from_globals(m[..., :3, :3], m[..., :3, 3]).float()


def _stack(trk: Any) -> np.ndarray:
    return np.stack([np.asarray(trk.head), np.asarray(trk.left), np.asarray(trk.right)], axis=1).astype(np.float64)


def take_from_raw(raw: Any, offsets: Any, name: str, source: str) -> Take:
    """Device poses (a model.tracking.recording.Tracking loaded with offsets="none") + offsets -> Take."""
    off = offsets if isinstance(offsets, model.Offsets) else (
        model.offset_preset(offsets) if isinstance(offsets, str) else model.Offsets.from_dict(offsets))
    joints = model.apply_offsets(raw, off)
    warnings = list(getattr(raw, "warnings", ()) or ()) + list(off.notes)
    return Take(name=name, source=source, fps=float(raw.fps), joints=_stack(joints), devices=_stack(raw),
                offsets=off.to_dict(), warnings=warnings)


def load_tracking_take(path: str | Path, *, offsets: Any = "auto", **options: Any) -> Take:
    """A tracking file (CSV/TSV/JSONL/BVH) -> Take; options go to model.tracking.recording.load_tracking.

    offsets="auto" (the default) detects them (model/tracking/detect.py); ``Take.info`` says what was
    chosen and how sure (``detection_line``)."""
    deps.require_torch()
    path = Path(path)
    opts = {k: v for k, v in options.items() if v is not None}
    opts.setdefault("fps", MODEL_FPS)
    if isinstance(offsets, str) and offsets == "auto":
        trk = model.load_tracking(path, offsets="auto", **opts)
        take = take_from_raw(model.remove_offsets(trk), trk.info["offsets_matrices"], path.stem, str(path))
        take.info = dict(trk.info)
    else:
        raw = model.load_tracking(path, offsets="none", **opts)
        take = take_from_raw(raw, offsets, path.stem, str(path))
        take.info = {**raw.info, "offsets": model.Offsets.from_dict(take.offsets).name, "offsets_how": "given"}
    take.warnings = list(dict.fromkeys(take.warnings))  # a T-pose note is both a loader warning and an offsets note
    return take


def detection_line(take: Take) -> str:
    """'FILE: convention unity (high confidence 0.97); offsets quest (...); units m' ("" for ground truth)."""
    if not take.info:
        return ""
    return model.detection_summary(take.info, Path(take.source).name if take.source else take.name)


def take_from_matrices(times: np.ndarray, head: np.ndarray, left: np.ndarray, right: np.ndarray, *,
                       name: str, source: str, offsets: str = "none", convention: str = "blender") -> Take:
    """Device world matrices sampled from scene objects (Blender world, metres) -> Take at the model rate."""
    deps.require_torch()
    raw = model.tracking_from_matrices(np.asarray(times, dtype=np.float64), head, left, right,
                                          convention=convention, units="m", offsets="none", fps=MODEL_FPS,
                                          source=source)
    return take_from_raw(raw, offsets, name, source)


def take_from_motion(motion: Any, name: str, source: str) -> Take:
    """Benchmark mode: a full-body SMPL motion -> Take whose input is the FK of head and wrists.

    The FK uses the protocol's skeleton (male zero shape, whatever the file's gender), as
    model.eval.evaluate does: the empties show exactly what the model is given.
    """
    torch = deps.require_torch()
    rest = model.skeleton.rest_joints("male", dtype=torch.float64)
    local_rot, trans = motion.local_rot.double(), motion.trans.double()
    if abs(float(motion.fps) - MODEL_FPS) > 1e-6:
        local_rot, trans = model.resample(local_rot, trans, float(motion.fps), MODEL_FPS)
        motion = model.Motion(local_rot, trans, MODEL_FPS, gender=motion.gender,
                                                     betas=motion.betas, source=motion.source, meta=motion.meta)
    pos, rot = model.skeleton.forward_kinematics(local_rot, trans, rest)
    idx = list(model.skeleton.SPARSE_JOINTS)
    mats = np.zeros((pos.shape[0], 3, 4, 4))
    mats[..., :3, :3] = rot[:, idx].numpy()
    mats[..., :3, 3] = pos[:, idx].numpy()
    mats[..., 3, 3] = 1.0
    return Take(name=name, source=source, fps=float(motion.fps), joints=mats, kind="ground_truth",
                ground_truth=motion)


def load_motion_take(path: str | Path, fps: float = MODEL_FPS) -> Take:
    """AMASS .npz (or a full-body BVH) ground truth -> benchmark-mode Take."""
    deps.require_torch()
    path = Path(path)
    motion = model.load_motion(path, fps=fps)
    return take_from_motion(motion, path.stem, str(path))


def load_ground_truth(path: str | Path, fps: float = MODEL_FPS) -> Any:
    """An AMASS .npz or full-body BVH (retargeted to SMPL) as a model.body.motion.Motion at ``fps``."""
    deps.require_torch()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "No such file", str(path))
    if path.suffix.lower() not in (".npz", ".bvh"):
        raise model.InputError(f"{path.name}: ground truth must be an AMASS .npz or a full-body .bvh")
    return model.load_motion(path, fps=fps)


def load_any_take(path: str | Path, **tracking_options: Any) -> Take:
    """What the batch command does with one input: .npz -> ground truth, else tracking.

    A .bvh is read as tracking first and, if that fails, as a full-body motion.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise FileNotFoundError(2, "No such file", str(path))
    if suffix in MOTION_SUFFIXES:
        return load_motion_take(path)
    if suffix not in TRACKING_SUFFIXES:
        raise model.InputError(f"{path.name}: unsupported file type {suffix or '(none)'} "
                         f"(expected one of {', '.join(INPUT_SUFFIXES)})")
    try:
        return load_tracking_take(path, **tracking_options)
    except ValueError as tracking_error:
        if suffix != ".bvh":
            raise
        try:
            return load_motion_take(path)
        except ValueError:
            raise tracking_error from None


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files as given, folders expanded (sorted) to the supported files directly inside them."""
    return scan_inputs(inputs)[0]


_OTHER_FILES_LISTED = 10  # per folder; more files of other types are summed up in one line


def scan_inputs(inputs: list[str]) -> tuple[list[Path], list[tuple[Path, str]]]:
    """(files to convert, [(path, why it is skipped)]): files as given; folders expanded (sorted) to the
    supported files directly inside them, every other entry of a folder listed with the reason it is
    skipped (a folder, a broken or looping link, another file type)."""
    out: list[Path] = []
    skipped: list[tuple[Path, str]] = []
    for s in inputs:
        p = Path(s)
        if not p.is_dir():
            out.append(p)  # a missing or unsupported file named explicitly fails with its reason
            continue
        try:
            entries = sorted(p.iterdir())
        except OSError as ex:
            skipped.append((p, f"cannot list the folder ({model.one_line(ex)})"))
            continue
        others: list[Path] = []
        for c in entries:
            looks = c.suffix.lower() in INPUT_SUFFIXES
            try:
                if c.is_file():
                    (out if looks else others).append(c)
                elif c.is_dir():
                    skipped.append((c, "a folder inside an input folder (folders are not searched)"))
                elif c.is_symlink():
                    skipped.append((c, "a broken or looping symbolic link"))
                else:
                    skipped.append((c, "not a regular file"))
            except OSError as ex:
                skipped.append((c, f"cannot be read ({model.one_line(ex)})"))
        for c in others[:_OTHER_FILES_LISTED]:
            skipped.append((c, f"not an input type ({c.suffix or 'no suffix'}; inputs: {', '.join(INPUT_SUFFIXES)})"))
        if len(others) > _OTHER_FILES_LISTED:
            skipped.append((p / "...", f"{len(others) - _OTHER_FILES_LISTED} more files of other types in {p}"))
    return out, skipped


# --------------------------------------------------------------------------------------------------
# Model

_RECONSTRUCTORS: dict[tuple[str, str], Any] = {}
_LOCK = threading.Lock()


def reconstructor(weights: str | Path | None = None, device: str = "auto") -> Any:
    """A model.nn.inference.Reconstructor, cached per (weights, device) so weights load once per session."""
    deps.require_torch()
    if weights in (None, ""):
        weights = deps.bundled_weights()
        if weights is None:
            raise model.WeightsError(
                "no model weights: this build of the extension ships none (the weights are CC BY-NC 4.0, which the "
                "Blender Extensions Platform does not host); download mmd_weights.safetensors from the project's "
                "releases and set it in Preferences > Add-ons > MMD for Blender > Weights")
    if weights is not None and not Path(weights).is_file():
        raise FileNotFoundError(2, "weights file not found", str(weights))
    dev = model.resolve_device(device)
    key = (str(weights or ""), dev)
    with _LOCK:
        rec = _RECONSTRUCTORS.get(key)
        if rec is None:
            rec = model.Reconstructor(weights, device=dev)
            _RECONSTRUCTORS[key] = rec
    return rec


def clear_cache() -> None:
    with _LOCK:
        _RECONSTRUCTORS.clear()


def cancelled_type() -> type[BaseException]:
    """model.nn.inference.Cancelled (the exception a cancelled run raises)."""
    return model.Cancelled


def calibrate_take(take: Take, frame_index: int) -> Take:
    """New offsets from a T-pose at frame_index (model.tracking.recording.calibrate_from_tpose), applied to the devices."""
    deps.require_torch()
    if take.devices is None:
        raise model.InputError(f"{take.name}: a ground-truth take has no device poses to calibrate")
    if not 0 <= frame_index < take.num_frames:
        raise model.InputError(f"{take.name}: frame {frame_index} is outside the take (0..{take.num_frames - 1})")
    d = take.devices
    raw = model.Tracking(times=np.arange(take.num_frames) / take.fps, head=d[:, 0], left=d[:, 1],
                            right=d[:, 2], fps=take.fps, source=take.source)
    offsets = model.calibrate_from_tpose(raw, frame_index)
    return take_from_raw(raw, offsets, take.name, take.source)


def reconstruct(take: Take, rec: Any, *, steps: int | None = None, seed: int = 0, overlap: int | None = None,
                temperature: float | None = None, progress: Progress | None = None,
                cancel: threading.Event | None = None, scale: float = 1.0) -> "Motion":
    """Run the model on a take; raises model.nn.inference.Cancelled when ``cancel`` gets set. ``steps``,
    ``overlap``, ``temperature``: None is the model's default.

    ``scale`` (model/cleanup/calibrate.py): the model sees the tracking shrunk by 1 / scale (an SMPL-sized
    performer) and the result is that motion on the SMPL skeleton scaled by ``scale`` (Motion.scale), so
    the head stays where it was tracked."""
    deps.require_torch()
    if abs(float(take.fps) - float(rec.fps)) > 1e-6:
        raise model.InputError(f"{take.name}: input is {take.fps:g} fps but the model expects {rec.fps:g} fps")
    sparse = take.sparse()
    if scale != 1.0:
        sparse = sparse.clone()
        sparse[:, 36:54] /= float(scale)  # positions and position velocities (body/features.py)
    out = rec.run(sparse, steps=steps, seed=seed, overlap=overlap, temperature=temperature, progress=progress,
                  cancel=cancel)
    return model.Motion(out.local_rot.detach().cpu(), out.trans.detach().cpu() * float(scale), float(out.fps),
                        source=take.name, scale=float(scale))


def resample_result(result: "Motion", fps: float) -> "Motion":
    """The result by time at another frame rate (the scene's)."""
    rot, trans = model.resample(result.local_rot, result.trans, result.fps, fps)
    return model.Motion(rot, trans, float(fps), source=result.source, scale=float(result.scale))


def export_amass(path: str | Path, motion: "Motion") -> Path:
    """An AMASS npz (SMPL order, betas 0) of a result; a performer-scaled skeleton adds its scale as
    ``mmd_scale`` (AMASS readers ignore the key; the translation is the performer's own)."""
    path = Path(path)
    model.write_amass(path, motion)
    if float(getattr(motion, "scale", 1.0)) != 1.0:
        with np.load(path) as z:
            data = dict(z)
        np.savez(path, **data, mmd_scale=np.array(float(motion.scale)))
    return path


def export_bvh(path: str | Path, motion: "Motion") -> Path:
    """A BVH (Y-up, metres, SMPL joint names) of a result on its own (performer-scaled) skeleton."""
    path = Path(path)
    model.write_bvh(path, model.motion_to_bvh(motion.local_rot, motion.trans, motion.fps,
                                              rest=motion.rest_joints().double()))
    return path


# --------------------------------------------------------------------------------------------------
# Performer calibration and cleanup (model/cleanup/): what turns the raw result into the one keyed

@dataclass
class Finish:
    """The post-processing of a run, as the panel, the operator and ``mmd_convert`` set it."""

    calibrate: bool = True            # scale the skeleton to the performer (model/cleanup/calibrate.py)
    height: float | None = None       # the performer's height in metres (None: from the head)
    scale: float | None = None        # a skeleton scale given outright
    feet: bool = True                 # foot contacts, locking, floor (model/cleanup/clean.py)
    pin: bool = True                  # head and wrists exactly on the tracking
    smooth_s: float = 0.0             # Gaussian sigma in seconds (0: off; model/cleanup/smooth.py)

    @property
    def cleans(self) -> bool:
        return self.feet or self.pin or self.smooth_s > 0


def calibrate_performer(take: Take, finish: Finish | None = None) -> Any:
    """The skeleton scale and floor for a take (model.calibrate_performer); SMPL size for ground truth."""
    finish = finish or Finish()
    if take.kind == "ground_truth" or not finish.calibrate:
        scale = finish.scale if finish.scale is not None else 1.0
        return model.calibrate_performer(take.joints[:, 0, 2, 3], scale=scale)
    return model.calibrate_performer(take.joints[:, 0, 2, 3], height=finish.height, scale=finish.scale,
                                     tpose_frame=take.info.get("tpose_frame"))


def postprocess(take: Take, raw: "Motion", finish: Finish | None = None, floor: float = 0.0) -> tuple["Motion", Any]:
    """(the result to key, model.CleanupReport): smoothing, then head / hand pins and planted feet.

    ``raw`` is the model's result at the take's rate (not changed: keep it as the raw result)."""
    finish = finish or Finish()
    motion = raw
    if finish.smooth_s > 0:
        motion = model.smooth_motion(motion, finish.smooth_s)
    if not (finish.feet or finish.pin):
        return motion, model.CleanupReport()
    targets = take.joints if take.joints.shape[0] == motion.num_frames else None
    if targets is not None and finish.smooth_s > 0:  # the pins would bring the trackers' jitter back
        targets = model.smooth_transforms(targets, motion.fps, finish.smooth_s)
    opts = model.CleanupOptions(pin_head=finish.pin, pin_hands=finish.pin, feet=finish.feet, floor=floor)
    return model.clean_motion(motion, targets, opts)


def finish_lines(take: Take, result: "Motion", cal: Any, report: Any) -> list[str]:
    """What calibration and cleanup did, one line each (warnings start with "warning:"), for the CLI
    and the operator's report."""
    lines = [f"performer {cal.how}"] + [f"warning: {take.name}: {w}" for w in cal.warnings]
    c = getattr(report, "contacts", None)
    if c is not None and c.size:
        m = model.cleanup_metrics(result, c, take.joints if take.joints.shape[0] == result.num_frames else None,
                                  floor=cal.floor)
        lines.append(f"feet planted {100 * c[0].mean():.0f}% (left) / {100 * c[1].mean():.0f}% (right) of the frames, "
                     f"moving {m['contact_speed_mean_cm_s']:.2f} cm/s while planted; lowest sole "
                     f"{m['lowest_cm']:+.1f} cm, deepest below the floor {m['below_cm']:.1f} cm"
                     + (f"; head / wrists within {m['head_cm']:.1f} / {m['wrist_cm']:.1f} cm of the tracking"
                        if "head_cm" in m else ""))
    return lines


def run_take(take: Take, rec: Any, finish: Finish | None = None, **run_options: Any) -> tuple["Motion", "Motion", Any, Any]:
    """Calibrate, reconstruct and clean up one take: (result, raw result, calibration, cleanup report)."""
    finish = finish or Finish()
    cal = calibrate_performer(take, finish)
    raw = reconstruct(take, rec, scale=cal.scale, **run_options)
    result, report = postprocess(take, raw, finish, cal.floor)
    return result, raw, cal, report


@dataclass
class Evaluation:
    """A reconstruction scored against ground truth at the model rate (model.eval.evaluate's numbers)."""

    metrics: dict            # exactly model.eval.metrics.RESULT_KEYS (model.eval.evaluate.evaluate_motion)
    errors: np.ndarray       # (N, 22) per-frame per-joint position error, cm
    fps: float
    warnings: list[str] = field(default_factory=list)


def evaluate_result(result: "Motion", ground_truth: Any) -> Evaluation:
    """Metrics and per-joint errors of a result against a ground-truth Motion, both from frame 0.

    The two are time-aligned by their first frames; a length mismatch is trimmed to the shorter one
    (with a warning), a rate mismatch resamples the result to the ground truth's rate.
    """
    torch = deps.require_torch()
    warnings = []
    gt = ground_truth
    if abs(float(result.fps) - float(gt.fps)) > 1e-6:
        result = resample_result(result, float(gt.fps))
    n = min(int(result.local_rot.shape[0]), gt.num_frames)
    if n != gt.num_frames or n != int(result.local_rot.shape[0]):
        warnings.append(f"reconstruction has {int(result.local_rot.shape[0])} frames and ground truth "
                        f"{gt.num_frames}: compared over the first {n}")
        gt = model.Motion(gt.local_rot[:n], gt.trans[:n], gt.fps, gender=gt.gender, betas=gt.betas,
                               source=gt.source, meta=gt.meta)
        result = model.Motion(result.local_rot[:n], result.trans[:n], result.fps, source=result.source)
    with torch.no_grad():
        metrics = model.evaluate_motion(result, gt)
        errors = model.joint_errors(result, gt)
    return Evaluation(dict(metrics), np.asarray(errors, dtype=np.float64), float(gt.fps), warnings)


# --------------------------------------------------------------------------------------------------
# Errors

def is_expected_error(ex: BaseException) -> bool:
    """Bad input or setup the user can fix (a model.InputError, a path the OS refuses, no torch): one line
    is the whole story. Anything else is a bug and keeps its traceback in the console."""
    return model.is_input_error(ex) or isinstance(ex, deps.MissingTorch)


def error_line(ex: BaseException, path: str | Path | None = None) -> str:
    """An exception as one readable line (no traceback), prefixed with the file name when it lacks it."""
    if not is_expected_error(ex):
        return f"internal error ({type(ex).__name__}: {model.one_line(ex)}); the traceback is in the console"
    text = model.one_line(ex)
    names_its_file = bool(getattr(ex, "path", None))  # e.g. the ground truth: that file is the one at fault
    if path is not None and not isinstance(ex, deps.MissingTorch) and not names_its_file:  # (no torch: not the file)
        name = Path(path).name
        if name and name not in text:
            text = f"{name}: {text}"
    return text
