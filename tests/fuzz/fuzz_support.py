"""What the fuzz suite, the hand-made corpus and the reliability probe share (not collected: no test_ prefix).

- small valid *seed* files for every reader (made in code: no fixture files), and the *readers* themselves
  as ``load(path)`` callables: tracking CSV / long CSV / JSON Lines / JSON array / tracking BVH
  (``model.load_tracking``), AMASS .npz and full-body BVH (``model.load_motion``), joint maps
  (``retarget.load_joint_map``), weights (``nn.weights.load_weights``);
- ``mutate_text`` / ``mutate_bytes``: deterministic edits (a number replaced by a nasty value, lines
  deleted / repeated / swapped, truncation, inserted bytes) that the hypothesis strategies choose;
- ``outcome(load, path)``: "ok" (the result checked: finite, bounded) or "error" (an InputError whose
  message is one printable line); anything else propagates, i.e. is a crash.
"""
from __future__ import annotations

import json
import math
import re
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from model.errors import InputError, is_input_error

# ------------------------------------------------------------------------------------------------
# nasty values and mutations

NASTY = ["nan", "NaN", "inf", "-inf", "1e308", "-1e308", "1e400", "1e155", "-1e155", "0", "-0", "1e-320", "",
         " ", "abc", "1,5", "null", '"', '""', "'", "{", "}", "[", "]", ",", ";", "\t", "9" * 400, "\x00",
         "\x1b[31m", "é", "\ufeff", "1e9", "36000", "-36000", "100000", "1e-7", "true", "[]", "{}", "-1",
         "[[1,0,0,0],5,[0,0,1,0]]", "1" + "0" * 400, "0x1F", "1_000", "+", "-", "..", "1e", "NULL", "None"]

_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _at(frac: float, n: int) -> int:
    return min(n - 1, max(0, int(frac * n))) if n else 0


def mutate_text(text: str, ops: list[tuple]) -> str:
    """Apply edit operations (see ``tests/fuzz/test_fuzz_readers.py`` for the strategy) to a seed text."""
    for op in ops:
        kind = op[0]
        lines = text.split("\n")
        if kind == "num":  # one number replaced by a value
            found = list(_NUMBER.finditer(text))
            if found:
                m = found[_at(op[1], len(found))]
                text = text[:m.start()] + op[2] + text[m.end():]
        elif kind == "del_line" and lines:
            del lines[_at(op[1], len(lines))]
            text = "\n".join(lines)
        elif kind == "dup_line" and lines:
            i = _at(op[1], len(lines))
            lines[i:i + 1] = [lines[i]] * (1 + op[2])
            text = "\n".join(lines)
        elif kind == "swap" and lines:
            i, j = _at(op[1], len(lines)), _at(op[2], len(lines))
            lines[i], lines[j] = lines[j], lines[i]
            text = "\n".join(lines)
        elif kind == "truncate":
            text = text[:_at(op[1], len(text) + 1)]
        elif kind == "insert":
            i = _at(op[1], len(text) + 1)
            text = text[:i] + op[2] + text[i:]
        elif kind == "line" and lines:
            lines[_at(op[1], len(lines))] = op[2]
            text = "\n".join(lines)
    return text


def mutate_bytes(data: bytes, ops: list[tuple]) -> bytes:
    """Byte-level edits: ("truncate", frac), ("flip", frac, byte), ("insert", frac, bytes)."""
    b = bytearray(data)
    for op in ops:
        if op[0] == "truncate":
            del b[_at(op[1], len(b) + 1):]
        elif op[0] == "flip" and b:
            b[_at(op[1], len(b))] = op[2]
        elif op[0] == "insert":
            i = _at(op[1], len(b) + 1)
            b[i:i] = op[2]
    return bytes(b)


# ------------------------------------------------------------------------------------------------
# seeds

