"""Full-body BVH of any skeleton -> `Motion` on the SMPL 22-joint body (metres, AMASS Z-up world).

Method (motion transfer by global bone directions, twist from the source joint orientations):

1. The BVH is posed by its own forward kinematics, scaled to metres and turned from Y-up to the
   AMASS Z-up world (rotation of +90 degrees about X: +Y -> +Z, +Z -> -Y; right-handed).
2. Each mapped SMPL joint j follows its source joint s(j) through a constant offset rotation:
   G_smpl_j(t) = G_src_s(j)(t) @ C_j, then local = parent^T @ global. Copying local rotations
   would be wrong (rest poses differ: the Bandai Namco rest pose has every bone along its
   parent's X axis, and its Hips/Spine/Chest frames differ by 90 degree twists). C_j comes from
   one of two rules, both chosen so that the SMPL bone j -> next mapped joint lies on the source
   bone; what differs is how the twist about the bone is fixed:
   - cue rule (pelvis, thighs, spine1/2/3, collars, upper arms): per frame an anatomical frame is
     built from source joint *positions* (primary axis = the bone, secondary axis = a cue that is
     rigid with that bone), the same frame on the SMPL rest skeleton, and C_j is the weighted
     rotation mean of G_src^T @ (frame_src @ frame_smpl^T) over the take:
       thighs       knee hinge axis  cross(thigh, shin)          ~ SMPL +X (knee flexion)
       upper arms   elbow hinge axis cross(upper arm, forearm)   ~ SMPL -Y left / +Y right
       spine1/2     hip axis + chest axis (left - right)         ~ SMPL +X
       spine3       chest axis (collars, else shoulders)
       collars      chest up (spine3 -> neck)
     Frames where a hinge is nearly straight get little weight (sin^2 of the bend); a weak
     fallback cue (hip axis for legs, torso forward for arms) only matters if a take never bends;
   - rig rule (knees, ankles, feet, neck, head, elbows, wrists): the source joint at zero local
     rotation relative to its mapped ancestor a is the SMPL joint at its neutral, up to the
     smallest swing that puts the SMPL bone on the source bone: C_j = swing(C_a v -> u) @ C_a
     (v = SMPL bone, u = the source bone in the rest pose). Leaves use a neutral axis for v
     (head: up; hands: along the arm; feet: along the foot) and the continuation of the source
     bone into the joint for u (a straight source hand is a straight SMPL hand; a source head that
     continues its neck is an SMPL head whose up axis continues the SMPL neck).
   The cue rule measures the take, so it is used only where its cue is rigid with the bone: on the
   six sample takes every C_j agrees across takes to within 1.2 degrees (per-take hinge or "head
   level on average" cues for forearms/head varied by up to 36 degrees: forearm pronation lives in
   the Bandai LowerArm joint). A per-frame minimal swing then removes what is left of the bone
   direction error (multi-bone source segments, stretching translation channels); on Bandai it is
   below 0.01 degrees even without it.
3. Rules for SMPL joints without a bone of their own in the source:
   - pelvis: primary = hip axis (left hip - right hip), secondary = the source's pelvis -> first
     spine joint segment, which maps to SMPL's *vertical* (native +Y), not to SMPL's own
     pelvis -> spine1 segment: SMPL's spine1 sits ~18 degrees behind the pelvis (lumbar curve), a
     body-shape offset we keep instead of tilting the pelvis forward (reported as "lumbar");
   - an SMPL joint without a source joint (Bandai: spine2; any map without collars/neck/feet)
     gets the identity local rotation (moves rigidly with its parent), and its mapped parent is
     calibrated against the chord to the next mapped joint (Bandai: spine1 = Spine is calibrated
     on spine1 -> spine3 = Spine -> Chest; spine3 = Chest carries the neck and collars; SMPL
     collars = Bandai Shoulder_L/R, SMPL shoulders = UpperArm_L/R).
4. Root translation: the SMPL hip-joint midpoint follows the source's, scaled about the world
   origin (the floor stays at z = 0) by the leg-length ratio k = SMPL male leg / source leg
   (thigh + shin), so strides and hip height fit the SMPL legs (no foot sliding, feet stay on the
   floor). `scale_root=False` keeps the source's metric translation instead.

Calibration "rest" (chosen automatically when the source rest pose already has SMPL's bone
directions, e.g. a BVH exported from SMPL with its rest offsets) swings each SMPL rest bone onto the
source rest bone instead, so such files come back unchanged.

Built-in joint maps (model/joint_maps/*.json: smpl, bandai, cmu, mixamo) are detected from the
joint names; a user map is a JSON object {smpl_joint_name: source_joint_name}.

Debug CLI: ``python -m model.retarget FILE... [--map MAP] [--units cm]`` prints per-bone errors and
head/wrist trajectory agreement.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from ..body import skeleton
from .bvh import BVH, forward_kinematics, read_bvh, rest_positions
from ..body.motion import Motion
from ..errors import JointMapError, MotionFormatError
from ..geom.frames import Y_UP_TO_Z_UP  # BVH's Y-up axes -> the AMASS Z-up world
from ..geom.rotations_np import project_to_rotation, rotation_between

SMPL = skeleton.JOINT_NAMES
J = {n: i for i, n in enumerate(SMPL)}
MAPS_DIR = Path(__file__).resolve().parent / "joint_maps"
BUILTIN_MAPS = ("smpl", "bandai", "mixamo", "cmu")  # detection preference on ties

REQUIRED = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
            "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist")
# the SMPL child whose direction defines each joint's bone
MAIN_CHILD = {3: 6, 6: 9, 9: 12, 12: 15, 1: 4, 2: 5, 4: 7, 5: 8, 7: 10, 8: 11,
              13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21}
SPINE_CHAIN = (0, 3, 6, 9, 12, 15)
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}
FALLBACK_WEIGHT = 1e-3
# joints calibrated from anatomical cues in the take (their cue is rigid with the bone); all other
# mapped joints use the rig rule from their nearest mapped ancestor (a per-skeleton constant)
CUE_JOINTS = (1, 2, 3, 6, 9, 13, 14, 16, 17)
# neutral axis of the SMPL leaves (native rest frame): head up, hands along the arm, feet forward
LEAF_AXIS = {
    15: np.array([0.0, 1.0, 0.0]),
    20: np.array([1.0, 0.0, 0.0]),
    21: np.array([-1.0, 0.0, 0.0]),
    10: lambda rest: rest[10] - rest[7],
    11: lambda rest: rest[11] - rest[8],
}

BONE_SETS = {
    "thighs": ((1, 4), (2, 5)),
    "shins": ((4, 7), (5, 8)),
    "feet": ((7, 10), (8, 11)),
    "upper_arms": ((16, 18), (17, 19)),
    "forearms": ((18, 20), (19, 21)),
    "collars": ((13, 16), (14, 17)),
    "neck": ((12, 15),),
}
ACCEPTANCE_SETS = ("thighs", "shins", "upper_arms", "forearms", "spine", "neck")


# ----------------------------------------------------------------------------------------------
# joint maps

def _norm(name: str) -> str:
    """Name key for matching: namespace ('mixamorig1:') dropped, case folded."""
    return name.rsplit(":", 1)[-1].strip().lower()


def available_joint_maps() -> list[str]:
    """Names of the built-in joint maps."""
    return sorted(p.stem for p in MAPS_DIR.glob("*.json"))


MAX_MAP_BYTES = 1 << 20  # a joint map is a few hundred bytes; anything this big is not one


def _check_map(data, where: str) -> dict[str, str]:
    if not isinstance(data, dict):
        raise JointMapError(f"{where}: a joint map must be a JSON object {{smpl_joint_name: source_joint_name}}, "
                            f"got {type(data).__name__}")
    bad = [k for k, v in data.items() if not (isinstance(k, str) and isinstance(v, str) and v.strip())]
    if bad:
        k = bad[0]
        raise JointMapError(f"{where}: a joint map must be a JSON object {{smpl_joint_name: source_joint_name}}; "
                            f"entry {str(k)[:40]!r} maps to {str(data[k])[:40]!r}, not a joint name")
    return data


def _read_map_json(path: Path) -> dict[str, str]:
    try:
        if path.stat().st_size > MAX_MAP_BYTES:
            raise JointMapError(f"{path}: {path.stat().st_size:,} bytes is too large for a joint map")
        data = json.loads(path.read_bytes().decode("utf-8-sig"))
    except JointMapError:
        raise
    except UnicodeDecodeError as e:
        raise JointMapError(f"{path}: cannot read joint map: not UTF-8 text (byte {e.start})") from None
    except RecursionError:
        raise JointMapError(f"{path}: cannot read joint map: JSON nested too deeply") from None
    except json.JSONDecodeError as e:
        raise JointMapError(f"{path}: line {e.lineno}: cannot read joint map: invalid JSON ({e.msg})") from None
    except (OSError, ValueError) as e:
        raise JointMapError(f"{path}: cannot read joint map ({e})") from None
    return _check_map(data, str(path))


def load_joint_map(spec: str | Path | dict) -> tuple[str, dict[str, str]]:
    """A built-in map name, a JSON file path or a dict -> (label, {smpl_name: source_name})."""
    if isinstance(spec, dict):
        label, data = "user", dict(_check_map(spec, "joint map"))
    elif not isinstance(spec, (str, Path)):
        raise JointMapError(f"joint map must be a name, a JSON file or a dict, got {type(spec).__name__}")
    else:
        p = Path(spec)
        try:
            exists, builtin = p.exists(), (MAPS_DIR / f"{spec}.json").is_file()
        except (OSError, ValueError):  # a name the OS cannot even look up (NUL byte, too long)
            exists = builtin = False
        if p.suffix.lower() == ".json" or exists:
            label, data = str(p), _read_map_json(p)
        elif builtin:
            label, data = str(spec), _read_map_json(MAPS_DIR / f"{spec}.json")
        else:
            raise JointMapError(f"joint map {spec!r}: not a file and not a built-in map "
                                f"({', '.join(available_joint_maps())})")
    bad = sorted(k for k in data if k not in J)
    if bad:
        raise JointMapError(f"{label}: unknown SMPL joint name(s) {', '.join(bad[:10])} "
                            f"(valid: {', '.join(SMPL)})")
    return label, data


def _match(names: list[str], wanted: str) -> int | None:
    if wanted in names:
        return names.index(wanted)
    key = _norm(wanted)
    hits = [i for i, n in enumerate(names) if _norm(n) == key]
    return hits[0] if len(hits) == 1 else None


def resolve_joint_map(spec: str | Path | dict | None, names: list[str], source: str = "") -> tuple[str, dict[int, int]]:
    """Joint map (None = detect from the names) -> (label, {smpl_index: source_joint_index}).

    Raises JointMapError listing the required SMPL joints left unmapped.
    """
    where = source or "bvh"
    if spec is None:
        best = None
        for name in BUILTIN_MAPS:
            _, data = load_joint_map(name)
            idx = {J[k]: _match(names, v) for k, v in data.items()}
            idx = {k: v for k, v in idx.items() if v is not None}
            if all(J[r] in idx for r in REQUIRED) and (best is None or len(idx) > len(best[1])):
                best = (name, idx)
        if best is None:
            raise JointMapError(f"{where}: no built-in joint map ({', '.join(BUILTIN_MAPS)}) fits joints "
                                f"{', '.join(names[:12])}{'...' if len(names) > 12 else ''}; pass a JSON map "
                                "{smpl_joint_name: source_joint_name}")
        return best
    label, data = load_joint_map(spec)
    idx, missing_src = {}, []
    for k, v in data.items():
        i = _match(names, v)
        if i is None:
            missing_src.append(f"{k}->{v}")
        else:
            idx[J[k]] = i
    unmapped = [r for r in REQUIRED if J[r] not in idx]
    if unmapped or missing_src:
        parts = []
        if unmapped:
            parts.append(f"required SMPL joints unmapped: {', '.join(unmapped)}")
        if missing_src:
            parts.append(f"source joints not in the file: {', '.join(missing_src)}")
        raise JointMapError(f"{where}: joint map {label}: " + "; ".join(parts))
    if len(set(idx.values())) != len(idx):
        raise JointMapError(f"{where}: joint map {label}: two SMPL joints map to the same source joint")
    return label, idx


# ----------------------------------------------------------------------------------------------
# small numpy rotation helpers (float64)

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _frame(p: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Orthonormal frame (..., 3, 3) with columns (p, s orthogonalised, p x s)."""
    x = _unit(p)
    z = _unit(np.cross(x, s))
    y = np.cross(z, x)
    return np.stack([x, y, z], -1)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between direction arrays (..., 3) in degrees."""
    c = np.sum(_unit(a) * _unit(b), -1)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _rot_angle_deg(r: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)))


# ----------------------------------------------------------------------------------------------
# retargeting

def detect_units(bvh: BVH, idx: dict[int, int]) -> tuple[str, float]:
    """(label, metres per unit) from the source leg length (thigh + shin) in its rest pose."""
    leg = _source_leg_length(rest_positions(bvh), idx)
    if 0.3 <= leg <= 2.0:
        return "m", 1.0
    if 30 <= leg <= 200:
        return "cm", 0.01
    if 300 <= leg <= 2000:
        return "mm", 0.001
    if leg <= 0:
        raise MotionFormatError(f"{bvh.source}: the mapped leg joints coincide; cannot infer units")
    # odd units (e.g. some CMU conversions): scale the skeleton to the SMPL leg length
    return "normalised", _smpl_leg_length() / leg


def _source_leg_length(pos: np.ndarray, idx: dict[int, int]) -> float:
    total = 0.0
    for hip, knee, ankle in ((1, 4, 7), (2, 5, 8)):
        a, b, c = pos[..., idx[hip], :], pos[..., idx[knee], :], pos[..., idx[ankle], :]
        total += float(np.mean(np.linalg.norm(b - a, axis=-1) + np.linalg.norm(c - b, axis=-1)))
    return total / 2


def _smpl_leg_length(rest: np.ndarray | None = None) -> float:
    if rest is None:
        rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()
    return sum(float(np.linalg.norm(rest[k] - rest[h]) + np.linalg.norm(rest[a] - rest[k]))
               for h, k, a in ((1, 4, 7), (2, 5, 8))) / 2


def _metres_per_unit(units: str | float, bvh: BVH, idx: dict[int, int]) -> tuple[str, float]:
    if isinstance(units, (int, float)):
        if not units > 0:
            raise ValueError(f"units must be a positive number of metres per unit, got {units}")
        return f"{units} m/unit", float(units)
    if units == "auto":
        return detect_units(bvh, idx)
    if units not in UNITS:
        raise ValueError(f"units must be 'auto', one of {', '.join(UNITS)} or metres per unit, got {units!r}")
    return units, UNITS[units]


def _chord(j: int, idx: dict[int, int], pos: np.ndarray, rest: np.ndarray, min_len: float):
    """(k, native vector, world vectors (N, 3)) from j to the next mapped joint along its chain, or None."""
    k = MAIN_CHILD.get(j)
    while k is not None:
        if k in idx:
            w = pos[:, idx[k]] - pos[:, idx[j]]
            if np.median(np.linalg.norm(w, axis=-1)) > min_len:
                return k, rest[k] - rest[j], w
        k = MAIN_CHILD.get(k)
    return None


def _rest_calibration(idx: dict[int, int], rest: np.ndarray, rest_src: np.ndarray, pos: np.ndarray,
                      min_len: float, calib: dict, rule: dict, primary: dict) -> None:
    """Calibrate against the source rest pose (for sources whose rest pose is SMPL's): each SMPL
    rest bone is swung onto the source rest bone (the pelvis is fitted to hip axis + spine), so a
    BVH written from SMPL with SMPL's rest offsets comes back unchanged."""
    up_k = next(k for k in SPINE_CHAIN[1:] if k in idx)
    f_src = _frame(rest_src[idx[1]] - rest_src[idx[2]], rest_src[idx[up_k]] - rest_src[idx[0]])
    f_nat = _frame(rest[1] - rest[2], rest[up_k] - rest[0])
    calib[0] = f_src @ f_nat.T
    rule[0] = "rest"
    primary[0] = (rest[1] - rest[2], pos[:, idx[1]] - pos[:, idx[2]])
    for j in range(1, skeleton.NUM_JOINTS):
        if j not in idx:
            continue
        a = skeleton.PARENTS[j]
        while a not in calib:
            a = skeleton.PARENTS[a]
        ch = _chord(j, idx, pos, rest, min_len) if j in MAIN_CHILD else None
        if ch is None:
            calib[j] = calib[a]
            rule[j] = f"rest<{SMPL[a]}"
            continue
        k, p_nat, p = ch
        primary[j] = (p_nat, p)
        calib[j] = rotation_between(p_nat, rest_src[idx[k]] - rest_src[idx[j]])
        rule[j] = "rest"


def _incoming_bone(bvh: BVH, rest_src: np.ndarray, s: int, min_len: float) -> np.ndarray | None:
    """Direction of the source bone that ends at joint s (walking up past zero-length bones)."""
    p = bvh.parents[s]
    while p >= 0:
        d = rest_src[s] - rest_src[p]
        if np.linalg.norm(d) > min_len:
            return d
        p = bvh.parents[p]
    return None


def _weighted_mean_rotation(samples: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, float]:
    """Chordal L2 mean of rotations (N, 3, 3) with weights (N,); returns (mean, weighted spread deg)."""
    acc = np.zeros((3, 3))
    total = 0.0
    for rots, w in samples:
        acc += np.einsum("n,nab->ab", w, rots)
        total += float(w.sum())
    if total <= 0:
        raise MotionFormatError("calibration has no usable frames")
    mean, _ = project_to_rotation(acc / total)
    spread = sum(float(np.sum(w * _rot_angle_deg(np.swapaxes(r, -1, -2) @ mean))) for r, w in samples) / total
    return mean, spread


def _cue_samples(g_src: np.ndarray, p: np.ndarray, s: np.ndarray, p_nat: np.ndarray, s_nat: np.ndarray,
                 scale: float = 1.0, unit_secondary: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame estimates of C = G_src^T @ frame(p, s) @ frame(p_nat, s_nat)^T and their weights."""
    if unit_secondary:
        s = _unit(s)
    pu = _unit(p)
    s_perp = s - np.sum(s * pu, -1, keepdims=True) * pu
    w = scale * np.sum(s_perp * s_perp, -1)
    f_src = _frame(p, s)
    f_nat = _frame(p_nat, s_nat)
    c = np.swapaxes(g_src, -1, -2) @ f_src @ f_nat.T
    return c, w


REST_MATCH_DEG = 5.0


def _rest_mismatch_deg(idx: dict[int, int], rest: np.ndarray, rest_src: np.ndarray) -> float:
    """Largest angle between SMPL rest bones and the source's rest-pose bones (source axes read as
    SMPL native: Y-up, facing +Z); 0 for a BVH written from SMPL with its own rest offsets."""
    worst = float(_angle_deg(rest[1] - rest[2], rest_src[idx[1]] - rest_src[idx[2]]))
    for j, k in MAIN_CHILD.items():
        while k is not None and k not in idx:
            k = MAIN_CHILD.get(k)
        if j in idx and k is not None:
            worst = max(worst, float(_angle_deg(rest[k] - rest[j], rest_src[idx[k]] - rest_src[idx[j]])))
    return worst


def _retarget_arrays(bvh: BVH, joint_map, units, scale_root: bool, swing_fix: bool = True,
                     calibration: str = "auto") -> dict:
    """The whole computation; returns numpy arrays and diagnostics (used by retarget and the report)."""
    where = bvh.source or "bvh"
    if bvh.num_frames == 0:
        raise MotionFormatError(f"{where}: the file has no frames")
    label, idx = resolve_joint_map(joint_map, bvh.names, where)
    unit_label, mpu = _metres_per_unit(units, bvh, idx)
    rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()

    pos_src, rot_src = forward_kinematics(bvh)
    pos = np.einsum("ab,njb->nja", Y_UP_TO_Z_UP, pos_src) * mpu    # world metres, Z-up
    rot = np.einsum("ab,njbc->njac", Y_UP_TO_Z_UP, rot_src)         # world orientations
    n = bvh.num_frames
    leg_src = _source_leg_length(pos, idx)
    leg_smpl = _smpl_leg_length(rest)
    min_len = 0.02 * leg_src

    def P(j: int) -> np.ndarray:  # world positions of the source joint mapped to SMPL joint j
        return pos[:, idx[j]]

    def G(j: int) -> np.ndarray:
        return rot[:, idx[j]]

    hip_axis = P(1) - P(2)
    hip_axis_nat = rest[1] - rest[2]
    sh_axis = P(16) - P(17)
    sh_axis_nat = rest[16] - rest[17]
    top = 12 if 12 in idx else 15
    up = P(top) - P(0)
    up_nat = rest[top] - rest[0]
    fwd = np.cross(sh_axis, up)
    fwd_nat = np.cross(sh_axis_nat, up_nat)

    calib: dict[int, np.ndarray] = {}
    spread: dict[int, float] = {}
    rule: dict[int, str] = {}
    primary: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # j -> (native dir, world dirs (N,3))
    rest_src = rest_positions(bvh)                           # source rest pose: every frame = identity
    if calibration not in ("auto", "rest", "motion"):
        raise ValueError(f"calibration must be 'auto', 'rest' or 'motion', got {calibration!r}")
    if calibration == "auto":
        calibration = "rest" if _rest_mismatch_deg(idx, rest, rest_src) < REST_MATCH_DEG else "motion"
    lateral = (P(13) - P(14), rest[13] - rest[14]) if 13 in idx and 14 in idx else (sh_axis, sh_axis_nat)
    if 9 in idx and 12 in idx:
        chest_up = (P(12) - P(9), rest[12] - rest[9])
    else:
        chest_up = (up, up_nat)

    if calibration == "rest":
        _rest_calibration(idx, rest, rest_src, pos, min_len, calib, rule, primary)
        spread = {j: 0.0 for j in calib}
    # pelvis: hip axis, and the source's first spine segment taken as SMPL vertical
    first_spine = next((k for k in SPINE_CHAIN[1:] if k in idx
                        and np.median(np.linalg.norm(P(k) - P(0), axis=-1)) > min_len), None)
    if first_spine is None:
        raise MotionFormatError(f"{where}: no spine/neck/head joint above the pelvis")
    if calibration == "motion":
        samples = [_cue_samples(G(0), hip_axis, P(first_spine) - P(0), hip_axis_nat, np.array([0.0, 1.0, 0.0]))]
        calib[0], spread[0] = _weighted_mean_rotation(samples)
        rule[0] = "cue"
        primary[0] = (hip_axis_nat, hip_axis)

    for j in range(1, skeleton.NUM_JOINTS):
        if j not in idx or calibration == "rest":
            continue
        ch = _chord(j, idx, pos, rest, min_len) if j in MAIN_CHILD else None
        if ch is not None:
            k, p_nat, p = ch
            primary[j] = (p_nat, p)
        if ch is not None and j in CUE_JOINTS:
            g = G(j)
            if j in (1, 2):            # thighs: knee hinge axis
                hip, knee, ankle = (1, 4, 7) if j == 1 else (2, 5, 8)
                hinge = np.cross(_unit(P(knee) - P(hip)), _unit(P(ankle) - P(knee)))
                samples = [_cue_samples(g, p, hinge, p_nat, np.array([1.0, 0, 0]), unit_secondary=False),
                           _cue_samples(g, p, hip_axis, p_nat, hip_axis_nat, FALLBACK_WEIGHT)]
            elif j in (16, 17):        # upper arms: elbow hinge axis
                sh, el, wr = (16, 18, 20) if j == 16 else (17, 19, 21)
                hinge = np.cross(_unit(P(el) - P(sh)), _unit(P(wr) - P(el)))
                hinge_nat = np.array([0, -1.0, 0]) if j == 16 else np.array([0, 1.0, 0])
                samples = [_cue_samples(g, p, hinge, p_nat, hinge_nat, unit_secondary=False),
                           _cue_samples(g, p, fwd, p_nat, fwd_nat, FALLBACK_WEIGHT)]
            elif j in (3, 6):          # lower spine: hip axis + chest axis
                s = _unit(hip_axis) + _unit(lateral[0])
                s_nat = _unit(hip_axis_nat) + _unit(lateral[1])
                samples = [_cue_samples(g, p, s, p_nat, s_nat)]
            elif j == 9:               # chest: collar (or shoulder) axis
                samples = [_cue_samples(g, p, lateral[0], p_nat, lateral[1])]
            else:                      # collars: chest up
                samples = [_cue_samples(g, p, chest_up[0], p_nat, chest_up[1])]
            calib[j], spread[j] = _weighted_mean_rotation(samples)
            rule[j] = "cue"
            continue
        # rig rule: the source joint at zero local rotation is the SMPL joint at its neutral, up to
        # the smallest swing that puts the SMPL bone (or the leaf's neutral axis) on the source bone
        a = skeleton.PARENTS[j]
        while a not in calib:
            a = skeleton.PARENTS[a]
        if ch is not None:
            v_nat = p_nat
            u_src = rest_src[idx[k]] - rest_src[idx[j]]
        else:
            v_nat = LEAF_AXIS.get(j, rest[j] - rest[skeleton.PARENTS[j]])
            if callable(v_nat):
                v_nat = v_nat(rest)
            u_src = _incoming_bone(bvh, rest_src, idx[j], min_len / mpu)
        if u_src is None:
            calib[j] = calib[a]
        else:
            calib[j] = rotation_between(calib[a] @ v_nat, u_src) @ calib[a]
        spread[j] = 0.0
        rule[j] = f"rig<{SMPL[a]}"

    # per-frame global rotations
    glob = np.empty((n, skeleton.NUM_JOINTS, 3, 3))
    for j in range(skeleton.NUM_JOINTS):
        if j in idx:
            gj = G(j) @ calib[j]
            if swing_fix and j in primary:
                p_nat, p = primary[j]
                cur = gj @ p_nat
                gj = rotation_between(cur, p) @ gj
            glob[:, j] = gj
        else:
            glob[:, j] = glob[:, skeleton.PARENTS[j]]
    local = skeleton.global_to_local(torch.from_numpy(glob)).numpy()

    # root translation: SMPL hip midpoint follows the source's (scaled by the leg ratio)
    k_root = leg_smpl / leg_src if scale_root else 1.0
    mid_src = 0.5 * (P(1) + P(2))
    mid_rest = 0.5 * (rest[1] + rest[2]) - rest[0]
    trans = k_root * mid_src - rest[0] - np.einsum("nab,b->na", glob[:, 0], mid_rest)
    return {
        "calibration": calibration, "rule": rule, "label": label, "idx": idx, "units": unit_label, "metres_per_unit": mpu, "root_scale": k_root,
        "pos_src": pos, "local": local, "trans": trans, "calib": calib, "spread": spread,
        "leg_src": leg_src, "leg_smpl": leg_smpl,
    }


def retarget(bvh: BVH, joint_map: str | Path | dict | None = None, units: str | float = "auto",
             scale_root: bool = True, calibration: str = "auto") -> Motion:
    """Retarget a parsed full-body BVH onto SMPL-22 (male rest skeleton); see the module docstring.

    calibration: "motion" (cue and rig rules), "rest" (against the source rest pose) or "auto"
    ("rest" when the source rest pose already has SMPL's bone directions within 5 degrees, as a
    BVH exported from SMPL has, else "motion").
    """
    r = _retarget_arrays(bvh, joint_map, units, scale_root, calibration=calibration)
    return Motion(
        local_rot=torch.from_numpy(r["local"]).float(),
        trans=torch.from_numpy(r["trans"]).float(),
        fps=bvh.fps, gender="male", betas=None, source=bvh.source,
        meta={"format": "bvh", "joint_map": r["label"], "units": r["units"], "calibration": r["calibration"],
              "metres_per_unit": r["metres_per_unit"], "root_scale": r["root_scale"],
              "calibration_spread_deg": {SMPL[j]: round(v, 2) for j, v in r["spread"].items()}},
    )


def retarget_file(path: str | Path, joint_map: str | Path | dict | None = None,
                  units: str | float = "auto", scale_root: bool = True, calibration: str = "auto") -> Motion:
    """Read and retarget a BVH file."""
    return retarget(read_bvh(path), joint_map=joint_map, units=units, scale_root=scale_root,
                    calibration=calibration)


# ----------------------------------------------------------------------------------------------
# report

def _trajectory_agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """SMPL trajectory a vs source b (N, 3) after removing the mean and fitting the best scale."""
    a0, b0 = a - a.mean(0), b - b.mean(0)
    denom = float(np.sum(b0 * b0))
    s = float(np.sum(a0 * b0) / denom) if denom > 0 else 1.0
    res = a0 - s * b0
    rms = float(np.sqrt(np.mean(np.sum(res * res, -1))))
    spread = float(np.sqrt(np.mean(np.sum(a0 * a0, -1))))
    return {"scale": s, "residual_cm": 100 * rms, "spread_cm": 100 * spread,
            "relative": rms / spread if spread > 0 else 0.0}


def _stats(x: np.ndarray) -> dict:
    return {"mean_deg": float(np.mean(x)), "max_deg": float(np.max(x))}


def retarget_report(path: str | Path | BVH, joint_map: str | Path | dict | None = None,
                    units: str | float = "auto", scale_root: bool = True, calibration: str = "auto") -> dict:
    """Retarget quality figures for one BVH.

    bones: per bone set, mean/max angle (degrees, over frames and bones) between the SMPL global bone
      direction and the source's; "spine" = the SMPL segments between mapped spine joints above the
      pelvis (spine1..neck), "lumbar" = pelvis -> first spine joint (SMPL keeps its own lumbar offset).
    trajectories: head / wrists vs source head / hands, world and relative to the hip midpoint, after
      removing the mean and a best scale (residual in cm, relative = residual / spread).
    upright, floor, hinge: sanity checks (head above pelvis, foot heights, share of knee rotation
      about SMPL x and of elbow rotation about SMPL y).
    """
    bvh = path if isinstance(path, BVH) else read_bvh(path)
    r = _retarget_arrays(bvh, joint_map, units, scale_root, calibration=calibration)
    idx, src = r["idx"], r["pos_src"]
    local = torch.from_numpy(r["local"])
    pos, glob = skeleton.forward_kinematics(local, torch.from_numpy(r["trans"]),
                                            skeleton.rest_joints("male", dtype=torch.float64))
    pos, glob = pos.numpy(), glob.numpy()

    def bone_err(a: int, b: int) -> np.ndarray:
        return _angle_deg(pos[:, b] - pos[:, a], src[:, idx[b]] - src[:, idx[a]])

    bones, detail = {}, {}
    sets = dict(BONE_SETS)
    chain = [j for j in SPINE_CHAIN[:-1] if j in idx]
    sets["spine"] = tuple(zip(chain[1:-1], chain[2:]))
    sets["lumbar"] = (tuple(chain[:2]),)
    sets["torso"] = ((0, chain[-1]),)
    for name, pairs in sets.items():
        errs = [bone_err(a, b) for a, b in pairs if a in idx and b in idx]
        for (a, b), e in zip([(a, b) for a, b in pairs if a in idx and b in idx], errs):
            detail[f"{SMPL[a]}->{SMPL[b]}"] = _stats(e)
        if errs:
            bones[name] = _stats(np.concatenate(errs))

    # the same without the per-frame swing fix: how well the constant calibration alone transfers
    r0 = _retarget_arrays(bvh, joint_map, units, scale_root, swing_fix=False, calibration=calibration)
    pos0, _ = skeleton.forward_kinematics(torch.from_numpy(r0["local"]), torch.from_numpy(r0["trans"]),
                                          skeleton.rest_joints("male", dtype=torch.float64))
    pos0 = pos0.numpy()
    bones_rigid = {}
    for name, pairs in sets.items():
        pairs = [(a, b) for a, b in pairs if a in idx and b in idx]
        if pairs:
            bones_rigid[name] = _stats(np.concatenate([
                _angle_deg(pos0[:, b] - pos0[:, a], src[:, idx[b]] - src[:, idx[a]]) for a, b in pairs]))

    mid = 0.5 * (pos[:, 1] + pos[:, 2])
    mid_src = 0.5 * (src[:, idx[1]] + src[:, idx[2]])
    traj = {}
    for name, j in (("head", 15), ("left_wrist", 20), ("right_wrist", 21)):
        traj[name] = _trajectory_agreement(pos[:, j], src[:, idx[j]])
        traj[name + "_local"] = _trajectory_agreement(pos[:, j] - mid, src[:, idx[j]] - mid_src)

    head_up = glob[:, 15] @ np.array([0.0, 1.0, 0.0])
    head_fwd = glob[:, 15] @ np.array([0.0, 0.0, 1.0])
    # facing: body forward (hip axis x up) against the horizontal hip velocity where it moves > 0.3 m/s
    left = pos[:, 1] - pos[:, 2]
    body_fwd = np.cross(left, np.array([0.0, 0.0, 1.0]))
    vel = np.gradient(mid, axis=0) * bvh.fps if bvh.num_frames > 1 else np.zeros_like(mid)
    vel[:, 2] = 0.0
    moving = np.linalg.norm(vel, axis=-1) > 0.3
    facing = float(np.mean(_angle_deg(body_fwd[moving], vel[moving]))) if moving.sum() >= 5 else None
    feet = pos[:, [7, 8, 10, 11], 2]
    lowest = feet.min(1)

    def hinge_share(j: int, axis: int) -> float:
        rr = r["local"][:, j]
        aa = np.stack([rr[:, 2, 1] - rr[:, 1, 2], rr[:, 0, 2] - rr[:, 2, 0], rr[:, 1, 0] - rr[:, 0, 1]], -1)
        n_aa = np.linalg.norm(aa, axis=-1)
        return float(np.sum(np.abs(aa[:, axis])) / max(np.sum(n_aa), 1e-12))

    return {
        "file": str(bvh.source), "frames": bvh.num_frames, "fps": bvh.fps, "joint_map": r["label"],
        "units": r["units"], "root_scale": r["root_scale"], "calibration": r["calibration"],
        "bones": bones, "bones_without_swing_fix": bones_rigid, "bones_detail": detail, "trajectories": traj,
        "facing_vs_motion_deg": facing,
        "upright": {
            "min_head_above_pelvis_m": float(np.min(pos[:, 15, 2] - pos[:, 0, 2])),
            "mean_torso_tilt_deg": float(np.mean(_angle_deg(pos[:, 12] - pos[:, 0], np.array([0, 0, 1.0])))),
            "mean_head_tilt_deg": float(np.mean(_angle_deg(head_up, np.array([0, 0, 1.0])))),
            "mean_head_pitch_deg": float(np.mean(np.degrees(np.arcsin(np.clip(head_fwd[:, 2], -1, 1))))),
        },
        "floor": {"lowest_foot_joint_min_m": float(lowest.min()), "lowest_foot_joint_median_m": float(np.median(lowest)),
                  "lowest_foot_joint_max_m": float(lowest.max())},
        "hinge": {"left_knee_x": hinge_share(4, 0), "right_knee_x": hinge_share(5, 0),
                  "left_elbow_y": hinge_share(18, 1), "right_elbow_y": hinge_share(19, 1)},
        "calibration_spread_deg": {SMPL[j]: v for j, v in r["spread"].items()},
        "calibration_rule": {SMPL[j]: v for j, v in r["rule"].items()},
    }


def format_report(rep: dict, detail: bool = True) -> str:
    """Human-readable lines for one report."""
    lines = [f"{rep['file']}: {rep['frames']} frames @ {rep['fps']:g} fps, map={rep['joint_map']}, "
             f"units={rep['units']}, root scale={rep['root_scale']:.3f}"]
    lines.append("  bone directions (deg):  " + "  ".join(
        f"{k} {v['mean_deg']:.2f}/{v['max_deg']:.2f}" for k, v in rep["bones"].items()))
    if detail:
        lines.append("  per bone (mean/max deg):  " + "  ".join(
            f"{k} {v['mean_deg']:.2f}/{v['max_deg']:.2f}" for k, v in rep["bones_detail"].items()))
    lines.append("  without the per-frame swing fix:  " + "  ".join(
        f"{k} {v['mean_deg']:.2f}/{v['max_deg']:.2f}" for k, v in rep["bones_without_swing_fix"].items()))
    lines.append("  trajectories (residual cm / relative, scale):  " + "  ".join(
        f"{k} {v['residual_cm']:.2f}/{v['relative']:.3f} x{v['scale']:.2f}" for k, v in rep["trajectories"].items()))
    u, f, h = rep["upright"], rep["floor"], rep["hinge"]
    lines.append(f"  upright: head-pelvis min {u['min_head_above_pelvis_m']:.2f} m, torso tilt {u['mean_torso_tilt_deg']:.1f} deg, "
                 f"head tilt {u['mean_head_tilt_deg']:.1f} deg (pitch {u['mean_head_pitch_deg']:+.1f}); facing vs motion "
                 f"{'-' if rep['facing_vs_motion_deg'] is None else format(rep['facing_vs_motion_deg'], '.1f')} deg; "
                 "lowest foot joint z min/median/max "
                 f"{f['lowest_foot_joint_min_m']:.3f}/{f['lowest_foot_joint_median_m']:.3f}/{f['lowest_foot_joint_max_m']:.3f} m")
    lines.append("  hinge share: " + "  ".join(f"{k} {v:.2f}" for k, v in h.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Debug CLI: per-file retarget figures, then the mean over files."""
    ap = argparse.ArgumentParser(prog="python -m model.retarget", description="Retarget BVH files to SMPL and print the error figures.")
    ap.add_argument("files", nargs="+", type=Path)
    ap.add_argument("--map", default=None, help="built-in map name or JSON file (default: detect)")
    ap.add_argument("--units", default="auto", help="auto, m, cm, mm, inch")
    ap.add_argument("--calibration", default="auto", choices=("auto", "motion", "rest"))
    ap.add_argument("--json", action="store_true", help="print the full reports as JSON")
    ap.add_argument("--brief", action="store_true", help="bone sets only, no per-bone lines")
    args = ap.parse_args(argv)
    reports, failed = [], 0
    for f in args.files:
        try:
            rep = retarget_report(f, args.map, args.units, calibration=args.calibration)
        except (MotionFormatError, OSError) as e:
            print(f"FAILED {e}", file=sys.stderr)
            failed += 1
            continue
        reports.append(rep)
        if not args.json:
            print(format_report(rep, detail=not args.brief))
    if args.json:
        print(json.dumps(reports, indent=1))
    elif len(reports) > 1:
        print("all files (mean of per-file means / max of maxima):")
        for k in ACCEPTANCE_SETS + ("lumbar", "torso", "feet", "collars"):
            vals = [r["bones"][k] for r in reports if k in r["bones"]]
            if vals:
                print(f"  {k:11s} {np.mean([v['mean_deg'] for v in vals]):6.2f} / {max(v['max_deg'] for v in vals):6.2f}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
