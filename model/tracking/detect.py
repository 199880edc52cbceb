"""How was a VR recording made? Coordinate convention and device offsets, guessed from the data.

Pure numpy (runs inside Blender without torch). ``recording.load_tracking(convention="auto",
offsets="auto")`` calls the two entry points; each returns what it chose, *how* (one readable line)
and a confidence in [0.5, 1] (0.5: a coin flip, 1: the file says so), which end up in
``Tracking.info`` (``convention_confidence``, ``offsets``, ``offsets_how``, ``offsets_confidence``)
and, when low, in ``Tracking.warnings``. :func:`detection_summary` turns that info into the line the CLI and the
add-on print.

Convention (:func:`detect_convention`)
    Up axis (Y or Z), "gravity": the head is above the hands, its height is steady (and 0.5-2.3 m
    when the origin is on the floor), and an HMD axis stays vertical. Handedness for Y-up worlds
    (OpenXR right-handed vs Unity left-handed): reading a file with the wrong handedness mirrors every
    *position* front to back while the HMD's own facing stays the same, so the cues compare where
    things are with where the face points: the performer walks forwards (velocity along the facing),
    the eyes sit in front of the neck the head turns about (the "pivot"), and the hands are mostly in
    front of the head. Both readings are scored, each with the head axis that is up in it (joint poses'
    +Y or a device's +Z) and its facing: a headset pitched down reads, mirrored, like a joint pose
    pitched up, which only the positions tell apart. A Z-up file is taken as Blender's axes.

Offsets (:func:`choose_offsets`), in this order
    1. the writer's metadata header (``# mmd-tracking: offsets=quest``);
    2. joint poses or device poses: a file holding SMPL joint poses (offsets "none") has the head
       joint's +Y axis up, a headset's pose has its +Z (canonical device axes) up;
    3. a calibration T-pose held still for ~0.4 s (arms straight out sideways, hands level with the
       shoulders, the head level): the per-device offsets are then measured from it
       (``recording.calibrate_from_tpose``);
    4. device names in the file (Oculus/Touch/Quest -> quest; OpenVR/SteamVR/Vive/Knuckles, raw
       ``mDeviceToAbsoluteTracking`` matrices -> index);
    5. head-to-hand geometry: with the right offsets each wrist's forearm axis puts an elbow one
       upper arm (SMPL: 0.26 m) from the shoulder implied by the head. Index's raw controller frame
       wins only when it fits clearly better than the Quest/OpenXR grip frame (the grip is the
       default: Unity, OpenXR and Quest apps log it).
"""
from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Choice", "detect_convention", "choose_offsets", "find_tpose", "name_hint", "detection_summary",
           "REST_SPARSE", "UPPER_ARM", "FOREARM"]

# SMPL male rest skeleton (native axes: +X the body's left, +Y up, +Z forward; metres), the numbers
# the geometry cues need (tests/tracking/test_detect.py checks them against model.body.skeleton).
REST_SPARSE = np.array([[0.0012, 0.3782, 0.0368],     # head
                        [0.7202, 0.2339, -0.0484],    # left wrist
                        [-0.7209, 0.2294, -0.0496]])  # right wrist
_SHOULDER_FROM_HEAD = {"left": np.array([0.1979, -0.1414, -0.0549]),
                       "right": np.array([-0.1929, -0.1412, -0.0491])}
UPPER_ARM = 0.26
FOREARM = 0.267

_QUEST_TOKENS = {"oculus", "touch", "ltouch", "rtouch", "quest", "ovr", "ovrcamerarig", "centereyeanchor",
                 "lefthandanchor", "righthandanchor", "grip", "gripp", "meta"}
_INDEX_TOKENS = {"openvr", "steamvr", "vive", "knuckles", "valve", "lighthouse", "mdevicetoabsolutetracking",
                 "devicetoabsolutetracking", "trackedcontrollerrole", "trackingreference", "etrackedcontrollerrole"}


@dataclass
class Choice:
    """One decision: the value, how it was reached (one line) and the confidence in [0.5, 1]."""

    value: str
    how: str
    confidence: float
    frame: int | None = None  # the T-pose frame when value == "tpose"


