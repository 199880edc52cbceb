"""Per-joint error heatmaps: what the Blender layer shows and exports, as plain numpy (no bpy).

Errors are the (N, 22) per-frame per-joint position errors in cm of a reconstruction against its
ground truth (model.evaluate.joint_errors, at the model rate). A mesh vertex gets the error of its
bones blended by its skinning weights, ``W @ e``, and *then* the colour map, so colours vary smoothly
over the skin and always lie on the map the legend shows.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import colormap
from ..body import skeleton


def errors_at(errors: np.ndarray, index: float) -> np.ndarray:
    """(22,) errors at a fractional frame index: linear between frames, clamped to the ends."""
    e = np.asarray(errors, dtype=np.float64)
    n = e.shape[0]
    x = min(max(float(index), 0.0), float(n - 1))
    i0 = int(math.floor(x))
    i1 = min(i0 + 1, n - 1)
    w = x - i0
    return e[i0] * (1.0 - w) + e[i1] * w


def vertex_errors(weights: np.ndarray, joint_errors: np.ndarray) -> np.ndarray:
    """(V, 22) skinning weights x (22,) errors -> (V,) per-vertex error (rows renormalised)."""
    w = np.asarray(weights, dtype=np.float64)
    s = w.sum(axis=1)
    return (w @ np.asarray(joint_errors, dtype=np.float64)) / np.where(s > 0, s, 1.0)


def vertex_colours(weights: np.ndarray, joint_errors: np.ndarray, vmin: float, vmax: float,
                   name: str = colormap.DEFAULT_NAME) -> np.ndarray:
    """(V, 4) float32 scene-linear RGBA of the mesh (what a Blender FLOAT_COLOR attribute holds)."""
    srgb = colormap.apply(vertex_errors(weights, joint_errors), vmin, vmax, name)
    out = np.ones((srgb.shape[0], 4), dtype=np.float32)
    out[:, :3] = colormap.srgb_to_linear(srgb)
    return out


@dataclass
class Summary:
    """Where a take goes wrong: per-joint means, the worst joints, the worst frame and stretch."""

    per_joint_cm: list[float]
    worst_joints: list[tuple[str, float]]
    worst_frame: int                 # model-rate frame index of the highest per-frame mean error
    worst_frame_cm: float
    worst_range: tuple[int, int]     # model-rate frame indices (inclusive) of the worst window
    worst_range_cm: float
    window_s: float
    frames: int
    fps: float

    def to_dict(self) -> dict:
        d = asdict(self)
        d["worst_joints"] = [{"joint": j, "mean_cm": v} for j, v in self.worst_joints]
        d["worst_range"] = list(self.worst_range)
        return d


def summarise(errors: np.ndarray, fps: float, *, top: int = 3, window_s: float = 1.0) -> Summary:
    """Per-joint mean error, the ``top`` worst joints, the worst frame and the worst ``window_s`` window."""
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != skeleton.NUM_JOINTS or e.shape[0] == 0:
        raise ValueError(f"errors must be (N, {skeleton.NUM_JOINTS}) with N >= 1, got {e.shape}")
    per_joint = e.mean(axis=0)
    order = np.argsort(-per_joint, kind="stable")[:top]
    per_frame = e.mean(axis=1)
    worst = int(np.argmax(per_frame))
    w = max(1, min(e.shape[0], int(round(window_s * fps))))
    csum = np.concatenate([[0.0], np.cumsum(per_frame)])
    means = (csum[w:] - csum[:-w]) / w
    start = int(np.argmax(means))
    return Summary(per_joint_cm=[float(v) for v in per_joint],
                   worst_joints=[(skeleton.JOINT_NAMES[int(j)], float(per_joint[j])) for j in order],
                   worst_frame=worst, worst_frame_cm=float(per_frame[worst]),
                   worst_range=(start, start + w - 1), worst_range_cm=float(means[start]),
                   window_s=float(w / fps), frames=int(e.shape[0]), fps=float(fps))


def write_errors_csv(path: str | Path, errors: np.ndarray, fps: float, frame_start: float = 0.0,
                     scene_fps: float | None = None) -> Path:
    """One row per frame: frame index, scene frame, time (s), the 22 joint errors (cm), their mean."""
    e = np.asarray(errors, dtype=np.float64)
    scene_fps = fps if scene_fps is None else scene_fps
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        out = csv.writer(f)
        out.writerow(["frame", "scene_frame", "time_s", *(f"{n}_cm" for n in skeleton.JOINT_NAMES), "mean_cm"])
        for i, row in enumerate(e):
            t = i / fps
            out.writerow([i, f"{frame_start + t * scene_fps:.6g}", f"{t:.6f}", *(f"{v:.6f}" for v in row),
                          f"{row.mean():.6f}"])
    return path


def read_errors_csv(path: str | Path) -> np.ndarray:
    """The (N, 22) errors back from :func:`write_errors_csv`."""
    with Path(path).open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    return np.asarray([[float(v) for v in r[3:3 + skeleton.NUM_JOINTS]] for r in rows[1:]], dtype=np.float64)


def _finite(v: object) -> object:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def summary_json(metrics: dict, summary: Summary, **extra: object) -> dict:
    """The JSON summary: metrics (model.evaluate's keys, NaN as null), the worst joints/frames, extras."""
    from .metrics import RESULT_KEYS

    m = {k: _finite(int(metrics[k]) if k in ("n_sequences", "n_frames") else float(metrics[k])) for k in RESULT_KEYS}
    return {"metrics": m, "summary": summary.to_dict(), **extra}


def write_summary_json(path: str | Path, metrics: dict, summary: Summary, **extra: object) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary_json(metrics, summary, **extra), indent=2) + "\n", encoding="utf-8")
    return path
