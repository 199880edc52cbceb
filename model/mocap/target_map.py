"""Which bone of a humanoid armature is which SMPL joint: name presets, a topology fallback, checks, JSON.

A *mapping* is the importers' joint-map format (model/mocap/joint_maps/*.json): a JSON object
{smpl_joint_name: bone_name}; joints left out are unmapped. Beware SMPL's names: ``left_collar`` is the
clavicle, ``left_shoulder`` the upper arm (the shoulder *joint*), ``left_elbow`` the forearm,
``left_wrist`` the hand; ``left_ankle`` is the foot bone and ``left_foot`` the toes (the ball joint).

Presets (target_presets/*.json beside this file): {"label", "joints": {smpl_name: [candidate bone
names, best first]}, "properties": {bone: {custom property: value}} (constants the take keys, e.g.
Rigify's IK/FK switches), "notes"}. Names are compared without namespace (``mixamorig:``), case,
spaces, ``_ - .``; a candidate also matches the part of a bone name after a separator when only one bone
fits (``Character1_LeftArm``); side suffixes ``.L``/``_L``/``.l`` also match ``L_``/``Left`` forms.

Detection (`detect_target_map`): every preset is tried; the one mapping the most joints wins (ties:
PRESET_ORDER), joints it misses are filled from the topology; when no preset maps the required joints,
the topology alone maps them: from the bone hierarchy and rest positions (`topology_map`): the lowest
leaves are the feet, the highest the head, the sideways-farthest the hands; the pelvis is where their
chains meet; along each chain the joints are the bone heads whose segment lengths best fit SMPL's
proportions (so twist segments, carriers and end bones are skipped); left is the side the feet point
to the left of.
"""
from __future__ import annotations

import difflib
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..body import skeleton
from ..errors import JointMapError
from .retarget import load_joint_map
from .target import LEGS, R0, TargetRig

SMPL = skeleton.JOINT_NAMES
J = {n: i for i, n in enumerate(SMPL)}
PRESETS_DIR = Path(__file__).resolve().parent / "target_presets"
# detection preference on ties (control rigs before their deform-only exports before generic names)
PRESET_ORDER = ("mixamo", "rigify", "rigify_def", "rigify_metarig", "unreal", "unity", "auto_rig_pro", "cc_base",
                "blender_lr")
TARGET_REQUIRED = REQUIRED = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
            "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist")
# name matching order: chest before the lower spine (a rig with Spine + Chest maps Chest to spine3)
RESOLVE_ORDER = (0, 1, 2, 4, 5, 7, 8, 10, 11, 9, 6, 3, 12, 15, 13, 14, 16, 17, 18, 19, 20, 21)
# limb chains: each joint's bone must hang below the previous one's
LIMB_CHAINS = ((1, 4, 7, 10), (2, 5, 8, 11), (16, 18, 20), (17, 19, 21))
_SEP = " _-.:|"


@dataclass(frozen=True)
class Preset:
    name: str
    label: str
    joints: dict[str, tuple[str, ...]]
    properties: dict[str, dict[str, float]]
    notes: str = ""


