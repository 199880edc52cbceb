"""SMPL motion -> any humanoid armature (the animator's own character): per-frame bone rotations + root motion.

The reverse of model/mocap/retarget.py (any BVH skeleton -> SMPL), working from plain arrays so it runs
without Blender: the armature is a `TargetRig` (bone names, parents, Blender's rest matrices
``bone.matrix_local`` in armature space, bone lengths, the object's world matrix), the mapping is
{SMPL joint index: bone index} (model/mocap/target_map.py detects and checks it).

Method (global bone directions matched, twist carried from the SMPL joint, target rest pose respected):

1. World: Blender's Z-up metres. The SMPL motion's forward kinematics gives joint positions p_j(t) and
   global rotations G_j(t); at the SMPL rest pose every G_j is R0 = Y_UP_TO_Z_UP (the root turn). The
   target performs at its object's location: target world = object location + k * SMPL world, with
   k = target leg / SMPL leg (thigh + shin, mapped bone heads), so strides and hip height fit its legs
   (``scale_root=False``: k = 1). The object's rotation and (uniform) scale are compensated.
2. Each mapped bone j (SMPL joint s) gets the world orientation
       D_j(t) = W_j(t) @ G_s(t) @ R0^T @ S_j @ B_j
   with B_j the bone's rest frame in the world and S_j a constant *rest swing*, built down the SMPL tree:
   S_j = swing(S_a u_j -> v_j) @ S_a (a the nearest mapped SMPL ancestor, u_j the target's rest direction,
   v_j SMPL's; swing: a turn about the body's forward axis, then the least rotation left, `rest_swing`). So the target's own rest pose
   (A-pose or T-pose, any bone roll) is bent joint by joint, each joint as little as it takes, until every
   bone points like SMPL's rest bone: an A-pose arm comes up about the shoulder as a whole and its forearm
   and hand need no turn of their own. From there every bone turns exactly as its SMPL joint does (twist
   included); the bone roll cancels out (it is inside B_j and nowhere else).
   - u_j, v_j: the chord from the bone's head to the head of the next mapped bone down its SMPL chain
     (thigh -> knee bone, ...), on the target and on SMPL. Only bones that *carry* the chain count as
     the next one: a descendant of j that is also an ancestor of the chain's last mapped bone (Rigify's
     tweak_spine.001 rotates a side bone, not the chest, so the pelvis chord goes to the chest bone).
     Leaves (head, hands, toes, or a bone whose chain has no carrying mapped bone) use the bone's own
     axis (head -> tail) against SMPL's neutral axis (head: up; hands: along the forearm; toes: forward;
     others: towards their SMPL child).
   - the pelvis instead matches a frame: S_0 turns the target's rest (hip axis, vertical) onto SMPL's
     (a turn about the vertical, so the target's own pelvis tilt is kept).
   - W_j(t): the smallest per-frame swing putting the chord on SMPL's chord p_s'(t) - p_s(t). It is the
     identity when the next mapped bone is the SMPL child itself; it folds the motion of skipped SMPL
     joints (e.g. no spine2 bone, or Rigify's lower spine that is one FK block) into the bone above.
3. Unmapped bones keep their rest pose relative to their parent (identity pose; the ones between mapped
   bones, "carriers" such as an extra spine or neck segment, get identity keys so the take is complete).
   Fingers, twist bones that hang off a limb, face bones etc. get no keys at all.
4. Root motion: the target's hip midpoint follows k * SMPL's hip midpoint; the location keys go on the
   pelvis bone (or its nearest unconnected ancestor when it is connected).
5. Blender's pose rule P_j = P_parent @ Rest_parent^-1 @ Rest_j @ Basis_j turns the world poses into
   basis rotations (`RigMotion.rotations`, wxyz, sign-continuous over time). For rigs whose controls are
   moved by constraints (Rigify), the add-on solves the bases against Blender's evaluated parents level by
   level instead (`RigMotion.pose`, `RigMotion.levels`); the world poses asked for are the same.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..body import skeleton
from ..errors import JointMapError, OptionError
from ..geom.frames import Y_UP_TO_Z_UP
from ..geom.rotations_np import matrix_to_euler, matrix_to_quat, quat_to_matrix, rotation_between

SMPL = skeleton.JOINT_NAMES
PARENTS = skeleton.PARENTS
R0 = Y_UP_TO_Z_UP
UP = np.array([0.0, 0.0, 1.0])
FWD = np.array([0.0, -1.0, 0.0])  # where a body in the SMPL rest pose faces
# the SMPL child whose direction defines each joint's bone (model.mocap.retarget.MAIN_CHILD)
MAIN_CHILD = {3: 6, 6: 9, 9: 12, 12: 15, 1: 4, 2: 5, 4: 7, 5: 8, 7: 10, 8: 11,
              13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21}
SPINE_CHAIN = (3, 6, 9, 12, 15)
LEGS = ((1, 4, 7), (2, 5, 8))
# SMPL depth of each joint: the order Blender-evaluated solves go in (parents before children)
_d = [0] * len(PARENTS)
for _j in range(1, len(PARENTS)):
    _d[_j] = _d[PARENTS[_j]] + 1
DEPTH = tuple(_d)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _frame(p: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Orthonormal frame (..., 3, 3), columns (p, s orthogonalised, p x s)."""
    x = _unit(p)
    z = _unit(np.cross(x, s))
    return np.stack([x, np.cross(z, x), z], -1)