def _clip01(x: float) -> float:
    return float(min(1.0, max(0.0, x)))


def _confidence(evidence: float, full: float) -> float:
    """Evidence of either sign -> confidence 0.5 (none) .. 1 (|evidence| >= full)."""
    return 0.5 + 0.5 * _clip01(abs(evidence) / full)


def _moving_average(x: np.ndarray, w: int) -> np.ndarray:
    if w <= 1:
        return x
    flat = x.reshape(len(x), -1)
    pad = np.pad(flat, ((w // 2, w - 1 - w // 2), (0, 0)), mode="edge")
    c = np.cumsum(np.vstack([np.zeros((1, flat.shape[1])), pad]), axis=0)
    return ((c[w:] - c[:-w]) / w).reshape(x.shape)


def _horizontal_unit(v: np.ndarray, up: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(unit horizontal directions, horizontal lengths) of (N, 3) vectors."""
    h = np.array(v, dtype=np.float64, copy=True)
    h[:, up] = 0.0
    n = np.linalg.norm(h, axis=-1)
    return h / np.maximum(n, 1e-9)[:, None], n


# --------------------------------------------------------------------------------------------------
# convention

def _gravity(hp: np.ndarray, hR: np.ndarray, lp: np.ndarray, rp: np.ndarray) -> tuple[int, str, float]:
    """(up axis index 1 or 2, how, confidence) in the file's axes."""
    scores = {}
    for a in (1, 2):
        r = max(abs(float(np.mean(hR[:, a, k]))) for k in range(3))
        b = float(np.mean(np.clip((hp[:, a] - 0.5 * (lp[:, a] + rp[:, a])) / 0.3, -1.0, 1.0)))
        med, sd = float(np.median(hp[:, a])), float(np.std(hp[:, a]))
        e = 1.0 if 0.5 <= med <= 2.3 and sd < 0.25 else 0.0
        scores[a] = r + b + e + (0.25 if a == 1 else 0.0)
    up = max(scores, key=lambda a: scores[a])
    how = f"up={'Y' if up == 1 else 'Z'} (score Y {scores[1]:.2f} / Z {scores[2]:.2f})"
    return up, how, _confidence(scores[1] - scores[2], 1.0)


def _head_style(R: np.ndarray) -> tuple[str, float]:
    """("joint" or "device", margin): which local axis of the (Blender-world) head rotation is up.

    SMPL joint poses have the head's +Y up; canonical device axes (X right, Y forward, Z up) have +Z up.
    """
    y_up, z_up = float(np.mean(R[:, 2, 1])), float(np.mean(R[:, 2, 2]))
    return ("joint", y_up - z_up) if y_up > z_up else ("device", z_up - y_up)


def _facing(R: np.ndarray, style: str) -> np.ndarray:
    return _horizontal_unit(R[:, :3, 2] if style == "joint" else R[:, :3, 1])[0]


def handedness_evidence(t: np.ndarray, hp: np.ndarray, hR: np.ndarray, lp: np.ndarray, rp: np.ndarray,
                        style: str) -> tuple[float, str]:
    """Evidence (> 0: positions agree with the HMD's facing, < 0: they are mirrored) and the cues.

    Everything in the Blender world of the candidate convention (Z up), metres, times in seconds.
    """
    fw = _facing(hR, style)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1 / 60
    cues, parts = 0.0, []
    # 1. walking forwards: velocity (smoothed over 0.25 s) along the facing
    w = max(1, int(round(0.25 / max(dt, 1e-6))))
    if len(t) > 3 * w:
        v = np.gradient(_moving_average(hp, w), axis=0) / dt
        v[:, 2] = 0.0
        speed = np.linalg.norm(v, axis=-1)
        moving = speed > 0.3
        if moving.sum() > 0.5 / dt:  # at least half a second of walking
            c = float(np.sum(np.einsum("ij,ij->i", v[moving], fw[moving])) / np.sum(speed[moving]))
            weight = _clip01(float(moving.mean()) / 0.3)
            cues += c * weight
            parts.append(f"walking {c:+.2f} x{weight:.2f}")
    # 2. the HMD turns about the neck, behind the eyes (device style) / below the head joint (joint style)
    w = max(3, int(round(0.6 / max(dt, 1e-6))))
    if len(t) >= 3 * w:
        dp = hp - _moving_average(hp, w)
        dR = hR - _moving_average(hR, w)
        keep = np.linalg.norm(dp, axis=-1) < 0.15  # a head turn moves the HMD by centimetres, not a jump
        o, fit = np.zeros(3), 0.0
        for _ in range(2):  # least squares, then again without the worst fifth of the frames
            a, b = dR[keep].reshape(-1, 3), dp[keep].reshape(-1)
            total = float(np.sum(b ** 2))
            if total <= 0 or keep.sum() < 10:
                break
            o, *_ = np.linalg.lstsq(a, b, rcond=None)
            fit = 1.0 - float(np.sum((a @ o - b) ** 2)) / total
            r = np.linalg.norm(dR @ o - dp, axis=-1)
            keep &= r <= np.percentile(r[keep], 80)
        if fit > 0:
            fwd = float(o[2] if style == "joint" else o[1])
            if np.linalg.norm(o) < 0.35 and fit > 0.05:
                c = math.copysign(_clip01(abs(fwd) / 0.04), fwd) * _clip01(fit / 0.3)
                cues += c
                parts.append(f"HMD pivot {c:+.2f} (eyes {fwd * 100:+.1f} cm forward, fit {fit:.2f})")
    # 3. the hands are mostly in front of the head (measured from the tracked head point itself, so
    #    that a mirrored reading gets exactly the opposite value)
    ahead = np.concatenate([np.einsum("ij,ij->i", p - hp, fw) for p in (lp, rp)])
    c = float(np.mean(np.clip(ahead / 0.3, -1.0, 1.0)))
    cues += 0.5 * c
    parts.append(f"hands in front {c:+.2f}")
    return cues, ", ".join(parts)


def detect_convention(t: np.ndarray, hp: np.ndarray, hquat: np.ndarray, lp: np.ndarray, rp: np.ndarray,
                      default: str, basis: Callable[[str], tuple[np.ndarray, np.ndarray]]) -> Choice:
    """Convention of a recording from its samples in file axes (metres): head positions/quaternions
    (wxyz) at times ``t`` and the hands' positions at the same times; ``basis(convention)`` gives
    (C, K) (recording.convention_basis). ``default`` is the format's guess when nothing tells."""
    from ..geom.rotations_np import quat_to_matrix

    hR_file = quat_to_matrix(hquat)
    up, how, conf_up = _gravity(hp, hR_file, lp, rp)
    parts = [how]
    if up == 2:
        c, k = basis("blender")
        R = c @ hR_file @ k
        style, _ = _head_style(R)
        ev, cues = handedness_evidence(t, hp @ c.T, R, lp @ c.T, rp @ c.T, style)
        parts.append(cues)
        if ev < -0.3:
            parts.append("positions look mirrored, but a left-handed Z-up world is not supported: assumed blender")
            return Choice("blender", ", ".join(parts), 0.5)
        return Choice("blender", ", ".join(parts), min(conf_up, 0.75 + 0.25 * _clip01(ev)))
    # Y up: OpenXR (right-handed) or Unity (left-handed). Each reading is scored on its own terms: which
    # head axis is up in it (a joint pose's +Y, a device's +Z: _head_style), how upright that axis is, and
    # whether the positions agree with the facing it implies. The wrong reading turns the vertical part of
    # the head's +Y over and keeps its +Z: joint poses then look upside down, while a device pitched down
    # (an exhausted or sad performer) looks like a joint pose pitched up, which only the positions refute.
    scores, notes = {}, {}
    for conv in ("openxr", "unity"):
        c, k = basis(conv)
        R = c @ hR_file @ k
        style, _ = _head_style(R)
        upright = float(np.mean(R[:, 2, 1] if style == "joint" else R[:, 2, 2]))
        ev, cues = handedness_evidence(t, hp @ c.T, R, lp @ c.T, rp @ c.T, style)
        u = float(np.clip((upright - 0.3) / 0.4, -1.0, 1.0))  # an up axis within ~45 deg of vertical: +1
        scores[conv] = ev + u
        notes[conv] = f"{conv} as {style} poses: upright {upright:+.2f}, {cues}"
    margin = scores["openxr"] - scores["unity"]
    if abs(margin) < 0.2:
        conv = default if default in ("openxr", "unity") else "openxr"
        parts.append(f"handedness unclear ({notes['openxr']}; {notes['unity']}), format default {conv}")
        return Choice(conv, ", ".join(parts), 0.5)
    conv = "openxr" if margin > 0 else "unity"
    other = "unity" if conv == "openxr" else "openxr"
    parts.append(f"{'right' if conv == 'openxr' else 'left'}-handed ({notes[conv]}: score {scores[conv]:+.2f} "
                 f"against {scores[other]:+.2f} as {other})")
    return Choice(conv, ", ".join(parts), min(conf_up, _confidence(margin, 1.2)))


# --------------------------------------------------------------------------------------------------
# offsets

def name_hint(path: str | Path | None, fmt: str = "") -> tuple[str | None, str]:
    """(preset or None, why) from the device / column names at the top of the file."""
    if fmt == "jsonl_openvr":
        return "index", "raw OpenVR mDeviceToAbsoluteTracking matrices"
    if not path:
        return None, ""
    try:
        with open(path, "rb") as f:
            head = f.read(8192).decode("utf-8", "ignore")
    except OSError:
        return None, ""
    s = re.sub(r"([a-z0-9])([A-Z])", r"\1 \2", head)
    tokens = set(re.split(r"[^A-Za-z0-9]+", s.lower())) | set(re.split(r"[^A-Za-z0-9]+", head.lower()))
    q, i = sorted(tokens & _QUEST_TOKENS), sorted(tokens & _INDEX_TOKENS)
    if i and not q:
        return "index", f"device names in the file ({', '.join(i)})"
    if q and not i:
        return "quest", f"device names in the file ({', '.join(q)})"
    return None, ""


def find_tpose(head: np.ndarray, left: np.ndarray, right: np.ndarray, fps: float,
               hold_s: float = 0.4) -> tuple[int | None, str]:
    """The middle frame of the first calibration T-pose held ``hold_s`` seconds, or None.

    Device poses in the Blender world (canonical device axes, metres): arms straight out sideways
    (wrists 1.2-1.9 m apart, level with each other within 12 cm, 0.05-0.45 m below the HMD), the line
    between the hands square to the HMD's facing (within 25 deg), the HMD level (forward within 20 deg
    of horizontal) and everything still (< 0.15 m/s).
    """
    hp, lp, rp = head[:, :3, 3], left[:, :3, 3], right[:, :3, 3]
    n = len(hp)
    if n < 3:
        return None, ""
    fwd = head[:, :3, 1]
    level = np.abs(fwd[:, 2]) < math.sin(math.radians(20))
    fw, _ = _horizontal_unit(fwd)
    span_v = lp - rp
    dz = np.abs(span_v[:, 2])
    lat, span = _horizontal_unit(span_v)
    below = hp[:, 2] - 0.5 * (lp[:, 2] + rp[:, 2])
    square = np.abs(np.einsum("ij,ij->i", lat, fw)) < math.sin(math.radians(25))
    left_side = np.einsum("ij,ij->i", np.cross(fw, lat), np.array([[0.0, 0.0, 1.0]])) > 0  # left of facing
    dt = 1.0 / fps
    still = np.ones(n, dtype=bool)
    for p in (hp, lp, rp):
        v = np.linalg.norm(np.gradient(p, axis=0), axis=-1) / dt
        still &= v < 0.15
    ok = level & (span > 1.2) & (span < 1.9) & (dz < 0.12) & (below > 0.05) & (below < 0.45) & square \
        & left_side & still
    need = max(2, int(round(hold_s * fps)))
    run = 0
    for i, good in enumerate(ok):
        run = run + 1 if good else 0
        if run >= need:
            start = i - run + 1
            while i + 1 < n and ok[i + 1]:
                i += 1
            mid = (start + i) // 2
            return mid, (f"calibration T-pose at frame {mid} ({(i - start + 1) / fps:.2f} s held, "
                         f"hands {span[mid]:.2f} m apart)")
    return None, ""


def _arm_fit(head_joint: np.ndarray, wrist: dict[str, np.ndarray], scale: float = 1.0) -> float:
    """Fraction of frames (0..1, soft) where the elbow implied by each wrist's forearm axis sits one
    upper arm from the shoulder implied by the head joint (SMPL proportions times ``scale``)."""
    R = head_joint[:, :3, :3]
    fw = _facing(R, "joint")
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), fw.shape)
    yaw = np.stack([np.cross(up, fw), up, fw], axis=2)  # native axes -> world, heading only
    scores = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        w = wrist[side]
        distal = sign * w[:, :3, 0]
        elbow = w[:, :3, 3] - FOREARM * scale * distal
        shoulder = head_joint[:, :3, 3] + yaw @ (_SHOULDER_FROM_HEAD[side] * scale)
        r = np.abs(np.linalg.norm(elbow - shoulder, axis=-1) - UPPER_ARM * scale)
        scores.append(float(np.mean(np.exp(-(r / 0.08) ** 2))))
    return float(np.mean(scores))


def choose_offsets(head: np.ndarray, left: np.ndarray, right: np.ndarray, fps: float,
                   presets: Mapping[str, Sequence[np.ndarray]], *, header: str | None = None,
                   hint: tuple[str | None, str] = (None, ""), tpose: bool = True) -> Choice:
    """Which offsets turn these device poses (Blender world, (N, 4, 4) each, uniformly sampled at
    ``fps``) into SMPL joint poses. ``presets`` maps a name to its (head, left, right) 4x4 offsets
    and must hold "none", "quest" and "index"; ``header`` is the writer's metadata value if any,
    ``hint`` what :func:`name_hint` found. Returns a Choice whose value is a preset name or "tpose"
    (then ``frame`` is the T-pose frame)."""
    if header:
        return Choice(header, "file header", 1.0)
    style, margin = _head_style(head)
    if style == "joint":
        return Choice("none", f"the file holds joint poses (head +Y up {margin:+.2f} over +Z)",
                      _confidence(margin, 0.5))
    found = f"device poses (HMD +Z up {margin:+.2f} over +Y)"
    if tpose:
        frame, how = find_tpose(head, left, right, fps)
        if frame is not None:
            return Choice("tpose", f"{found}; {how}", 0.9, frame)
    name, why = hint
    if name in presets:
        return Choice(name, f"{found}; {why}", 0.9)
    fits = {}
    for p in ("quest", "index"):
        oh, ol, orr = presets[p]
        fits[p] = _arm_fit(head @ oh, {"left": left @ ol, "right": right @ orr})
    geometry = f"arm fit quest {fits['quest']:.2f} / index {fits['index']:.2f}"
    if fits["index"] > fits["quest"] + 0.15:
        return Choice("index", f"{found}; {geometry}: the raw controller frame fits",
                      _confidence(fits["index"] - fits["quest"], 0.5))
    lead = fits["quest"] - fits["index"]
    return Choice("quest", f"{found}; {geometry}: grip frame (the default for Unity / OpenXR / Quest logs)",
                  0.6 + 0.2 * _clip01(lead / 0.3))


def _level(c: float) -> str:
    return "high" if c >= 0.85 else ("medium" if c >= 0.7 else "low")


def detection_summary(info: Mapping[str, Any], name: str = "") -> str:
    """One line: the convention and offsets a Tracking was read with, how sure, and why."""
    def part(key: str, default_how: str, with_how: bool) -> str | None:
        value = info.get(key)
        if not value:
            return None
        how, c = info.get(f"{key}_how", default_how), info.get(f"{key}_confidence")
        if isinstance(c, (int, float)) and how not in ("given", "file header"):
            how = f"{_level(c)} confidence {c:.2f}" + (f": {how}" if with_how else "")
        return f"{key} {value} ({how})"

    bits = [p for p in (part("convention", "", False), part("offsets", "given", True)) if p]
    if info.get("units"):
        bits.append(f"units {info['units']}")
    text = "; ".join(bits)
    return f"{name}: {text}" if name else text