def tracking_poses(n: int = 40, rate: float = 60.0) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Times and device poses (OpenXR axes, metres, wxyz) of a person swaying in place (numpy only)."""
    from model.geom.rotations_np import axis_rotation, matrix_to_quat

    t = np.arange(n) / rate
    poses = {}
    for d, x in (("head", 0.0), ("left", -0.3), ("right", 0.3)):
        hand = d != "head"
        p = np.stack([x + 0.05 * np.sin(3 * t), (1.1 if hand else 1.6) + 0.02 * np.sin(5 * t),
                      -0.4 * hand + 0.03 * np.cos(2 * t) - 0.1 * t], axis=1)
        rot = np.stack([axis_rotation("y", 20 * math.sin(2 * s + x)) @ axis_rotation("x", 5 * math.cos(3 * s))
                        for s in t])
        poses[d] = (p, matrix_to_quat(rot))
    return t, poses


def _written(write: Callable[[str], None], suffix: str) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = str(Path(d) / f"seed{suffix}")
        write(p)
        return Path(p).read_bytes()


def seed_csv(n: int = 40, **kw) -> bytes:
    from model.tracking import formats as tf

    t, poses = tracking_poses(n)
    return _written(lambda p: tf.write_csv_wide(p, t, poses, **kw), ".csv")


def seed_csv_long(n: int = 30) -> bytes:
    from model.tracking import formats as tf

    t, poses = tracking_poses(n)
    return _written(lambda p: tf.write_csv_long(p, t, poses), ".csv")


def seed_jsonl(n: int = 30, style: str = "pose") -> bytes:
    from model.tracking import formats as tf

    t, poses = tracking_poses(n)
    return _written(lambda p: tf.write_jsonl(p, t, poses, style=style), ".jsonl")


def seed_json_array(n: int = 30) -> bytes:
    lines = seed_jsonl(n).decode().strip().splitlines()
    return ("[\n" + ",\n".join(lines) + "\n]\n").encode()


def seed_tracking_bvh(n: int = 30) -> bytes:
    from model.mocap import bvh
    from model.tracking import formats as tf

    _, poses = tracking_poses(n)
    cm = {d: (p * 100.0, q) for d, (p, q) in poses.items()}
    return bvh.format_bvh(tf.devices_bvh(60.0, cm, units="cm"), precision=5).encode()


def smpl_motion(n: int = 12, fps: float = 30.0, seed: int = 0):
    """A small SMPL motion (torch): gentle swings of every joint, walking forward."""
    import torch

    from model.body.motion import Motion
    from model.geom import rotations as R
    from model.geom.frames import Y_UP_TO_Z_UP

    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float64) / fps
    aa = 0.3 * torch.rand(22, 3, generator=g, dtype=torch.float64) * torch.sin(4 * t[:, None, None])
    local = R.axis_angle_to_matrix(aa)
    local[:, 0] = torch.as_tensor(Y_UP_TO_Z_UP) @ local[:, 0]
    trans = torch.stack([0.1 * t, -0.5 * t, 0.9 + 0 * t], -1)
    return Motion(local.float(), trans.float(), fps, source="fuzz")


def seed_motion_bvh(n: int = 12) -> bytes:
    from model.convert import motion_to_bvh
    from model.mocap import bvh

    m = smpl_motion(n)
    return bvh.format_bvh(motion_to_bvh(m.local_rot, m.trans, m.fps), precision=5).encode()


def seed_amass_fields(n: int = 12) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"poses": rng.normal(scale=0.2, size=(n, 156)), "trans": np.tile([0.0, 0.0, 0.9], (n, 1)),
            "betas": np.zeros(16), "gender": np.array("male"), "mocap_framerate": np.array(30.0)}


def npz_bytes(fields: dict[str, Any], compressed: bool = False) -> bytes:
    import io

    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **fields)
    return buf.getvalue()


def seed_joint_map() -> bytes:
    from model.mocap.retarget import MAPS_DIR

    return (MAPS_DIR / "mixamo.json").read_bytes()


TINY = {"latent": 8, "window": 16, "blocks": [1, 1, 1, 1, 1], "steps": 1, "d_state": 4}


def weights_parts(seed: int = 0) -> tuple[dict, dict]:
    """(tensors, metadata info) of a tiny valid weights file."""
    import torch

    from model.nn.network import build_denoiser, named_config

    cfg = named_config("mmd", **TINY)
    torch.manual_seed(seed)
    model = build_denoiser(cfg)
    tensors = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    tensors["norm.mean"] = torch.zeros(132)
    tensors["norm.std"] = torch.ones(132)
    return tensors, {"config": cfg.to_dict(), "meta": {"note": "fuzz seed"}}


def write_weights(path: Path, tensors: dict, info: Any, raw_metadata: str | None = None) -> Path:
    from safetensors.torch import save_file

    md = {"mmd": raw_metadata if raw_metadata is not None else json.dumps(info)}
    save_file(tensors, str(path), metadata=md)
    return path


# ------------------------------------------------------------------------------------------------
# readers and the outcome check

def load_tracking(path: Path, **kw):
    from model.tracking.recording import load_tracking as load

    return load(path, **kw)


def load_motion(path: Path, **kw):
    from model.mocap.io import load_motion as load

    return load(path, **kw)


def load_joint_map(path: Path):
    from model.mocap.retarget import SMPL, load_joint_map as load, resolve_joint_map

    label, data = load(path)
    resolve_joint_map(path, list(data.values()) + ["x"], source="fuzz")  # every name it maps is present
    assert all(k in SMPL for k in data)
    return label, data


def load_weights(path: Path):
    from model.nn.weights import load_weights as load

    return load(path)


def check_result(result: Any) -> None:
    """What a reader hands on must be usable: finite numbers, a plausible, bounded length."""
    from model.geom.resample import MAX_DURATION_S

    kind = type(result).__name__
    if kind == "Tracking":
        assert result.num_frames >= 2 and 0 < result.fps <= 1000
        assert result.num_frames <= MAX_DURATION_S * result.fps + 2
        for m in (result.times, result.head, result.left, result.right):
            assert np.isfinite(m).all(), "non-finite tracking"
        assert (np.diff(result.times) > 0).all()
    elif kind == "Motion":
        import torch

        assert result.num_frames >= 1 and 1 <= result.fps <= 1000
        assert result.num_frames <= MAX_DURATION_S * result.fps + 2
        assert bool(torch.isfinite(result.local_rot).all()) and bool(torch.isfinite(result.trans).all())
    elif kind == "Checkpoint":
        import torch

        assert bool(torch.isfinite(result.mean).all()) and bool((result.std > 0).all())
        assert all(bool(torch.isfinite(p).all()) for p in result.model.parameters())
    elif isinstance(result, tuple):  # joint map
        assert isinstance(result[1], dict)
    else:
        raise AssertionError(f"unexpected result {kind}")


def check_message(ex: BaseException) -> str:
    msg = str(ex)
    assert msg and "\n" not in msg and msg.isprintable() and len(msg) <= 2100, repr(msg[:300])
    return msg


# (reader, source "corpus" / "fuzz", "ok" / "warned" / "error" / "crash") -> count, for probe.py
TALLY: Counter = Counter()


def outcome(load: Callable[[Path], Any], path: Path, reader: str = "", source: str = "fuzz") -> tuple[str, str]:
    """("ok", warnings joined) or ("error", the one-line message); any other exception escapes (a crash)."""
    import warnings as pywarnings

    try:
        with pywarnings.catch_warnings():
            pywarnings.simplefilter("error", RuntimeWarning)  # numpy overflow/invalid: a value got through
            try:
                result = load(path)
            except Exception as ex:
                if not is_input_error(ex):
                    raise
                TALLY[reader, source, "error"] += 1
                return "error", check_message(ex)
        check_result(result)
    except BaseException:
        TALLY[reader, source, "crash"] += 1
        raise
    warned = " | ".join(getattr(result, "warnings", []) or [])
    TALLY[reader, source, "warned" if warned else "ok"] += 1
    return "ok", warned


@dataclass
class Reader:
    name: str
    suffix: str
    seed: Callable[[], bytes]
    load: Callable[[Path], Any]


READERS: dict[str, Reader] = {
    "tracking csv": Reader("tracking csv", ".csv", seed_csv, load_tracking),
    "tracking long csv": Reader("tracking long csv", ".csv", seed_csv_long, load_tracking),
    "tracking jsonl": Reader("tracking jsonl", ".jsonl", seed_jsonl, load_tracking),
    "tracking json array": Reader("tracking json array", ".json", seed_json_array, load_tracking),
    "tracking bvh": Reader("tracking bvh", ".bvh", seed_tracking_bvh, load_tracking),
    "motion bvh": Reader("motion bvh", ".bvh", seed_motion_bvh, load_motion),
    "amass npz": Reader("amass npz", ".npz", lambda: npz_bytes(seed_amass_fields()), load_motion),
    "joint map": Reader("joint map", ".json", seed_joint_map, load_joint_map),
}

__all__ = ["NASTY", "READERS", "InputError", "mutate_text", "mutate_bytes", "outcome", "check_message"]
