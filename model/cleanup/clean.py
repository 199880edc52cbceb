"""Post-processing of a reconstructed Motion: keep the tracked head and hands, plant the feet.

``clean_motion(motion, targets)`` returns a new Motion (the input is not changed: keep it as the raw
result) after, in this order:

1. **Head**: the root is moved so the head joint sits exactly on the tracked head joint, and the head
   bone takes the tracked orientation (a local rotation of the neck's child only).
2. **Hands**: two-bone IK on each arm (shoulder -> elbow -> wrist; the elbow flexes about the hinge axis
   the model gave it, or where the model's arm is nearly straight its anatomical axis, always to the
   anatomical side; the shoulder swings the arm) puts the wrist on the tracked wrist; the hand takes the
   tracked orientation. A wrist beyond the arm's reach is reached by the collar turning the shoulder
   towards it (a shrug); where even that falls short, first the chest twists about its up axis (up to
   35 deg), then it leans towards the wrist about the head (up to 15 deg; the head stays), each eased over
   0.2 s. A target beyond all of these leaves the arm straight, pointing at it.
3. **Feet** (``feet=True``): contacts are found per foot from the predicted foot joint's speed
   (smoothed over 0.1 s: < 0.6 m/s to enter, > 0.9 m/s to leave) and height (its sole within 8 cm of
   the floor), kept if they last 0.15 s; gaps under 0.1 s are closed. During a contact the ankle and
   the toe-base joint are pinned where the foot was on average (median), at most 3 cm above the floor
   and never below it; two-bone IK on the leg (hip -> knee -> ankle, the knee a hinge as the elbow) reaches
   the ankle, the ankle turns to reach the toe; where the pinned ankle is out of the leg's reach, the
   heel lifts (the toe stays), held 0.2 s either side and eased over a 0.1 s Gaussian so it rises at
   under 2 cm/s. The pin blends in over the 0.1 s before a contact and out over the 0.1 s after it.
   Out of contact the feet are only kept out of the floor.

The floor is world z = ``floor`` (see calibrate.py). A foot joint's height above the floor with the
foot flat is ``FLOOR_CLEARANCE`` (ankle 0.11 m, toe base 0.025 m, measured on the Bandai takes
retargeted to SMPL) times the motion's skeleton scale; ``sole_height`` = the lower of the two over their
clearances is what "the foot's height above the floor" means in the reports.

Everything runs on numpy float64 (the Motion's tensors are converted at the ends).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..body import skeleton
from ..body.motion import Motion
from ..errors import OptionError
from ..geom.rotations_np import axis_angle_rotation, rotation_between

__all__ = ["CleanupOptions", "CleanupReport", "clean_motion", "cleanup_metrics", "sole_height", "foot_contacts", "fk_np",
           "targets_from_sparse",
           "FLOOR_CLEARANCE", "FEET", "ARMS", "LEGS"]

# (ankle, toe base) joints of the left and right foot; (shoulder, elbow, wrist) / (hip, knee, ankle) chains
FEET = ((7, 10), (8, 11))
ARMS = ((16, 18, 20), (17, 19, 21))
LEGS = ((1, 4, 7), (2, 5, 8))
FLOOR_CLEARANCE = {7: 0.11, 8: 0.11, 10: 0.025, 11: 0.025}  # m above the floor with the foot flat (scale 1)
HEEL_HOLD_S = 0.2  # s: a heel lifted for the leg's reach stays up this long either side of the need ...
HEEL_EASE_S = 0.1  # s: ... and rises / falls over a Gaussian of this sigma (a lift, not a snap)


@dataclass
class CleanupOptions:
    """What ``clean_motion`` does (every default is the add-on's and the CLI's)."""

    pin_head: bool = True        # head joint position and orientation = tracked
    pin_hands: bool = True       # arm IK to the tracked wrists, hand orientation = tracked
    feet: bool = True            # foot contacts, locking, floor
    floor: float = 0.0           # world z of the floor
    enter_speed: float = 0.6     # m/s: a foot slower than this (smoothed) may start a contact ...
    leave_speed: float = 0.9     # m/s: ... and ends it when faster than this
    max_height: float = 0.08     # m: sole height above the floor a contact allows
    min_contact_s: float = 0.15
    close_gap_s: float = 0.1
    blend_s: float = 0.1         # pin blend-in / blend-out time
    lift_max: float = 0.03       # m: a pinned foot sits at most this far above the floor
    wander: float = 0.08         # m (times the skeleton scale): a contact is cut where the predicted foot
                                 # strays further than this from where it was pinned

    def __post_init__(self) -> None:
        for name in ("enter_speed", "leave_speed", "max_height", "min_contact_s", "blend_s"):
            if getattr(self, name) <= 0:
                raise OptionError(f"cleanup {name} must be positive, got {getattr(self, name)}")
        if self.leave_speed < self.enter_speed:
            raise OptionError("cleanup leave_speed must be at least enter_speed")


@dataclass
class CleanupReport:
    """What was done: per-foot contact masks (N,) and pin weights (N,) in [0, 1], IK residuals (m)."""

    contacts: np.ndarray = field(default_factory=lambda: np.zeros((2, 0), dtype=bool))
    weights: np.ndarray = field(default_factory=lambda: np.zeros((2, 0)))
    hand_residual: np.ndarray = field(default_factory=lambda: np.zeros((2, 0)))
    foot_residual: np.ndarray = field(default_factory=lambda: np.zeros((2, 0)))
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# kinematics

def _rest(motion: Motion) -> np.ndarray:
    return motion.rest_joints(torch.float64).numpy()


def _offsets(rest: np.ndarray) -> np.ndarray:
    off = rest - rest[[0] + list(skeleton.PARENTS[1:])]
    off[0] = rest[0]
    return off


def fk_np(local: np.ndarray, trans: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """skeleton.forward_kinematics in numpy: (N, 22, 3, 3), (N, 3), (22, 3) -> positions, global rotations."""
    off = _offsets(rest)
    n = local.shape[0]
    g = np.empty_like(local)
    p = np.empty((n, skeleton.NUM_JOINTS, 3))
    g[:, 0] = local[:, 0]
    p[:, 0] = rest[0] + trans
    for j in range(1, skeleton.NUM_JOINTS):
        q = skeleton.PARENTS[j]
        g[:, j] = g[:, q] @ local[:, j]
        p[:, j] = p[:, q] + g[:, q] @ off[j]
    return p, g


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _slerp_dir(u: np.ndarray, v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit directions a fraction t (N,) of the way from unit u to unit v (N, 3) along the great circle."""
    cos = np.clip(np.sum(u * v, axis=-1), -1.0, 1.0)
    ang = np.arccos(cos)
    small = ang < 1e-6
    s = np.where(small, 1.0, np.sin(ang))
    a = np.where(small, 1.0 - t, np.sin((1.0 - t) * ang) / s)
    b = np.where(small, t, np.sin(t * ang) / s)
    return _unit(a[:, None] * u + b[:, None] * v)