# ----------------------------------------------------------------------------------------------
# the armature

@dataclass(frozen=True)
class TargetRig:
    """An armature's rest data, as Blender has it (armature space unless named otherwise).

    rest: (M, 4, 4) bone.matrix_local (columns: bone X, Y (head -> tail), Z; translation = head).
    lengths: (M,) bone lengths (tail = head + Y * length). world: (4, 4) the object's matrix_world.
    connected: bone.use_connect (a connected bone cannot move away from its parent's tail).
    """

    name: str
    bones: tuple[str, ...]
    parents: tuple[int, ...]
    rest: np.ndarray
    lengths: np.ndarray
    world: np.ndarray = field(default_factory=lambda: np.eye(4))
    connected: tuple[bool, ...] | None = None

    def __post_init__(self) -> None:
        m = len(self.bones)
        rest = np.asarray(self.rest, dtype=np.float64)
        if rest.shape != (m, 4, 4) or len(self.parents) != m or np.shape(self.lengths) != (m,):
            raise OptionError(f"{self.name}: rig arrays disagree: {m} bones, rest {rest.shape}, "
                              f"{len(self.parents)} parents, lengths {np.shape(self.lengths)}")
        if any(not -1 <= p < m or p == i for i, p in enumerate(self.parents)):
            raise OptionError(f"{self.name}: bad parent index in {self.parents}")
        for i in range(m):  # no cycles
            seen, p = 0, self.parents[i]
            while p >= 0:
                seen += 1
                if seen > m:
                    raise OptionError(f"{self.name}: the bone hierarchy has a cycle at {self.bones[i]!r}")
                p = self.parents[p]
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "lengths", np.asarray(self.lengths, dtype=np.float64))
        object.__setattr__(self, "world", np.asarray(self.world, dtype=np.float64).reshape(4, 4))
        if self.connected is None:
            object.__setattr__(self, "connected", (False,) * m)

    @classmethod
    def from_bones(cls, name: str, bones, parents, heads, tails, z_axes, world=None, connected=None) -> "TargetRig":
        """A rig from bone heads/tails and the direction each bone's Z axis should face (Blender's
        ``edit_bone.align_roll``): the same rest matrices Blender builds from those edit bones."""
        heads = np.asarray(heads, dtype=np.float64)
        tails = np.asarray(tails, dtype=np.float64)
        y = tails - heads
        lengths = np.linalg.norm(y, axis=-1)
        y = _unit(y)
        z = np.asarray(z_axes, dtype=np.float64)
        z = _unit(z - np.sum(z * y, -1, keepdims=True) * y)
        x = np.cross(y, z)
        rest = np.zeros((len(heads), 4, 4))
        rest[:, :3, 0], rest[:, :3, 1], rest[:, :3, 2], rest[:, :3, 3] = x, y, z, heads
        rest[:, 3, 3] = 1.0
        return cls(name, tuple(bones), tuple(parents), rest, lengths,
                   np.eye(4) if world is None else np.asarray(world, dtype=np.float64), None if connected is None else tuple(connected))

    # --- derived geometry

    def index(self, bone: str) -> int:
        return self.bones.index(bone)

    def world_parts(self) -> tuple[np.ndarray, float, np.ndarray]:
        """(rotation (3, 3), uniform scale, translation (3,)) of the object's world matrix."""
        m = self.world[:3, :3]
        det = np.linalg.det(m)
        if not det > 1e-12:
            raise OptionError(f"{self.name}: the armature object's scale is zero or negative")
        s = float(np.cbrt(det))
        r = m / s
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-4:
            raise OptionError(f"{self.name}: the armature object has a non-uniform scale or shear; "
                              "apply it (Ctrl+A > Scale) before retargeting")
        return r, s, self.world[:3, 3].copy()

    def heads_world(self) -> np.ndarray:
        return self.rest[:, :3, 3] @ self.world[:3, :3].T + self.world[:3, 3]

    def tails_world(self) -> np.ndarray:
        tails = self.rest[:, :3, 3] + self.rest[:, :3, 1] * self.lengths[:, None]
        return tails @ self.world[:3, :3].T + self.world[:3, 3]

    def frames_world(self) -> np.ndarray:
        """(M, 3, 3) rest bone frames in the world (object rotation applied, scale removed)."""
        r, _, _ = self.world_parts()
        return r @ self.rest[:, :3, :3]

    def children(self) -> list[list[int]]:
        out = [[] for _ in self.bones]
        for i, p in enumerate(self.parents):
            if p >= 0:
                out[p].append(i)
        return out

    def ancestors(self, i: int) -> list[int]:
        """Parent, grandparent, ... of bone i (nearest first)."""
        out, p = [], self.parents[i]
        while p >= 0:
            out.append(p)
            p = self.parents[p]
        return out

    def is_below(self, i: int, a: int) -> bool:
        """Bone i is a (strict) descendant of bone a."""
        return a in self.ancestors(i)

    def order(self) -> list[int]:
        """Bone indices with every parent before its children."""
        depth = [len(self.ancestors(i)) for i in range(len(self.bones))]
        return sorted(range(len(self.bones)), key=lambda i: (depth[i], i))