@dataclass
class Detection:
    """What detection found: the mapping {smpl_name: bone_name} and how."""

    mapping: dict[str, str]
    method: str                       # "names", "names+topology" or "topology"
    preset: str | None = None
    label: str = ""
    properties: dict[str, dict[str, float]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def unmapped(self) -> list[str]:
        return [n for n in SMPL if n not in self.mapping]


# ----------------------------------------------------------------------------------------------
# presets and names

def _key(name: str) -> str:
    name = re.split(r"[:|]", name)[-1]
    return "".join(c for c in name.lower() if c not in _SEP)


def _variants(cand: str) -> list[str]:
    """Keys a candidate matches: itself, and for x.L / x.R also L_x, Left_x, x_Left (and R forms)."""
    out = [_key(cand)]
    m = re.match(r"^(.*?)[._ -]([LRlr])$", cand)
    if m:
        base, side = _key(m.group(1)), m.group(2).lower()
        word = "left" if side == "l" else "right"
        out += [side + base, word + base, base + word]
    return out


def load_preset(name: str) -> Preset:
    path = PRESETS_DIR / f"{name}.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise JointMapError(f"{path}: cannot read the rig preset ({e})") from None
    joints = {k: tuple([v] if isinstance(v, str) else v) for k, v in data["joints"].items()}
    bad = [k for k in joints if k not in J]
    if bad:
        raise JointMapError(f"{path}: unknown SMPL joint name(s) {', '.join(bad)}")
    return Preset(name, data.get("label", name), joints, dict(data.get("properties", {})), data.get("notes", ""))


def presets() -> list[Preset]:
    """The built-in rig presets in detection order."""
    names = [p.stem for p in sorted(PRESETS_DIR.glob("*.json"))]
    return [load_preset(n) for n in sorted(names, key=lambda n: (PRESET_ORDER.index(n) if n in PRESET_ORDER else 99, n))]


def _find(bones: tuple[str, ...], cand: str, used: set[int], keys: list[str] | None = None,
          tails: list[list[str]] | None = None) -> int | None:
    """The one bone a candidate name picks (exact, then normalised, then after a separator), or None.
    keys / tails: the bones' normalised names and normalised name endings after each separator (cached)."""
    if cand in bones:
        i = bones.index(cand)
        return None if i in used else i
    if keys is None or tails is None:
        keys, tails = _bone_keys(bones)
    want = set(_variants(cand))
    hits = [i for i, k in enumerate(keys) if k in want]
    if not hits:
        hits = [i for i, ends in enumerate(tails) if want.intersection(ends)]
    hits = [i for i in hits if i not in used]
    return hits[0] if len(hits) == 1 else None


def _bone_keys(bones: tuple[str, ...]) -> tuple[list[str], list[list[str]]]:
    keys, tails = [], []
    for b in bones:
        keys.append(_key(b))
        tail = re.split(r"[:|]", b)[-1]
        tails.append([_key(tail[pos + 1:]) for pos, ch in enumerate(tail) if ch in _SEP])
    return keys, tails


def match_preset(preset: Preset, bones: tuple[str, ...]) -> dict[int, int]:
    """{SMPL index: bone index} for the joints whose candidates pick one unused bone."""
    out: dict[int, int] = {}
    used: set[int] = set()
    keys, tails = _bone_keys(bones)
    for j in RESOLVE_ORDER:
        for cand in preset.joints.get(SMPL[j], ()):
            i = _find(bones, cand, used, keys, tails)
            if i is not None:
                out[j] = i
                used.add(i)
                break
    return out


# ----------------------------------------------------------------------------------------------
# checks

def _facing(rig: TargetRig, idx: dict[int, int]) -> np.ndarray:
    """Horizontal forward direction of the rig in its rest pose: where the feet point."""
    heads, frames = rig.heads_world(), rig.frames_world()
    fwd = np.zeros(3)
    for ankle, toe in ((7, 10), (8, 11)):
        if ankle in idx:
            d = heads[idx[toe]] - heads[idx[ankle]] if toe in idx else frames[idx[ankle]][:, 1]
            fwd += d / max(np.linalg.norm(d), 1e-12)
    fwd[2] = 0.0
    if np.linalg.norm(fwd) < 1e-6:
        fwd = rig.world_parts()[0] @ np.array([0.0, -1.0, 0.0])  # Blender's convention: characters face -Y
        fwd[2] = 0.0
    return fwd / max(np.linalg.norm(fwd), 1e-12)


def check_target_map(rig: TargetRig, idx: dict[int, int], label: str = "joint map") -> None:
    """JointMapError (one line) unless the mapping can drive the rig: required joints mapped, one bone per
    joint, every bone below the pelvis bone, limb joints below each other, left on the character's left."""
    where = f"{rig.name}: {label}"
    missing = [n for n in REQUIRED if J[n] not in idx]
    if missing:
        raise JointMapError(f"{where}: required SMPL joints unmapped: {', '.join(missing)}")
    seen: dict[int, int] = {}
    for j, b in sorted(idx.items()):
        if b in seen:
            raise JointMapError(f"{where}: {SMPL[seen[b]]} and {SMPL[j]} both map to {rig.bones[b]!r}")
        seen[b] = j
    pelvis = idx[0]
    for j, b in sorted(idx.items()):
        if j and not rig.is_below(b, pelvis):
            raise JointMapError(f"{where}: {SMPL[j]} -> {rig.bones[b]!r} is not below pelvis -> "
                                f"{rig.bones[pelvis]!r}; map the pelvis to the bone that carries the whole body")
    for chain in LIMB_CHAINS:
        prev = None
        for j in chain:
            if j not in idx:
                continue
            if prev is not None and not rig.is_below(idx[j], idx[prev]):
                raise JointMapError(f"{where}: {SMPL[j]} -> {rig.bones[idx[j]]!r} is not below "
                                    f"{SMPL[prev]} -> {rig.bones[idx[prev]]!r} in the armature")
            prev = j
    heads = rig.heads_world()
    left = np.cross(np.array([0.0, 0.0, 1.0]), _facing(rig, idx))
    for a, b in ((1, 2), (16, 17), (20, 21)):
        if float(np.dot(heads[idx[a]] - heads[idx[b]], left)) < 0:
            raise JointMapError(f"{where}: left/right look swapped: {SMPL[a]} -> {rig.bones[idx[a]]!r} is on the "
                                f"character's right of {SMPL[b]} -> {rig.bones[idx[b]]!r} (the feet point "
                                "forward; SMPL's left is the character's own left)")


def resolve_target_map(spec, rig: TargetRig) -> dict[int, int]:
    """A mapping (dict {smpl_name: bone_name}, a JSON file, or a built-in importer map name) -> checked
    {SMPL index: bone index}. Bad entries raise JointMapError: one line naming the map, joint and bone."""
    if isinstance(spec, Detection):
        spec = spec.mapping
    try:
        label, data = load_joint_map(spec)
    except JointMapError as e:
        raise JointMapError(f"{rig.name}: {e}") from None
    if isinstance(spec, dict):
        label = "joint map"
    idx: dict[int, int] = {}
    for name, bone in data.items():
        if bone not in rig.bones:
            close = difflib.get_close_matches(bone, rig.bones, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise JointMapError(f"{rig.name}: {label}: {name} -> {bone!r}: no bone of that name in the armature{hint}")
        idx[J[name]] = rig.bones.index(bone)
    check_target_map(rig, idx, label)
    return idx


def target_map_names(rig: TargetRig, idx: dict[int, int]) -> dict[str, str]:
    """{SMPL index: bone index} -> {smpl_name: bone_name} in SMPL order (the JSON format)."""
    return {SMPL[j]: rig.bones[idx[j]] for j in range(len(SMPL)) if j in idx}


def write_target_map(path: str | Path, mapping: dict[str, str]) -> Path:
    """Save a mapping as the importers' joint-map JSON (SMPL order, unmapped joints left out)."""
    path = Path(path)
    ordered = {n: mapping[n] for n in SMPL if mapping.get(n)}
    unknown = [k for k in mapping if k not in J]
    if unknown:
        raise JointMapError(f"{path}: unknown SMPL joint name(s) {', '.join(unknown)}")
    path.write_text(json.dumps(ordered, indent=2) + "\n", encoding="utf-8")
    return path


def read_target_map(path: str | Path) -> dict[str, str]:
    """A joint-map JSON file -> {smpl_name: bone_name} (SMPL names checked; bones are checked against a rig
    by resolve_target_map)."""
    _, data = load_joint_map(Path(path))
    return {n: data[n] for n in SMPL if n in data}


# ----------------------------------------------------------------------------------------------
# topology

def _smpl_rest_z_up() -> np.ndarray:
    return skeleton.rest_joints("male").double().numpy() @ R0.T


def _lengths(points: list[np.ndarray]) -> np.ndarray:
    return np.array([np.linalg.norm(b - a) for a, b in zip(points[:-1], points[1:])])


def _fit_chain(points: np.ndarray, smpl: np.ndarray, last_fixed: bool = False) -> tuple[float, tuple[int, ...]]:
    """Pick len(smpl) increasing indices into points, the first at 0 (the last at the end if last_fixed),
    whose segment lengths best fit the SMPL segment lengths up to a common scale: (cost, indices)."""
    want = _lengths(list(smpl))
    best = (np.inf, ())
    k, n = len(smpl), len(points)
    if n < k:
        return best
    for mid in itertools.combinations(range(1, n - 1 if last_fixed else n), k - 2 if last_fixed else k - 1):
        ids = (0,) + mid + ((n - 1,) if last_fixed else ())
        got = _lengths([points[i] for i in ids])
        scale = got.sum() / want.sum()
        if scale <= 0 or np.any(got <= 0):
            continue
        cost = float(np.sum(((got - scale * want) / (scale * want)) ** 2))
        if cost < best[0]:
            best = (cost, ids)
    return best


def topology_map(rig: TargetRig) -> dict[int, int]:
    """{SMPL index: bone index} from the hierarchy and rest positions alone (see the module docstring)."""
    heads, tails = rig.heads_world(), rig.tails_world()
    kids = rig.children()
    leaves = [i for i in range(len(rig.bones)) if not kids[i]]
    if len(leaves) < 5:
        raise JointMapError(f"{rig.name}: topology: {len(leaves)} chain ends; a humanoid has at least 5 "
                            "(head, hands, feet)")
    z = tails[:, 2]
    lo, hi = float(min(heads[:, 2].min(), z.min())), float(max(heads[:, 2].max(), z.max()))
    height = hi - lo
    if height <= 0:
        raise JointMapError(f"{rig.name}: topology: the rest pose is flat")

    def path(a: int, b: int) -> list[int]:
        """Bones from below a down to b (a excluded, b included)."""
        out = [b]
        for p in rig.ancestors(b):
            if p == a:
                return out[::-1]
            out.append(p)
        return []

    def lca(*bs: int) -> int | None:
        common = None
        for b in bs:
            chain = [b] + rig.ancestors(b)
            common = chain if common is None else [c for c in chain if c in common]
        return common[0] if common else None

    # feet: the two lowest leaves in different subtrees, apart sideways
    low = sorted(leaves, key=lambda i: z[i])[: max(6, len(leaves) // 4)]
    feet = None
    for a, b in itertools.combinations(low, 2):
        if np.linalg.norm((tails[a] - tails[b])[:2]) > 0.05 * height and z[a] < lo + 0.15 * height \
                and z[b] < lo + 0.15 * height:
            root = lca(a, b)
            if root is not None and len(path(root, a)) >= 3 and len(path(root, b)) >= 3:
                feet = (a, b)
                break
    if feet is None:
        raise JointMapError(f"{rig.name}: topology: cannot find two feet (chain ends near the floor, apart)")
    head_leaf = max((i for i in leaves if not any(rig.is_below(i, f) or i == f for f in feet)), key=lambda i: z[i],
                    default=None)
    if head_leaf is None or z[head_leaf] < lo + 0.6 * height:
        raise JointMapError(f"{rig.name}: topology: no chain end high enough to be the head")
    pelvis = lca(feet[0], feet[1], head_leaf)
    if pelvis is None:
        raise JointMapError(f"{rig.name}: topology: the feet and the head are not in one hierarchy")

    # each foot: the leaf of its side reaching farthest forward (toes, not a heel)
    legs_root = lca(*feet)

    def leg_leaves(f: int) -> list[int]:
        top = path(legs_root, f)[0]
        return [i for i in leaves if i == top or rig.is_below(i, top)]

    # the first bone of each leg hanging off the pelvis, and the hip joint: its first laterally offset head
    smpl = _smpl_rest_z_up()
    fwd = np.zeros(3)
    leg_info = []
    for f in feet:
        cands = [i for i in leg_leaves(f) if z[i] < lo + 0.15 * height]
        hip_guess = heads[path(legs_root, f)[0]]
        toe = max(cands, key=lambda i: np.linalg.norm((tails[i] - hip_guess)[:2]))
        leg_info.append(toe)
        fwd += (tails[toe] - hip_guess) * np.array([1.0, 1.0, 0.0])
    # forward: the feet's mean horizontal reach minus its sideways part
    lateral = heads[path(legs_root, leg_info[0])[0]] - heads[path(legs_root, leg_info[1])[0]]
    lateral[2] = 0.0
    if np.linalg.norm(lateral) < 1e-6:
        lateral = (tails[leg_info[0]] - tails[leg_info[1]]) * np.array([1.0, 1.0, 0.0])
    lateral /= max(np.linalg.norm(lateral), 1e-12)
    fwd -= np.dot(fwd, lateral) * lateral
    if np.linalg.norm(fwd) < 1e-6:
        fwd = np.array([0.0, -1.0, 0.0])
    fwd /= np.linalg.norm(fwd)
    left = np.cross(np.array([0.0, 0.0, 1.0]), fwd)

    idx: dict[int, int] = {0: pelvis}
    sides = sorted(leg_info, key=lambda t: -float(np.dot(tails[t] - heads[pelvis], left)))  # left first
    for (hip_j, knee_j, ankle_j), toe_j, leaf in zip(LEGS, (10, 11), sides):
        chain = path(pelvis, leaf)
        # the hip: the first bone whose head sits off the midline
        off = [b for b in chain if abs(np.dot(heads[b] - heads[pelvis], left)) > 0.02 * height]
        if len(off) < 3:
            raise JointMapError(f"{rig.name}: topology: the leg chain to {rig.bones[leaf]!r} is too short")
        start = chain.index(off[0])
        chain = chain[start:]
        pts = np.array([heads[b] for b in chain])
        cost, ids = _fit_chain(pts, smpl[[hip_j, knee_j, ankle_j, toe_j]])
        if not ids:
            raise JointMapError(f"{rig.name}: topology: cannot find hip, knee, ankle and toes on {rig.bones[leaf]!r}")
        for j, i in zip((hip_j, knee_j, ankle_j, toe_j), ids):
            idx[j] = chain[i]

    # spine: pelvis -> head leaf; the chest is where the arms branch off
    spine = path(pelvis, head_leaf)
    spine_set = set(spine)
    legs = set()
    for leaf in sides:
        legs |= set(path(pelvis, leaf))
    arm_leaves = [i for i in leaves if i not in spine_set and not any(rig.is_below(i, b) for b in legs)
                  and i not in legs and rig.is_below(i, pelvis)]
    hands = []
    for sign in (1.0, -1.0):
        side = [i for i in arm_leaves if sign * np.dot(tails[i] - heads[pelvis], left) > 0.15 * height]
        if not side:
            raise JointMapError(f"{rig.name}: topology: no arm on the character's {'left' if sign > 0 else 'right'}")
        hands.append(max(side, key=lambda i: sign * np.dot(tails[i] - heads[pelvis], left)))
    branch = [lca(h, head_leaf) for h in hands]
    if branch[0] != branch[1] or branch[0] not in spine_set:
        raise JointMapError(f"{rig.name}: topology: the arms do not branch from one spine bone")
    chest = branch[0]
    idx[9] = chest
    lower = spine[: spine.index(chest)]
    if lower:
        pts = np.array([heads[pelvis]] + [heads[b] for b in lower] + [heads[chest]])
        if len(lower) >= 2:
            _, ids = _fit_chain(pts, smpl[[0, 3, 6, 9]], last_fixed=True)
            if ids:
                idx[3], idx[6] = lower[ids[1] - 1], lower[ids[2] - 1]
            else:
                idx[3], idx[6] = lower[0], lower[-1]
        else:
            idx[3] = lower[0]
    upper = spine[spine.index(chest) + 1:]
    if not upper:
        raise JointMapError(f"{rig.name}: topology: nothing above the chest for the neck and head")
    if len(upper) == 1:
        idx[15] = upper[0]
    else:
        # neck = the first bone above the chest; head = the bone whose head best fits SMPL's neck length
        pts = np.array([heads[b] for b in upper] + [tails[upper[-1]]])
        neck_len = np.linalg.norm(smpl[15] - smpl[12]) * (np.linalg.norm(pts[0] - heads[chest]) /
                                                         np.linalg.norm(smpl[12] - smpl[9]))
        best = min(range(1, len(upper)), key=lambda i: abs(np.linalg.norm(pts[i] - pts[0]) - neck_len))
        idx[12], idx[15] = upper[0], upper[best]

    for (collar_j, sh_j, el_j, wr_j), hand in zip(((13, 16, 18, 20), (14, 17, 19, 21)), hands):
        chain = path(chest, hand)
        pts = np.array([heads[b] for b in chain])
        with_collar = _fit_chain(pts, smpl[[collar_j, sh_j, el_j, wr_j]])
        without = _fit_chain(pts, smpl[[sh_j, el_j, wr_j]])
        if with_collar[1] and with_collar[0] <= without[0] + 0.05:
            ids, joints = with_collar[1], (collar_j, sh_j, el_j, wr_j)
        elif without[1]:
            ids, joints = without[1], (sh_j, el_j, wr_j)
        else:
            raise JointMapError(f"{rig.name}: topology: cannot find shoulder, elbow and wrist on {rig.bones[hand]!r}")
        for j, i in zip(joints, ids):
            idx[j] = chain[i]
    return idx


# ----------------------------------------------------------------------------------------------
# detection

def detect_target_map(rig: TargetRig) -> Detection:
    """The best mapping the bone names and the hierarchy give (see the module docstring)."""
    best = None
    for p in presets():
        idx = match_preset(p, rig.bones)
        if not all(J[r] in idx for r in REQUIRED):
            continue
        try:
            check_target_map(rig, idx, p.label)
        except JointMapError:
            continue
        if best is None or len(idx) > len(best[1]):
            best = (p, idx)
    topo, topo_error = None, None
    if best is None or len(best[1]) < len(SMPL):
        try:
            topo = topology_map(rig)
            check_target_map(rig, topo, "topology")
        except JointMapError as e:
            topo, topo_error = None, str(e)
    if best is not None:
        p, idx = best
        method = "names"
        notes = [f"names: {p.label} preset ({len(idx)} of {len(SMPL)} joints)"]
        if topo is not None and len(idx) < len(SMPL):
            filled = dict(idx)
            used = set(idx.values())
            for j, b in topo.items():
                if j not in filled and b not in used:
                    trial = dict(filled)
                    trial[j] = b
                    try:
                        check_target_map(rig, trial, "names+topology")
                    except JointMapError:
                        continue
                    filled, used = trial, used | {b}
            if len(filled) > len(idx):
                notes.append(f"topology filled {', '.join(SMPL[j] for j in sorted(set(filled) - set(idx)))}")
                idx, method = filled, "names+topology"
        props = {b: dict(v) for b, v in p.properties.items() if b in rig.bones}
        return Detection(target_map_names(rig, idx), method, p.name, p.label, props, notes)
    if topo is not None:
        return Detection(target_map_names(rig, topo), "topology", None, "topology",
                         notes=["no name preset fits; joints found from the hierarchy and rest positions"])
    raise JointMapError(f"{rig.name}: no rig preset fits the bone names "
                        f"({', '.join(rig.bones[:8])}{'...' if len(rig.bones) > 8 else ''}) and {topo_error}; "
                        "map the joints by hand")


def target_map_properties(mapping: dict[str, str], rig: TargetRig) -> dict[str, dict[str, float]]:
    """The constant custom properties to key with a mapping: those of the preset the mapping follows
    (Rigify's IK/FK switches when the mapping drives Rigify's FK controls), only bones the rig has."""
    for p in presets():
        if not p.properties:
            continue
        picks = match_preset(p, rig.bones)
        agree = sum(mapping.get(SMPL[j]) == rig.bones[b] for j, b in picks.items())
        if agree >= len(REQUIRED):
            return {b: dict(v) for b, v in p.properties.items() if b in rig.bones}
    return {}