def _reach_towards(pivot: np.ndarray, arm: np.ndarray, aim: np.ndarray, base: np.ndarray,
                   reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn the vector ``arm`` (pivot -> point, length kept) towards ``aim - pivot`` just enough that the
    point comes within ``reach`` of ``base`` (all (N, 3)); returns (new point, the turn fraction in [0, 1]).
    Rows already within reach are unchanged; rows that cannot get there turn all the way."""
    length = np.linalg.norm(arm, axis=-1, keepdims=True)
    u, v = _unit(arm), _unit(aim - pivot)
    lo, hi = np.zeros(len(arm)), np.ones(len(arm))
    need = np.linalg.norm(pivot + arm - base, axis=-1) > reach
    if not need.any():
        return pivot + arm, lo
    hi[~need] = 0.0
    for _ in range(24):  # bisection on the turn fraction
        mid = 0.5 * (lo + hi)
        ok = np.linalg.norm(pivot + length * _slerp_dir(u, v, mid) - base, axis=-1) <= reach
        hi = np.where(ok, mid, hi)
        lo = np.where(ok, lo, mid)
    t = np.where(need, hi, 0.0)
    return pivot + length * _slerp_dir(u, v, t), t


_CHEST = 9  # spine3


def _arm_spans(off: np.ndarray) -> list[tuple[int, float]]:
    """(collar joint, collar -> wrist length with the arm straight, less a 0.2 mm margin) of each arm."""
    return [(skeleton.PARENTS[shoulder], float(np.linalg.norm(off[[shoulder, elbow, wrist]], axis=-1).sum()) - 2e-4)
            for shoulder, elbow, wrist in ARMS]


def _twist_chest(local: np.ndarray, trans: np.ndarray, rest: np.ndarray, targets: np.ndarray, fps: float,
                 max_deg: float = 35.0) -> bool:
    """Where a wrist is out of reach even for a shoulder turned straight at it, twist the chest about its
    own up axis (which leaves the neck and head nearly in place) by the smallest angle up to ``max_deg``
    that brings both wrists within reach, eased in and out over 0.2 s. Returns whether anything moved."""
    pos, glob = fk_np(local, trans, rest)
    spans = _arm_spans(_offsets(rest))
    need = np.max([np.linalg.norm(targets[:, k, :3, 3] - pos[:, collar], axis=-1) - span
                   for (collar, span), k in zip(spans, (1, 2))], axis=0) > 0
    if not need.any():
        return False
    n = np.flatnonzero(need)  # the search runs on these frames only
    up = _unit(glob[:, _CHEST] @ np.array([0.0, 1.0, 0.0]))  # the chest's own up axis, each frame
    axis = up[n]
    grid = np.radians(np.linspace(-max_deg, max_deg, 57))
    deficit = np.full((len(grid), len(n)), -np.inf)
    for i, a in enumerate(grid):
        rot = axis_angle_rotation(axis, np.full(len(n), a))
        for (collar, span), k in zip(spans, (1, 2)):
            c = pos[n, _CHEST] + (rot @ (pos[n, collar] - pos[n, _CHEST])[..., None])[..., 0]
            deficit[i] = np.maximum(deficit[i], np.linalg.norm(targets[n, k, :3, 3] - c, axis=-1) - span)
    ok = deficit <= 0
    cost = np.where(ok, np.abs(grid)[:, None], np.inf)
    pick = np.where(ok.any(axis=0), cost.argmin(axis=0), deficit.argmin(axis=0))
    best = np.zeros(len(local))
    best[n] = grid[pick]
    ang = _ease(best[:, None], fps)[:, 0]
    f = ang != 0  # the other frames keep their pose bit for bit
    g = axis_angle_rotation(up[f], ang[f]) @ glob[f, _CHEST]
    local[f, _CHEST] = np.swapaxes(glob[f, skeleton.PARENTS[_CHEST]], -1, -2) @ g
    return True


def _ease(best: np.ndarray, fps: float) -> np.ndarray:
    """Per-frame corrections (N, D) (zero where none is needed) eased in and out over 0.2 s: each frame
    holds the largest correction within 0.2 s, smoothed over 0.05 s, and never less than its own."""
    win = max(1, int(round(0.2 * fps)))
    size = np.linalg.norm(best, axis=-1)
    held = np.stack([best[max(0, i - win) + size[max(0, i - win):i + win + 1].argmax()] for i in range(len(best))])
    eased = _gauss(held, 0.05 * fps)
    return np.where((np.linalg.norm(eased, axis=-1) >= size)[:, None], eased, best)


def _lean_chest(local: np.ndarray, trans: np.ndarray, rest: np.ndarray, targets: np.ndarray, fps: float,
                max_deg: float = 15.0) -> bool:
    """Where a wrist is still out of reach after the twist (the arm already points at it: a target far to
    the side or above), lean the chest about the head towards it by the smallest angle up to ``max_deg``
    that brings both wrists within reach, eased over 0.2 s; the root moves so the head stays where it was.
    (The twist alone left the sample recording's left wrist 1.02 cm off the tracking for 6 frames.)
    Returns whether anything moved."""
    pos, glob = fk_np(local, trans, rest)
    off = _offsets(rest)
    head = pos[:, skeleton.HEAD]
    collars, spans = zip(*_arm_spans(off))
    deficit = np.stack([np.linalg.norm(targets[:, 1 + k, :3, 3] - pos[:, c], axis=-1) - spans[k]
                        for k, c in enumerate(collars)])  # (2, N)
    need = deficit.max(axis=0) > 0
    if not need.any():
        return False
    n = np.flatnonzero(need)  # the search runs on these frames only
    worst = deficit[:, n].argmax(axis=0)
    rel = pos[n, np.array(collars)[worst]] - head[n]  # the worse arm's collar about the head
    axis = _unit(np.cross(rel, targets[n, 1 + worst, :3, 3] - head[n]))
    grid = np.radians(np.linspace(0.0, max_deg, 61))
    trial = np.zeros((len(grid), len(n)))
    for i, a in enumerate(grid):
        rot = axis_angle_rotation(axis, np.full(len(n), a))
        for k, c in enumerate(collars):
            moved = head[n] + (rot @ (pos[n, c] - head[n])[..., None])[..., 0]
            trial[i] = np.maximum(trial[i], np.linalg.norm(targets[n, 1 + k, :3, 3] - moved, axis=-1) - spans[k])
    ok = trial <= 0
    pick = np.where(ok.any(axis=0), ok.argmax(axis=0), trial.argmin(axis=0))  # the smallest angle that reaches
    best = np.zeros((len(local), 3))
    best[n] = axis * grid[pick][:, None]
    lean = _ease(best, fps)
    f = np.linalg.norm(lean, axis=-1) > 0  # the other frames keep their pose bit for bit
    rot, chest = axis_angle_rotation(_unit(lean[f]), np.linalg.norm(lean[f], axis=-1)), pos[f, _CHEST]
    local[f, _CHEST] = np.swapaxes(glob[f, skeleton.PARENTS[_CHEST]], -1, -2) @ (rot @ glob[f, _CHEST])
    trans[f] += head[f] - (chest + (rot @ (head[f] - chest)[..., None])[..., 0])  # the head back where it was
    return True


# Each hinge's flexion axis in its chain's first joint's rest frame, as the normal of the bend
# cross(first - middle, end - middle) of a flexed limb: the elbows bend the forearm forward, the knees the
# shin backward (SMPL rest pose: x to the body's left, y up, z forward; measured on the bent frames of
# assets/sample_take.bvh, tests/cleanup/test_cleanup.py).
HINGE_AXES = {18: (0.0, 1.0, 0.0), 19: (0.0, -1.0, 0.0), 4: (-1.0, 0.0, 0.0), 5: (-1.0, 0.0, 0.0)}
BEND_SURE = np.sin(np.radians(15.0))  # a limb bent less than this has no bend plane worth keeping


def _hinge_axis(a: np.ndarray, b: np.ndarray, c: np.ndarray, g0: np.ndarray, middle: int,
                blend: bool = True) -> np.ndarray:
    """The axis (N, 3) the middle joint flexes about: the normal of the model's bend where the limb is
    clearly bent, turned to the anatomical side (a limb bent backwards flexes forwards through straight);
    blending into the joint's anatomical axis (HINGE_AXES, carried by the first joint) as the limb
    straightens, where the model's bend plane is noise and flips from frame to frame."""
    up = _unit(a - b)
    ref = g0 @ np.asarray(HINGE_AXES[middle])
    ref = _unit(ref - np.sum(ref * up, axis=-1, keepdims=True) * up)
    bend = np.cross(a - b, c - b)
    sin_bend = np.linalg.norm(bend, axis=-1) / np.maximum(
        np.linalg.norm(a - b, axis=-1) * np.linalg.norm(c - b, axis=-1), 1e-12)
    bend = _unit(bend) * np.where(np.sum(bend * ref, axis=-1) < 0, -1.0, 1.0)[:, None]
    w = np.clip(sin_bend / BEND_SURE, 0.0, 1.0) if blend else (sin_bend > 1e-9).astype(float)
    w = w * w * (3 - 2 * w)  # smoothstep: no kink where the blend starts
    mix = w[:, None] * bend + (1 - w[:, None]) * ref
    return np.where(np.linalg.norm(mix, axis=-1, keepdims=True) > 1e-9, _unit(mix), ref)


def _hinge_angle(axis: np.ndarray, lower: np.ndarray, upper: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The turn (N,) of the lower bone (middle -> end, (N, 3)) about ``axis`` that puts the end at distance
    d from the first joint (``upper``: first -> middle), bent the anatomical way (the bend's normal along
    the axis), the smaller of such turns; the nearest reachable distance where d is not.
    |upper + R(delta) lower| = d is  A + B cos(delta) + C sin(delta) = k: two roots about gamma."""
    along = np.sum(axis * lower, axis=-1)
    A = along * np.sum(axis * upper, axis=-1)
    B = np.sum(upper * lower, axis=-1) - A
    C = np.sum(upper * np.cross(axis, lower), axis=-1)
    k = 0.5 * (d ** 2 - np.sum(upper * upper, axis=-1) - np.sum(lower * lower, axis=-1))
    gamma = np.arctan2(C, B)
    spread = np.arccos(np.clip((k - A) / np.maximum(np.hypot(B, C), 1e-12), -1.0, 1.0))
    best, best_key = np.zeros(len(lower)), np.full(len(lower), np.inf)
    for delta in (gamma + spread, gamma - spread):
        delta = (delta + np.pi) % (2 * np.pi) - np.pi
        turned = (axis_angle_rotation(axis, delta) @ lower[..., None])[..., 0]
        anatomical = np.sum(np.cross(-upper, turned) * axis, axis=-1) >= -1e-9
        key = np.abs(delta) + np.where(anatomical, 0.0, 10.0)  # anatomical first, then the smaller turn
        best, best_key = np.where(key < best_key, delta, best), np.minimum(key, best_key)
    return best


def _solve_chain(local: np.ndarray, glob: np.ndarray, pos: np.ndarray, chain: tuple[int, int, int],
                 target: np.ndarray, rest: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
    """Two-bone IK, in place in ``local``, where ``frames`` (bool mask, default all): the chain's end
    reaches ``target`` (N, 3), clamped to the reach. The middle joint is a hinge: it flexes about its axis
    (``_hinge_axis``: the normal of the limb's plane in the model's pose, the joint's anatomical axis where
    the limb is nearly straight) until the end is at the target's distance; then the first joint swings the
    limb (minimal rotation) to point at the target. Twist and, where the limb is bent, the bend's plane are
    the model's. (Moving the middle joint within the plane of (root, middle, target) instead, as before,
    also turned the elbow about the other axes: Bandai-2 validation MPJRE with the cleanup 3.16 -> 2.82
    deg, MPJPE 2.94 -> 2.83 cm. Bending in the model's plane alone flipped a nearly straight elbow from
    one side to the other between frames: the sample take's right elbow, jerk 36 against 1 elsewhere.)
    Returns the end's residual distance (N,)."""
    j0, j1, j2 = chain
    sel = np.ones(len(local), dtype=bool) if frames is None else frames
    if not sel.any():
        return np.zeros(len(local))
    off = _offsets(rest)
    l1, l2 = float(np.linalg.norm(off[j1])), float(np.linalg.norm(off[j2]))
    a, b, c, t = pos[sel, j0], pos[sel, j1], pos[sel, j2], target[sel]
    d = np.clip(np.linalg.norm(t - a, axis=-1), abs(l1 - l2) + 1e-6, l1 + l2 - 1e-6)
    axis = _hinge_axis(a, b, c, glob[sel, j0], j1)
    flex = axis_angle_rotation(axis, _hinge_angle(axis, c - b, b - a, d))
    # an axis blended towards the anatomical one is not quite normal to the lower bone, which can leave the
    # end a fraction of a millimetre off the distance: a second turn in the plane the first one made
    # (clearly bent limbs: none) makes it exact
    v1 = (flex @ (c - b)[..., None])[..., 0]
    axis2 = _hinge_axis(a, b, b + v1, glob[sel, j0], j1, blend=False)
    flex = axis_angle_rotation(axis2, _hinge_angle(axis2, v1, b - a, d)) @ flex
    g1 = flex @ glob[sel, j1]
    c_new = b + (flex @ (c - b)[..., None])[..., 0]
    swing = rotation_between(c_new - a, t - a)
    g0n = swing @ glob[sel, j0]
    g1n = swing @ g1
    local[sel, j0] = np.swapaxes(glob[sel, skeleton.PARENTS[j0]], -1, -2) @ g0n
    local[sel, j1] = np.swapaxes(g0n, -1, -2) @ g1n
    res = np.zeros(len(local))
    res[sel] = np.abs(np.linalg.norm(t - a, axis=-1) - np.linalg.norm(c_new - a, axis=-1))
    return res


# --------------------------------------------------------------------------------------------------
# feet

def sole_height(pos: np.ndarray, scale: float = 1.0, floor: float = 0.0) -> np.ndarray:
    """(N, 2) each foot's height above the floor (m): the lower of ankle and toe base over their flat-foot
    clearance (FLOOR_CLEARANCE * scale)."""
    out = np.empty(pos.shape[:-2] + (2,))
    for k, (ankle, toe) in enumerate(FEET):
        out[..., k] = np.minimum(pos[..., ankle, 2] - FLOOR_CLEARANCE[ankle] * scale,
                                 pos[..., toe, 2] - FLOOR_CLEARANCE[toe] * scale) - floor
    return out


def _gauss(x: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0 or len(x) < 2:
        return x
    r = max(1, int(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    flat = x.reshape(len(x), -1)
    pad = np.pad(flat, ((r, r), (0, 0)), mode="edge")
    out = np.stack([np.convolve(pad[:, i], k, mode="valid") for i in range(flat.shape[1])], axis=1)
    return out.reshape(x.shape)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end] (inclusive) of each run of True."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] - 1))


def foot_contacts(pos: np.ndarray, fps: float, scale: float = 1.0,
                  opts: CleanupOptions | None = None) -> np.ndarray:
    """(2, N) contact masks of the left and right foot from joint positions (N, 22, 3) (see module doc)."""
    opts = opts or CleanupOptions()
    n = len(pos)
    h = sole_height(pos, scale, opts.floor)
    out = np.zeros((2, n), dtype=bool)
    for k, (ankle, toe) in enumerate(FEET):
        smooth = _gauss(pos[:, [ankle, toe]], 0.1 * fps / 2)
        speed = np.linalg.norm(np.gradient(smooth, axis=0), axis=-1).max(axis=-1) * fps if n > 1 else np.zeros(n)
        low = h[:, k] < opts.max_height
        on = False
        for t in range(n):  # hysteresis
            on = (speed[t] < opts.leave_speed) if on else (speed[t] < opts.enter_speed)
            out[k, t] = on and low[t]
        gap = int(round(opts.close_gap_s * fps))
        for a, b in _runs(~out[k]):
            if 0 < a and b < n - 1 and b - a + 1 <= gap:
                out[k, a:b + 1] = True
        shortest = int(round(opts.min_contact_s * fps))
        for a, b in _runs(out[k]):
            if b - a + 1 < shortest:
                out[k, a:b + 1] = False
    return out


def _split_contacts(contact: np.ndarray, foot: np.ndarray, radius: float, gap: int) -> np.ndarray:
    """Contacts cut where the predicted foot (N, 3) wanders more than ``radius`` from where the contact
    began (its horizontal distance from the contact's running median): a pin far from the prediction
    would stretch the leg. A cut leaves ``2 * gap`` frames free for the blend to step over."""
    out = contact.copy()
    for a, b in _runs(contact):
        start = a
        t = a
        while t <= b:
            centre = np.median(foot[start:t + 1, :2], axis=0)
            if np.linalg.norm(foot[t, :2] - centre) > radius and t - start > 2 * gap:
                out[t:min(b, t + 2 * gap - 1) + 1] = False
                start = t + 2 * gap
                t = start
                continue
            t += 1
    return out


def _weights(contact: np.ndarray, ramp: int) -> np.ndarray:
    """1 during contacts, linear ramps over ``ramp`` frames before and after, 0 elsewhere."""
    n = len(contact)
    w = contact.astype(np.float64)
    if ramp <= 0:
        return w
    idx = np.nonzero(contact)[0]
    if not len(idx):
        return w
    t = np.arange(n)
    # distance (frames) to the nearest contact frame
    pos = np.searchsorted(idx, t)
    left = np.where(pos > 0, t - idx[np.clip(pos - 1, 0, len(idx) - 1)], n)
    right = np.where(pos < len(idx), idx[np.clip(pos, 0, len(idx) - 1)] - t, n)
    dist = np.minimum(left, right)
    return np.clip(1.0 - dist / (ramp + 1.0), 0.0, 1.0)


# --------------------------------------------------------------------------------------------------

def targets_from_sparse(sparse: torch.Tensor) -> np.ndarray:
    """The (N, 3, 4, 4) head / left wrist / right wrist transforms ``clean_motion`` pins, from the model's
    (N, 54) tracking input (global 6D rotations and positions: model.body.features)."""
    from ..geom.rotations import sixd_to_matrix
    sp = sparse.detach().cpu().double()
    out = np.tile(np.eye(4), (sp.shape[0], 3, 1, 1))
    out[:, :, :3, :3] = sixd_to_matrix(sp[:, :18].reshape(-1, 3, 6)).numpy()
    out[:, :, :3, 3] = sp[:, 36:45].reshape(-1, 3, 3).numpy()
    return out


def clean_motion(motion: Motion, targets: np.ndarray | None = None, options: CleanupOptions | None = None
                 ) -> tuple[Motion, CleanupReport]:
    """The cleaned motion (a new Motion, same frames, rate, scale) and what was done.

    ``targets``: (N, 3, 4, 4) tracked head / left wrist / right wrist joint transforms (world, metres,
    SMPL joint orientations: the Take's joints), required for pinning the head and hands.
    """
    opts = options or CleanupOptions()
    n = motion.num_frames
    local = motion.local_rot.detach().cpu().double().numpy().copy()
    trans = motion.trans.detach().cpu().double().numpy().copy()
    rest = _rest(motion)
    report = CleanupReport(contacts=np.zeros((2, n), dtype=bool), weights=np.zeros((2, n)),
                           hand_residual=np.zeros((2, n)), foot_residual=np.zeros((2, n)))
    pin = (opts.pin_head or opts.pin_hands) and targets is not None
    if pin:
        targets = np.asarray(targets, dtype=np.float64)
        if targets.shape != (n, 3, 4, 4):
            raise OptionError(f"cleanup targets must be ({n}, 3, 4, 4), got {targets.shape}")
    if pin and opts.pin_head:
        pos, glob = fk_np(local, trans, rest)
        trans += targets[:, 0, :3, 3] - pos[:, skeleton.HEAD]
        parent = glob[:, skeleton.PARENTS[skeleton.HEAD]]
        local[:, skeleton.HEAD] = np.swapaxes(parent, -1, -2) @ targets[:, 0, :3, :3]
    if pin and opts.pin_hands:
        if _twist_chest(local, trans, rest, targets, motion.fps) and opts.pin_head:
            pos, glob = fk_np(local, trans, rest)  # the twist moved the head a little: pin it again
            trans += targets[:, 0, :3, 3] - pos[:, skeleton.HEAD]
        _lean_chest(local, trans, rest, targets, motion.fps)  # keeps the head where it is
        if opts.pin_head:  # the twist and the lean turned the neck: the head takes the tracked orientation again
            glob = fk_np(local, trans, rest)[1]
            local[:, skeleton.HEAD] = np.swapaxes(glob[:, skeleton.PARENTS[skeleton.HEAD]], -1, -2) @ targets[:, 0, :3, :3]
        pos, glob = fk_np(local, trans, rest)
        off = _offsets(rest)
        for k, (shoulder, elbow, wrist) in enumerate(ARMS):
            # a wrist beyond the arm's reach: the collar turns the shoulder towards it first (a shrug)
            collar = skeleton.PARENTS[shoulder]
            reach = float(np.linalg.norm(off[elbow]) + np.linalg.norm(off[wrist])) - 1e-4
            target = targets[:, 1 + k, :3, 3]
            new_sh, turned = _reach_towards(pos[:, collar], pos[:, shoulder] - pos[:, collar], target, target, reach)
            f = turned > 0  # only there: the other frames keep their pose bit for bit
            g = rotation_between(pos[f, shoulder] - pos[f, collar], new_sh[f] - pos[f, collar]) @ glob[f, collar]
            local[f, collar] = np.swapaxes(glob[f, skeleton.PARENTS[collar]], -1, -2) @ g
        pos, glob = fk_np(local, trans, rest)
        for k, chain in enumerate(ARMS):
            report.hand_residual[k] = _solve_chain(local, glob, pos, chain, targets[:, 1 + k, :3, 3], rest)
        pos, glob = fk_np(local, trans, rest)
        for k, (_, elbow, wrist) in enumerate(ARMS):
            local[:, wrist] = np.swapaxes(glob[:, elbow], -1, -2) @ targets[:, 1 + k, :3, :3]
    if opts.feet and n > 1:
        _plant_feet(local, trans, rest, motion.fps, float(motion.scale), opts, report)
    out = Motion(torch.from_numpy(local).to(motion.local_rot.dtype), torch.from_numpy(trans).to(motion.trans.dtype),
                 motion.fps, gender=motion.gender, betas=motion.betas, source=motion.source,
                 meta={**motion.meta, "cleanup": True}, scale=motion.scale)
    return out, report


def _plant_feet(local: np.ndarray, trans: np.ndarray, rest: np.ndarray, fps: float, scale: float,
                opts: CleanupOptions, report: CleanupReport) -> None:
    pos, glob = fk_np(local, trans, rest)
    contacts = foot_contacts(pos, fps, scale, opts)
    ramp = int(round(opts.blend_s * fps))
    off = _offsets(rest)
    for k, ((ankle, toe), chain) in enumerate(zip(FEET, LEGS)):
        floor_h = {j: opts.floor + FLOOR_CLEARANCE[j] * scale for j in (ankle, toe)}
        free = {j: pos[:, j].copy() for j in (ankle, toe)}
        lock = {j: free[j].copy() for j in (ankle, toe)}
        contacts[k] = _split_contacts(contacts[k], free[toe], opts.wander * scale, ramp)
        for a, b in _runs(contacts[k]):
            for j in (ankle, toe):
                p = np.median(free[j][a:b + 1], axis=0)
                p[2] = np.clip(p[2], floor_h[j], floor_h[j] + opts.lift_max)
                lock[j][max(0, a - ramp):b + ramp + 1] = p
        w = _weights(contacts[k], ramp)[:, None]
        tgt = {}
        for j in (ankle, toe):
            t = (1 - w) * free[j] + w * lock[j]
            t[:, 2] = np.maximum(t[:, 2], floor_h[j])  # out of the floor, in contact or not
            tgt[j] = t
        # out of the leg's reach (the pelvis a little high): the heel lifts, the toe stays
        hip = chain[0]
        reach = float(np.linalg.norm(off[chain[1]]) + np.linalg.norm(off[chain[2]])) - 1e-4
        arm = tgt[ankle] - tgt[toe]
        _, need = _reach_towards(tgt[toe], arm, pos[:, hip], pos[:, hip], reach)
        if (need > 0).any():  # lift slowly: the pelvis height jitters, a heel should not
            win = max(1, int(round(HEEL_HOLD_S * fps)))
            held = np.array([need[max(0, i - win):i + win + 1].max() for i in range(len(need))])
            lift = np.maximum(np.clip(_gauss(held, HEEL_EASE_S * fps), 0.0, 1.0), need)
            tgt[ankle] = tgt[toe] + np.linalg.norm(arm, axis=-1, keepdims=True) * _slerp_dir(
                _unit(arm), _unit(pos[:, hip] - tgt[toe]), lift)
        move = (w[:, 0] > 0) | (free[ankle][:, 2] < floor_h[ankle]) | (free[toe][:, 2] < floor_h[toe])
        report.foot_residual[k] = _solve_chain(local, glob, pos, chain, tgt[ankle], rest, move)
        # the ankle turns (swing, minimal rotation) so the toe base points at its target, and stays out
        # of the floor whatever the distance: the foot's pitch is chosen to put the toe at its height
        p2, g2 = fk_np(local, trans, rest)
        g_ankle = g2[:, ankle]
        foot_len = float(np.linalg.norm(off[toe]))
        d = _unit(tgt[toe] - p2[:, ankle])
        dz = np.maximum(d[:, 2], np.clip((floor_h[toe] - p2[:, ankle, 2]) / foot_len, -1.0, 1.0))
        horiz, hlen = d.copy(), None
        horiz[:, 2] = 0.0
        hlen = np.linalg.norm(horiz, axis=-1, keepdims=True)
        horiz = np.where(hlen > 1e-9, horiz / np.maximum(hlen, 1e-12), _unit(g_ankle @ off[toe] * [1, 1, 0] + [1e-9, 0, 0]))
        d = horiz * np.sqrt(np.clip(1 - dz ** 2, 0, 1))[:, None]
        d[:, 2] = dz
        toe_low = (p2[:, ankle] + foot_len * _unit(g_ankle @ off[toe]))[:, 2] < floor_h[toe]
        move = move | toe_low
        aim = rotation_between(g_ankle @ off[toe], d)
        g_new = np.where(move[:, None, None], aim @ g_ankle, g_ankle)
        local[:, ankle] = np.swapaxes(g2[:, skeleton.PARENTS[ankle]], -1, -2) @ g_new
        pos, glob = fk_np(local, trans, rest)
        report.contacts[k] = contacts[k]
        report.weights[k] = w[:, 0]


def cleanup_metrics(motion: Motion, contacts: np.ndarray | None = None, targets: np.ndarray | None = None,
                    floor: float = 0.0) -> dict[str, float]:
    """The numbers the animator checks (cm, cm/s): where the feet are against the floor, how still the
    feet are during ``contacts`` (2, N), how far head and wrists are from ``targets`` (N, 3, 4, 4).

    lowest_cm: the lowest sole height over the take; median_lowest_cm: the median over frames of the lower
    foot's sole height (0 = standing on the floor); below_cm: the deepest sole below the floor (0 if none);
    contact_speed_cm_s / contact_speed_mean_cm_s: the fastest / mean speed of an ankle or toe-base joint
    during its foot's contacts (the ankle moves when the heel lifts); contact_toe_speed_cm_s: the fastest
    toe base (the planted ball of the foot); head_cm / wrist_cm: the largest head / wrist distance from its
    target.
    """
    pos = fk_np(motion.local_rot.detach().cpu().double().numpy(), motion.trans.detach().cpu().double().numpy(),
                _rest(motion))[0]
    h = sole_height(pos, float(motion.scale), floor)
    low = h.min(axis=1)
    out = {"lowest_cm": float(low.min() * 100), "median_lowest_cm": float(np.median(low) * 100),
           "below_cm": float(max(0.0, -h.min()) * 100)}
    if contacts is not None and len(pos) > 1:
        speeds, toes = [], []
        for k, (ankle, toe) in enumerate(FEET):
            v = np.linalg.norm(np.diff(pos[:, [ankle, toe]], axis=0), axis=-1) * motion.fps
            both = contacts[k][1:] & contacts[k][:-1]
            speeds.append(v.max(axis=-1)[both])
            toes.append(v[both, 1])
        v = np.concatenate(speeds)
        out["contact_toe_speed_cm_s"] = float(np.concatenate(toes).max() * 100) if len(v) else 0.0
        out["contact_frames"] = float(sum(int(c.sum()) for c in contacts))
        out["contact_speed_cm_s"] = float(v.max() * 100) if len(v) else 0.0
        out["contact_speed_mean_cm_s"] = float(v.mean() * 100) if len(v) else 0.0
    if targets is not None:
        t = np.asarray(targets)
        out["head_cm"] = float(np.linalg.norm(pos[:, skeleton.HEAD] - t[:, 0, :3, 3], axis=-1).max() * 100)
        out["wrist_cm"] = float(max(np.linalg.norm(pos[:, w] - t[:, 1 + k, :3, 3], axis=-1).max()
                                    for k, w in enumerate((20, 21))) * 100)
        out["wrist_mean_cm"] = float(np.mean([np.linalg.norm(pos[:, w] - t[:, 1 + k, :3, 3], axis=-1).mean()
                                              for k, w in enumerate((20, 21))]) * 100)
    return out