# ----------------------------------------------------------------------------------------------
# SMPL side

def smpl_fk(local_rot: np.ndarray, trans: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """numpy twin of model.body.skeleton.forward_kinematics: (N, 22, 3) positions, (N, 22, 3, 3) rotations."""
    lr = np.asarray(local_rot, dtype=np.float64)
    tr = np.asarray(trans, dtype=np.float64)
    rest = np.asarray(rest, dtype=np.float64)
    n = lr.shape[0]
    g = np.empty_like(lr)
    p = np.empty((n, len(SMPL), 3))
    g[:, 0] = lr[:, 0]
    p[:, 0] = rest[0] + tr
    for j in range(1, len(SMPL)):
        a = PARENTS[j]
        g[:, j] = g[:, a] @ lr[:, j]
        p[:, j] = p[:, a] + g[:, a] @ (rest[j] - rest[a])
    return p, g


def smpl_leg_length(rest: np.ndarray) -> float:
    rest = np.asarray(rest, dtype=np.float64)
    return sum(float(np.linalg.norm(rest[k] - rest[h]) + np.linalg.norm(rest[a] - rest[k])) for h, k, a in LEGS) / 2


def smpl_bone_axes(rest: np.ndarray) -> np.ndarray:
    """(22, 3) each SMPL bone's direction in the Z-up rest world, as the add-on's SMPL armature has it
    (model.convert.rig_layout: to the child joint; head up; hands along the forearm; toes forward)."""
    rest = np.asarray(rest, dtype=np.float64)
    out = np.empty((len(SMPL), 3))
    for j in range(len(SMPL)):
        if j in MAIN_CHILD:
            out[j] = R0 @ (rest[MAIN_CHILD[j]] - rest[j])
        elif j == 15:
            out[j] = UP
        elif j in (10, 11):
            out[j] = (0.0, -1.0, 0.0)
        elif j in (20, 21):
            out[j] = R0 @ (rest[j] - rest[PARENTS[j]])
        else:  # pelvis: up the spine
            out[j] = R0 @ (rest[3] - rest[0])
    return _unit(out)


# ----------------------------------------------------------------------------------------------
# the transfer

@dataclass
class RigMotion:
    """A take on a target rig: what the add-on keys.

    keyed: bones that get rotation keys, parents first (mapped bones and carriers).
    rotations: (N, K, 4) wxyz basis quaternions of the keyed bones under Blender's plain parenting.
    root_bone / root_location: the bone that gets location keys and its basis location (N, 3).
    pose: (N, K, 4, 4) armature-space pose matrices asked for (mapped bones: rotation and head; carriers:
      what plain parenting gives); world_pose the same in the world.
    levels: keyed bone -> solve order for constraint rigs (its SMPL joint's depth; carriers -1).
    """

    rig: TargetRig
    mapping: dict[int, int]
    keyed: tuple[int, ...]
    carriers: tuple[int, ...]
    rotations: np.ndarray
    root_bone: int
    root_location: np.ndarray
    pose: np.ndarray
    world_pose: np.ndarray
    levels: dict[int, int]
    scale: float
    fps: float
    chords: dict[int, int | None]      # SMPL joint -> the SMPL joint its direction points at (None: leaf axis)
    smpl_positions: np.ndarray         # (N, 22, 3) SMPL joints in the target's world (scaled, placed)
    smpl_rotations: np.ndarray         # (N, 22, 3, 3) SMPL global rotations

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    def slot(self, bone: int) -> int:
        return self.keyed.index(bone)


def chain_targets(rig: TargetRig, mapping: dict[int, int]) -> dict[int, int | None]:
    """SMPL joint -> the SMPL joint whose bone head its chord points at (None: the bone's own axis).

    The next mapped joint down the SMPL chain whose bone carries the rest of the chain: a descendant of
    this bone and an ancestor-or-self of the chain's last mapped bone.
    """
    out: dict[int, int | None] = {}
    for s, b in mapping.items():
        chain = list(SPINE_CHAIN) if s == 0 else []
        k = MAIN_CHILD.get(s)
        while s != 0 and k is not None:
            chain.append(k)
            k = MAIN_CHILD.get(k)
        chain = [c for c in chain if c in mapping]
        out[s] = None
        if not chain:
            continue
        end = mapping[chain[-1]]
        for c in chain:
            bc = mapping[c]
            if rig.is_below(bc, b) and (bc == end or rig.is_below(end, bc)):
                out[s] = c
                break
    return out


def leg_length(rig: TargetRig, mapping: dict[int, int]) -> float:
    heads = rig.heads_world()
    sides = [(h, k, a) for h, k, a in LEGS if all(x in mapping for x in (h, k, a))]
    if not sides:
        raise JointMapError(f"{rig.name}: hips, knees and ankles must be mapped to measure the legs")
    return sum(float(np.linalg.norm(heads[mapping[k]] - heads[mapping[h]]) +
                     np.linalg.norm(heads[mapping[a]] - heads[mapping[k]])) for h, k, a in sides) / len(sides)


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip signs along time (axis 0) so consecutive quaternions have a non-negative dot product."""
    q = np.array(q, dtype=np.float64, copy=True)
    if q.shape[0] < 2:
        return q
    dots = np.sum(q[1:] * q[:-1], -1)
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
    q[1:] *= flips[..., None]
    return q


def retarget_to_rig(local_rot, trans, rest, rig: TargetRig, mapping: dict[int, int], *, fps: float = 60.0,
                    scale_root: bool = True) -> RigMotion:
    """SMPL motion (local rotations (N, 22, 3, 3), trans (N, 3), rest joints (22, 3) in SMPL axes) -> the rig.

    mapping: {SMPL joint index: bone index}, already checked (model.mocap.target_map.resolve_target_map).
    """
    local_rot = _orthonormal(np.asarray(local_rot, dtype=np.float64))  # float32 input: exact rotations again
    rest = np.asarray(rest, dtype=np.float64).reshape(len(SMPL), 3)
    if 0 not in mapping:
        raise JointMapError(f"{rig.name}: the pelvis must be mapped")
    n = local_rot.shape[0]
    r_w, s_w, t_w = rig.world_parts()
    heads = rig.heads_world()
    frames = rig.frames_world()
    k = leg_length(rig, mapping) / smpl_leg_length(rest) if scale_root else 1.0

    pos, glob = smpl_fk(local_rot, trans, rest)
    pos = k * pos + t_w                                   # SMPL in the target's world
    rest_w = (rest @ R0.T) * k                            # SMPL rest joints, Z-up, scaled (differences only)
    axes = smpl_bone_axes(rest)
    chords = chain_targets(rig, mapping)

    # rest swings, down the SMPL tree: each joint first turns with its nearest mapped ancestor's swing,
    # then adds the least swing that points its bone like SMPL's (an A-pose arm comes up about the
    # shoulder as a whole: its forearm and hand keep the upper arm's turn and need none of their own)
    swing: dict[int, np.ndarray] = {}
    world_rot: dict[int, np.ndarray] = {}
    for s in sorted(mapping):
        b = mapping[s]
        g = glob[:, s] @ R0.T                             # SMPL rest world -> posed world
        c = chords[s]
        if s == 0:
            if 1 in mapping and 2 in mapping:
                a_t = heads[mapping[1]] - heads[mapping[2]]
                a_0 = rest_w[1] - rest_w[2]
                swing[0] = _frame(a_0, UP) @ _frame(a_t, UP).T
            else:
                swing[0] = np.eye(3)
            d = g @ (swing[0] @ frames[b])
            if c is not None:  # fold skipped spine joints into the pelvis
                v0 = rest_w[c] - rest_w[0]
                d = rotation_between(g @ v0, pos[:, c] - pos[:, 0]) @ d
        else:
            a = PARENTS[s]
            while a >= 0 and a not in swing:
                a = PARENTS[a]
            base = swing[a] if a >= 0 else np.eye(3)
            if c is not None:
                u = heads[mapping[c]] - heads[b]
                v = rest_w[c] - rest_w[s]
            else:
                u = frames[b][:, 1]
                v = axes[s]
            swing[s] = rest_swing(base @ u, v) @ base
            d = g @ (swing[s] @ frames[b])
            if c is not None and c != MAIN_CHILD.get(s):
                d = rotation_between(g @ v, pos[:, c] - pos[:, s]) @ d
        world_rot[b] = d

    # plain parenting: carriers (unmapped ancestors of mapped bones) keep their rest pose
    mapped_bones = set(mapping.values())
    carriers = set()
    for b in mapped_bones:
        for a in rig.ancestors(b):
            if a not in mapped_bones:
                carriers.add(a)
    pelvis = mapping[0]
    above = set(rig.ancestors(pelvis))
    carriers -= above                                    # the pelvis's own ancestors stay at rest, unkeyed
    root_bone = pelvis
    while rig.connected[root_bone] and rig.parents[root_bone] >= 0:
        root_bone = rig.parents[root_bone]
    if root_bone != pelvis:
        carriers.add(root_bone)
        above.discard(root_bone)

    # world poses in hierarchy order (N, 4, 4 per bone)
    rest_arm = rig.rest
    wpose: dict[int, np.ndarray] = {}
    hip_mid_rest = 0.5 * (heads[mapping[1]] + heads[mapping[2]]) if (1 in mapping and 2 in mapping) else heads[pelvis]
    hip_mid = 0.5 * (pos[:, 1] + pos[:, 2]) if (1 in mapping and 2 in mapping) else pos[:, 0]
    rest_world = np.broadcast_to(np.eye(4), (len(rig.bones), 4, 4)).copy()
    rest_world[:, :3, :3] = frames
    rest_world[:, :3, 3] = heads

    def rest_rel(b: int, p: int) -> np.ndarray:          # child rest in the parent's rest frame (world units)
        return np.linalg.inv(rest_world[p]) @ rest_world[b]

    for b in rig.order():
        if b not in mapped_bones and b not in carriers and b != root_bone:
            continue
        p = rig.parents[b]
        parent = wpose.get(p) if p >= 0 else None
        if parent is None and p >= 0:
            parent = np.broadcast_to(rest_world[p], (n, 4, 4))  # an ancestor that stays at rest
        if b == pelvis:
            m = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
            m[:, :3, :3] = world_rot[b]
            m[:, :3, 3] = hip_mid - world_rot[b] @ (frames[b].T @ (hip_mid_rest - heads[b]))
        elif parent is None:
            m = np.broadcast_to(rest_world[b], (n, 4, 4)).copy()
        else:
            m = parent @ rest_rel(b, p)
            if b in world_rot:
                m = m.copy()
                m[:, :3, :3] = world_rot[b]
        wpose[b] = m
    if root_bone != pelvis:
        # the root-motion bone only translates: the pelvis head goes where it should, rotations stay
        want = wpose[pelvis][:, :3, 3]
        delta = want - (wpose[root_bone] @ rest_rel(pelvis, root_bone))[:, :3, 3]
        wpose[root_bone] = wpose[root_bone].copy()
        wpose[root_bone][:, :3, 3] += delta
        # re-derive the chain below it with the moved ancestor
        for b in rig.order():
            if b == root_bone or b not in wpose or not rig.is_below(b, root_bone):
                continue
            p = rig.parents[b]
            m = wpose[p] @ rest_rel(b, p)
            if b in world_rot:
                m[:, :3, :3] = world_rot[b]
            if b == pelvis:
                m[:, :3, 3] = want
            wpose[b] = m

    keyed = tuple(b for b in rig.order() if b in wpose and b not in above)
    # armature space: A = W^-1 (world pose) with the scale taken out of the rotation
    w_inv = np.linalg.inv(rig.world)
    apose = np.empty((n, len(keyed), 4, 4))
    for i, b in enumerate(keyed):
        m = wpose[b]
        apose[:, i] = np.broadcast_to(np.eye(4), (n, 4, 4))
        apose[:, i, :3, :3] = r_w.T @ m[:, :3, :3]
        apose[:, i, :3, 3] = (m[:, :3, 3] @ w_inv[:3, :3].T) + w_inv[:3, 3]

    # basis under plain parenting: Basis = (P_parent Rest_parent^-1 Rest_j)^-1 P_j
    slot = {b: i for i, b in enumerate(keyed)}
    quats = np.empty((n, len(keyed), 4))
    root_loc = np.zeros((n, 3))
    for i, b in enumerate(keyed):
        p = rig.parents[b]
        if p < 0:
            base = np.broadcast_to(rest_arm[b], (n, 4, 4))
        else:
            pp = apose[:, slot[p]] if p in slot else np.broadcast_to(rest_arm[p], (n, 4, 4))
            base = pp @ (np.linalg.inv(rest_arm[p]) @ rest_arm[b])
        basis = np.linalg.inv(base) @ apose[:, i]
        quats[:, i] = continuous_quaternions(matrix_to_quat(_orthonormal(basis[:, :3, :3])))
        if b == root_bone:
            root_loc = basis[:, :3, 3]

    levels = {}
    for s, b in mapping.items():
        levels[b] = DEPTH[s]
    for b in keyed:
        levels.setdefault(b, -1)
    return RigMotion(rig=rig, mapping=dict(mapping), keyed=keyed, carriers=tuple(b for b in keyed if b not in mapped_bones),
                     rotations=quats, root_bone=root_bone, root_location=root_loc, pose=apose,
                     world_pose=np.stack([wpose[b] for b in keyed], 1), levels=levels, scale=k, fps=float(fps),
                     chords=chords, smpl_positions=pos, smpl_rotations=glob)


def rest_swing(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The rotation taking rest direction u onto v: first about the body's forward axis (how an A-pose
    lowers the arms and a wide stance spreads the legs), then the least swing left. Bones along the
    forward axis (feet) take the least swing alone."""
    u, v = _unit(np.asarray(u, dtype=np.float64)), _unit(np.asarray(v, dtype=np.float64))
    pu, pv = u - np.dot(u, FWD) * FWD, v - np.dot(v, FWD) * FWD
    if np.linalg.norm(pu) < 0.3 or np.linalg.norm(pv) < 0.3:
        return rotation_between(u, v)
    first = rotation_between(pu, pv)          # both are perpendicular to FWD: a turn about it
    return rotation_between(first @ u, v) @ first


def _orthonormal(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    d = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    u[..., :, -1] *= d[..., None]
    return u @ vt


# ----------------------------------------------------------------------------------------------
# evaluating a rig (plain parenting), for checks without Blender

def pose_rig(rig: TargetRig, rotations: dict[int, np.ndarray], locations: dict[int, np.ndarray] | None = None,
             n: int | None = None) -> np.ndarray:
    """Blender's pose rule with plain parenting: basis rotations {bone: (N, 4) wxyz}, locations
    {bone: (N, 3)} -> (N, M, 4, 4) world pose matrices (the object's world matrix applied, scale kept)."""
    locations = locations or {}
    if n is None:
        n = next(iter(rotations.values())).shape[0] if rotations else 1
    m = len(rig.bones)
    arm = np.empty((n, m, 4, 4))
    for b in rig.order():
        basis = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        if b in rotations:
            basis[:, :3, :3] = quat_to_matrix(rotations[b])
        if b in locations:
            basis[:, :3, 3] = locations[b]
        p = rig.parents[b]
        if p < 0:
            arm[:, b] = rig.rest[b] @ basis
        else:
            arm[:, b] = arm[:, p] @ (np.linalg.inv(rig.rest[p]) @ rig.rest[b]) @ basis
    return rig.world @ arm


def bone_frames(world_pose: np.ndarray) -> np.ndarray:
    """(…, 3, 3) orthonormal bone frames from world pose matrices (object scale removed)."""
    return _unit(np.swapaxes(world_pose[..., :3, :3], -1, -2)).swapaxes(-1, -2)


# ----------------------------------------------------------------------------------------------
# rotation channels in the bone's own rotation mode

ROTATION_MODES = ("QUATERNION", "XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX", "AXIS_ANGLE")


def rotation_channels(quat: np.ndarray, mode: str) -> tuple[str, np.ndarray]:
    """(N, 4) wxyz basis quaternions -> (pose-bone property, values (N, k)) in a bone's rotation mode.

    QUATERNION: rotation_quaternion (sign-continuous). Euler orders: rotation_euler in radians, made
    continuous over time (each frame takes the equivalent angle triple closest to the previous one).
    AXIS_ANGLE: rotation_axis_angle (angle, x, y, z).
    """
    q = continuous_quaternions(np.asarray(quat, dtype=np.float64))
    if mode == "QUATERNION":
        return "rotation_quaternion", q
    if mode == "AXIS_ANGLE":
        q = np.where(q[:, :1] < 0, -q, q)
        angle = 2.0 * np.arctan2(np.linalg.norm(q[:, 1:], axis=-1), q[:, 0])
        axis = q[:, 1:] / np.maximum(np.linalg.norm(q[:, 1:], axis=-1, keepdims=True), 1e-12)
        axis[np.linalg.norm(q[:, 1:], axis=-1) < 1e-12] = (0.0, 1.0, 0.0)
        return "rotation_axis_angle", np.concatenate([angle[:, None], axis], -1)
    if mode not in ROTATION_MODES:
        raise OptionError(f"unknown rotation mode {mode!r} (one of {', '.join(ROTATION_MODES)})")
    # Blender's order 'XZY' applies X first, then Z, then Y: R = Ry Rz Rx, i.e. rotations_np order "YZX";
    # rotation_euler holds the angles by axis (x, y, z) whatever the order
    ang_np = np.deg2rad(matrix_to_euler(quat_to_matrix(q), mode[::-1]))
    ang = np.empty_like(ang_np)
    for c, axis in enumerate(mode[::-1]):
        ang[:, "XYZ".index(axis)] = ang_np[:, c]
    return "rotation_euler", continuous_euler(ang, mode)


def continuous_euler(ang: np.ndarray, mode: str) -> np.ndarray:
    """(N, 3) Blender Euler angles (radians, order ``mode``) made continuous over time."""
    out = np.array(ang, dtype=np.float64, copy=True)
    order = ["XYZ".index(a) for a in mode]        # axis applied first, second, third
    for t in range(1, len(out)):
        prev = out[t - 1]
        a = out[t].copy()
        alt = a.copy()                            # the other triple of the same rotation
        alt[order[0]] += np.pi
        alt[order[1]] = np.pi - alt[order[1]]
        alt[order[2]] += np.pi
        best = None
        for cand in (a, alt):
            c = cand + 2 * np.pi * np.round((prev - cand) / (2 * np.pi))
            if best is None or np.abs(c - prev).sum() < np.abs(best - prev).sum():
                best = c
        out[t] = best
    return out
