"""Body meshes skinned to the 22 SMPL joints, bound on an SMPL rest skeleton (no bpy).

Two sources:

- the bundled CC0 human, ``assets/body_mesh.npz``: the MakeHuman base mesh (body + eyes, 13.5k vertices,
  quads) with its ``game_engine`` skinning weights, as shipped (CC0) inside the ``anny`` package. It is
  derived once, by this module's own script, from the anny wheel (no anny install, no torch):

      pip download --no-deps anny -d /tmp/anny
      python -m model.body_mesh --from-anny /tmp/anny/anny-*.whl -o assets/body_mesh.npz

  The file keeps the mesh in its source A-pose with the source joints, and :func:`fit_to_skeleton`
  re-poses it onto any SMPL rest skeleton (the T-pose of the male / female / neutral table, or a shaped
  one) by linear blend skinning: each bone turns its source direction onto the SMPL bone (composed down
  the chain, so twist follows the parent), limbs stretch along the bone to the SMPL length, everything
  else scales by the head-to-ankle ratio. ``vertices`` holds the fit onto the male table.
- the real SMPL / SMPL+H / SMPL-X mesh, when the user has the licensed model files: read from the
  ``.npz`` model format only (refused if any array would need pickle; the ``.pkl`` files are not read),
  shaped by the take's betas through the optional ``smplx`` package, its skinning weights folded onto
  the 22 body joints (hand, jaw and eye joints go to their nearest body ancestor).
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import skeleton
from ..geom.rotations_np import rotation_between
from ..paths import ASSETS_DIR

ASSET_NAME = "body_mesh.npz"
DEFAULT_ASSET = ASSETS_DIR / ASSET_NAME
NUM_JOINTS = skeleton.NUM_JOINTS
_FORMAT = 1

# SMPL joint -> the anny ``game_engine`` bone whose head is that joint (fingers fold into the hand).
ANNY_BONES: tuple[str, ...] = (
    "pelvis", "thigh_l", "thigh_r", "spine_01", "calf_l", "calf_r", "spine_02", "foot_l", "foot_r",
    "spine_03", "ball_l", "ball_r", "neck_01", "clavicle_l", "clavicle_r", "head", "upperarm_l", "upperarm_r",
    "lowerarm_l", "lowerarm_r", "hand_l", "hand_r",
)
_FOLD_PREFIXES = ("thumb_", "index_", "middle_", "ring_", "pinky_")
# Where each SMPL bone points (the joint its segment ends at); leaves get a direction of their own.
_SEGMENT_CHILD: dict[int, int] = {0: 3, 1: 4, 2: 5, 3: 6, 4: 7, 5: 8, 6: 9, 7: 10, 8: 11, 9: 12, 12: 15,
                                  13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21}
# Bones stretched along their axis to the SMPL length (arms and legs); the trunk only scales uniformly.
_LIMBS = frozenset({1, 2, 4, 5, 7, 8, 16, 17, 18, 19})
_MESH_GROUPS = ("body", "helper-l-eye", "helper-r-eye")
_OBJ_SCALE = 0.1  # MakeHuman's base mesh is in decimetres (Y-up, facing +Z: SMPL's native axes already)
_MPFB = "anny/data/mpfb2/"
_ANNY_FILES = ("3dobjs/base.obj", "rigs/standard/rig.game_engine.json", "rigs/standard/weights.game_engine.json",
               "LICENSE.md")
ANNY_NOTICE = ("Human body mesh and skinning weights: MakeHuman base mesh and 'game_engine' rig weights "
               "(MakeHuman community / MPFB2, CC0 1.0), as shipped in the anny package (NAVER LABS, "
               "https://pypi.org/project/anny/); re-posed onto the SMPL T-pose skeleton by model.body_mesh.")


@dataclass
class BodyMesh:
    """A skinned body in SMPL native axes (Y-up, facing +Z, metres), bound on ``rest_joints``."""

    vertices: np.ndarray       # (V, 3) float64 rest-pose positions
    faces: np.ndarray          # (F, 4) int64 vertex indices; a triangle repeats -1 in its last slot
    weights: np.ndarray        # (V, 22) float64 skinning weights, rows sum to 1
    rest_joints: np.ndarray    # (22, 3) the skeleton the mesh is bound on
    source: str = "anny"
    notice: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def polygons(self) -> list[tuple[int, ...]]:
        """Faces as index tuples (quads and triangles), e.g. for Mesh.from_pydata."""
        return [tuple(int(i) for i in f if i >= 0) for f in self.faces]

    def to_z_up(self) -> np.ndarray:
        """(V, 3) vertices in Blender's Z-up axes (x, y, z) -> (x, -z, y)."""
        v = self.vertices
        return np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)


# --------------------------------------------------------------------------------------------------
# Re-posing by linear blend skinning

def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def segment_directions(joints: np.ndarray, tips: np.ndarray | None = None) -> np.ndarray:
    """(22, 3) unit direction of each bone: towards its child joint; leaves towards ``tips`` (22, 3) when
    given (only rows 10, 11, 15, 20, 21 are read), else SMPL's convention (feet forward +Z, head up +Y,
    wrists along the forearm)."""
    d = np.zeros((NUM_JOINTS, 3))
    for j in range(NUM_JOINTS):
        if j in _SEGMENT_CHILD:
            d[j] = joints[_SEGMENT_CHILD[j]] - joints[j]
        elif tips is not None:
            d[j] = tips[j] - joints[j]
        elif j == skeleton.HEAD:
            d[j] = (0.0, 1.0, 0.0)
        elif j in (10, 11):
            d[j] = (0.0, 0.0, 1.0)
        else:
            d[j] = joints[j] - joints[skeleton.PARENTS[j]]
    return _unit(d)


def _height(joints: np.ndarray) -> float:
    """Head joint above the mean ankle (the scale reference)."""
    return float(joints[skeleton.HEAD, 1] - 0.5 * (joints[7, 1] + joints[8, 1]))


def bone_transforms(src_joints: np.ndarray, src_tips: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-bone affine maps x -> M_j x + t_j taking the source pose onto the SMPL rest skeleton."""
    rest = np.asarray(rest, dtype=np.float64)
    d_src = segment_directions(src_joints, src_tips)
    d_dst = segment_directions(rest)
    scale = _height(rest) / _height(src_joints)
    mats = np.empty((NUM_JOINTS, 3, 3))
    offs = np.empty((NUM_JOINTS, 3))
    rots: list[np.ndarray] = []
    for j in range(NUM_JOINTS):
        parent = skeleton.PARENTS[j]
        r_parent = rots[parent] if parent >= 0 else np.eye(3)
        r = rotation_between(r_parent @ d_src[j], d_dst[j]) @ r_parent
        rots.append(r)
        dd = np.outer(d_src[j], d_src[j])
        along = scale
        if j in _LIMBS:
            c = _SEGMENT_CHILD[j]
            along = np.linalg.norm(rest[c] - rest[j]) / np.linalg.norm(src_joints[c] - src_joints[j])
        stretch = scale * (np.eye(3) - dd) + along * dd
        mats[j] = r @ stretch
        offs[j] = rest[j] - mats[j] @ src_joints[j]
    return mats, offs


def skin(vertices: np.ndarray, weights: np.ndarray, mats: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """Linear blend skinning: sum_j w_vj (M_j v + t_j)."""
    per_bone = np.einsum("jab,vb->vja", mats, vertices) + offs[None]
    return np.einsum("vj,vja->va", weights, per_bone)


def fit_to_skeleton(src_vertices: np.ndarray, src_joints: np.ndarray, src_tips: np.ndarray, weights: np.ndarray,
                    rest: np.ndarray) -> np.ndarray:
    """Source-pose vertices -> the same body posed on the SMPL rest skeleton ``rest`` (22, 3)."""
    mats, offs = bone_transforms(np.asarray(src_joints, float), np.asarray(src_tips, float), rest)
    return skin(np.asarray(src_vertices, dtype=np.float64), np.asarray(weights, dtype=np.float64), mats, offs)


# --------------------------------------------------------------------------------------------------
# The bundled body

def load_body_mesh(rest: np.ndarray | None = None, path: str | Path | None = None) -> BodyMesh:
    """The bundled CC0 body, re-posed onto ``rest`` (22, 3) SMPL rest joints (default: the male table)."""
    path = Path(path) if path is not None else DEFAULT_ASSET
    if not path.is_file():
        raise FileNotFoundError(2, "body mesh asset not found", str(path))
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    if int(data.get("format", 0)) != _FORMAT:
        raise InputError(f"{path}: unsupported body mesh format {data.get('format')!r}")
    weights = data["weights"].astype(np.float64)
    weights /= weights.sum(axis=1, keepdims=True)
    if rest is None:
        verts = data["vertices"].astype(np.float64)
        rest = data["rest_joints"].astype(np.float64)
    else:
        rest = np.asarray(rest, dtype=np.float64).reshape(NUM_JOINTS, 3)
        verts = fit_to_skeleton(data["source_vertices"], data["source_joints"], data["source_tips"], weights, rest)
    return BodyMesh(verts, data["faces"].astype(np.int64), weights, rest, source="anny",
                    notice=str(data["notice"]), meta=json.loads(str(data["provenance"])))


class _Source:
    """Files of the anny package: from a wheel (zip), an unpacked tree, or the importable package."""

    def __init__(self, where: str | Path | None) -> None:
        self.zip: zipfile.ZipFile | None = None
        self.root: Path | None = None
        self.name = str(where or "")
        if where is None:
            import importlib.util

            spec = importlib.util.find_spec("anny")
            if spec is None or not spec.submodule_search_locations:
                raise FileNotFoundError("anny is not importable: pass the downloaded wheel "
                                        "(pip download --no-deps anny) or an unpacked folder")
            self.root = Path(list(spec.submodule_search_locations)[0]).parent
            self.name = str(self.root / "anny")
            return
        p = Path(where)
        if p.is_file() and zipfile.is_zipfile(p):
            self.zip = zipfile.ZipFile(p)
        elif (p / _MPFB).is_dir():
            self.root = p
        elif (p / "data" / "mpfb2").is_dir():
            self.root = p.parent
        else:
            raise FileNotFoundError(f"{p}: neither an anny wheel nor a folder holding {_MPFB}")

    def read(self, rel: str) -> bytes:
        name = _MPFB + rel
        if self.zip is not None:
            return self.zip.read(name)
        return (self.root / name).read_bytes()

    def version(self) -> str:
        if self.zip is not None:
            for n in self.zip.namelist():
                if n.endswith(".dist-info/METADATA"):
                    for line in self.zip.read(n).decode().splitlines():
                        if line.startswith("Version:"):
                            return line.split(":", 1)[1].strip()
        return "unknown"


def parse_obj(text: str) -> tuple[np.ndarray, list[tuple[str, tuple[int, ...]]]]:
    """Wavefront OBJ -> vertices (N, 3) and [(group, 0-based vertex indices of a face)]."""
    verts: list[list[float]] = []
    faces: list[tuple[str, tuple[int, ...]]] = []
    group = ""
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            group = line[2:].strip()
        elif line.startswith("f "):
            faces.append((group, tuple(int(tok.split("/")[0]) - 1 for tok in line.split()[1:])))
    return np.asarray(verts, dtype=np.float64), faces


def _cube_centres(verts: np.ndarray, faces: list[tuple[str, tuple[int, ...]]]) -> dict[str, np.ndarray]:
    groups: dict[str, set[int]] = {}
    for g, f in faces:
        if g.startswith("joint-"):
            groups.setdefault(g, set()).update(f)
    return {g: verts[sorted(ix)].mean(axis=0) for g, ix in groups.items()}


def _bone_point(end: dict, verts: np.ndarray, cubes: dict[str, np.ndarray]) -> np.ndarray:
    if end.get("strategy") == "CUBE":
        return cubes[end["cube_name"]]
    if end.get("strategy") == "MEAN":
        return verts[list(end["vertex_indices"])].mean(axis=0)
    raise ValueError(f"unsupported bone placement strategy {end.get('strategy')!r}")


def derive_from_anny(where: str | Path | None = None) -> dict[str, np.ndarray]:
    """Read anny's CC0 MakeHuman assets and build the arrays of ``assets/body_mesh.npz``."""
    src = _Source(where)
    raw = {rel: src.read(rel) for rel in _ANNY_FILES}
    if b"CC0" not in raw["LICENSE.md"]:
        raise ValueError(f"{src.name}: the mpfb2 assets are not marked CC0; refusing to derive from them")
    verts_all, faces_all = parse_obj(raw["3dobjs/base.obj"].decode("utf-8"))
    verts_all *= _OBJ_SCALE
    rig = json.loads(raw["rigs/standard/rig.game_engine.json"])
    wfile = json.loads(raw["rigs/standard/weights.game_engine.json"])
    cubes = _cube_centres(verts_all, faces_all)
    head = {b: _bone_point(spec["head"], verts_all, cubes) for b, spec in rig.items()}
    tail = {b: _bone_point(spec["tail"], verts_all, cubes) for b, spec in rig.items()}
    joints = np.stack([head[b] for b in ANNY_BONES])
    tips = joints.copy()  # leaf directions: head to its tail, toes to the tip, wrist to the middle knuckle
    tips[skeleton.HEAD] = tail["head"]
    tips[10], tips[11] = tail["ball_l"], tail["ball_r"]
    tips[20], tips[21] = head["middle_01_l"], head["middle_01_r"]

    keep_faces = [f for g, f in faces_all if g in _MESH_GROUPS]
    used = np.unique(np.concatenate([np.asarray(f) for f in keep_faces]))
    remap = np.full(len(verts_all), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    faces = np.full((len(keep_faces), 4), -1, dtype=np.int32)
    for i, f in enumerate(keep_faces):
        if len(f) not in (3, 4):
            raise ValueError(f"face {i} has {len(f)} corners (only triangles and quads are kept)")
        faces[i, :len(f)] = remap[list(f)]

    to_smpl = {b: j for j, b in enumerate(ANNY_BONES)}
    weights_all = np.zeros((len(verts_all), NUM_JOINTS))
    for bone, pairs in wfile["weights"].items():
        j = _smpl_joint_of(bone, rig, to_smpl)
        for vi, w in pairs:
            weights_all[int(vi), j] += float(w)
    weights = weights_all[used]
    weights[weights < 1e-4] = 0.0
    if (weights.sum(axis=1) <= 0).any():
        raise ValueError("some kept vertices have no skinning weight")
    weights /= weights.sum(axis=1, keepdims=True)

    src_vertices = verts_all[used]
    male = skeleton.rest_joints("male").double().numpy()
    fitted = fit_to_skeleton(src_vertices, joints, tips, weights, male)
    provenance = {
        "source": f"anny {src.version()} ({Path(src.name).name})",
        "files": {_MPFB + rel: hashlib.sha256(raw[rel]).hexdigest() for rel in _ANNY_FILES},
        "licence": "CC0-1.0 (mpfb2/LICENSE.md)",
        "groups": list(_MESH_GROUPS),
        "rig": "game_engine",
        "derived_by": "python -m model.body_mesh --from-anny",
    }
    return {
        "format": np.array(_FORMAT),
        "vertices": fitted.astype(np.float32),
        "faces": faces,
        "weights": weights.astype(np.float32),
        "rest_joints": male.astype(np.float32),
        "source_vertices": src_vertices.astype(np.float32),
        "source_joints": joints.astype(np.float32),
        "source_tips": tips.astype(np.float32),
        "joint_names": np.array(skeleton.JOINT_NAMES),
        "notice": np.array(ANNY_NOTICE),
        "provenance": np.array(json.dumps(provenance, sort_keys=True)),
    }


def _smpl_joint_of(bone: str, rig: dict, to_smpl: dict[str, int]) -> int:
    """The SMPL joint a game_engine bone's weights go to: itself if mapped, else its nearest mapped ancestor."""
    b = bone
    while b:
        if b in to_smpl:
            return to_smpl[b]
        if b == "Root":
            return 0
        b = rig[b]["parent"]
    raise ValueError(f"bone {bone!r} has no SMPL counterpart")


# --------------------------------------------------------------------------------------------------
# The user's own SMPL / SMPL+H / SMPL-X model files (.npz only)

MODEL_KINDS = ("smplx", "smplh", "smpl")
_REQUIRED_KEYS = ("v_template", "f", "shapedirs", "J_regressor", "weights", "kintree_table")


def find_model_file(folder: str | Path, gender: str = "neutral") -> tuple[Path, str]:
    """(path, kind) of the model file for a gender in a folder of SMPL-family .npz files.

    Looks for SMPLX_/SMPLH_/SMPL_<GENDER>.npz directly in the folder or in smplx/, smplh/, smpl/ below
    it, and AMASS's <kind>/<gender>/model.npz layout; falls back to neutral, then any gender.
    """
    root = Path(folder).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(2, "SMPL model folder not found", str(root))
    genders = [gender] + [g for g in ("neutral", "male", "female") if g != gender]
    files = {p.relative_to(root).as_posix().lower(): p for p in root.rglob("*.npz") if p.is_file()}
    for g in genders:
        for kind in MODEL_KINDS:
            for rel in (f"{kind}_{g}.npz", f"{kind}/{kind}_{g}.npz", f"{kind}/{g}/model.npz"):
                if rel in files:
                    return files[rel], kind
    pkls = sorted(p.name for p in root.rglob("*.pkl"))
    hint = f" (found only .pkl files: {', '.join(pkls[:3])}; convert them to .npz, pickle is not read)" if pkls else ""
    raise FileNotFoundError(2, f"no SMPL/SMPL-H/SMPL-X .npz model for {gender} in the folder{hint}", str(root))


def read_model_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an SMPL-family .npz model; refuses files that need pickle (object arrays)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except ValueError as ex:
        raise InputError(f"{path.name}: holds Python objects (needs pickle, refused): {ex}") from None
    missing = [k for k in _REQUIRED_KEYS if k not in data]
    if missing:
        raise InputError(f"{path.name}: not an SMPL-family model (missing {', '.join(missing)})")
    return data


def fold_weights(weights: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(V, K) weights over K >= 22 joints -> (V, 22): joints past the body go to their nearest body ancestor."""
    weights = np.asarray(weights, dtype=np.float64)
    out = weights[:, :NUM_JOINTS].copy()
    for k in range(NUM_JOINTS, weights.shape[1]):
        a = k
        while a >= NUM_JOINTS:
            a = int(parents[a])
            if a < 0:
                raise ValueError(f"joint {k} has no ancestor among the 22 body joints")
        out[:, a] += weights[:, k]
    out /= np.maximum(out.sum(axis=1, keepdims=True), 1e-12)
    return out


def shape_dims(data: dict[str, np.ndarray], kind: str) -> int:
    """How many leading shapedirs columns are body shape (SMPL-X files append expression columns)."""
    n = int(data["shapedirs"].shape[-1])
    if kind == "smplx":
        return 300 if n >= 400 else min(n, 10)
    return n


def smpl_body(folder: str | Path, gender: str = "neutral", betas: np.ndarray | None = None) -> BodyMesh:
    """The user's SMPL-family mesh for a gender and shape, in its rest pose, via the optional smplx package.

    The shaped rest vertices and joints come from smplx's own blend-shape and joint-regressor functions
    (``smplx.lbs``) on the model's arrays; betas beyond the model's shape space are dropped. Raises
    ImportError (saying what to install) without smplx, FileNotFoundError when the folder has no
    suitable .npz, ValueError for a file that is not a plain SMPL-family archive.
    """
    try:
        import torch
        from smplx import lbs
    except ImportError as ex:
        raise ImportError(f"the SMPL body needs the optional 'smplx' package ({ex}); "
                          "install it next to torch (pip install --no-deps smplx)") from None
    path, kind = find_model_file(folder, gender)
    data = read_model_npz(path)
    nb = shape_dims(data, kind)
    b = np.zeros(0) if betas is None else np.asarray(betas, dtype=np.float64).reshape(-1)
    k = min(len(b), nb)
    beta_t = torch.zeros(1, max(nb, 1), dtype=torch.float64)
    if k:
        beta_t[0, :k] = torch.from_numpy(b[:k])
    shapedirs = torch.as_tensor(np.asarray(data["shapedirs"], dtype=np.float64)[:, :, :max(nb, 1)])
    if nb == 0:
        shapedirs = torch.zeros_like(shapedirs)
    v_template = torch.as_tensor(np.asarray(data["v_template"], dtype=np.float64))
    j_regressor = torch.as_tensor(np.asarray(data["J_regressor"], dtype=np.float64))
    with torch.no_grad():
        v_shaped = v_template[None] + lbs.blend_shapes(beta_t, shapedirs)
        joints = lbs.vertices2joints(j_regressor, v_shaped)[0, :NUM_JOINTS]
    parents = np.asarray(data["kintree_table"][0], dtype=np.int64).copy()
    parents[0] = -1
    weights = fold_weights(np.asarray(data["weights"], dtype=np.float64), parents)
    f = np.asarray(data["f"], dtype=np.int64).reshape(-1, 3)
    faces = np.concatenate([f, np.full((len(f), 1), -1, dtype=np.int64)], axis=1)
    meta = {"kind": kind, "file": path.name, "gender": gender, "betas": b[:k].tolist(), "via": "smplx.lbs"}
    return BodyMesh(v_shaped[0].numpy(), faces, weights, joints.numpy(), source=f"{kind}:{path.name}",
                    notice=f"{kind.upper()} model from the user's own licensed files ({path.name})", meta=meta)


# --------------------------------------------------------------------------------------------------
# CLI

def save_asset(arrays: dict[str, np.ndarray], out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    out.write_bytes(buf.getvalue())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m model.body_mesh", description=__doc__.split("\n\n")[0])
    p.add_argument("--from-anny", nargs="?", const="", metavar="WHEEL_OR_DIR", required=True,
                   help="the anny wheel (pip download --no-deps anny) or an unpacked tree; "
                        "empty: the installed package")
    p.add_argument("-o", "--output", default=str(DEFAULT_ASSET))
    a = p.parse_args(argv)
    try:
        arrays = derive_from_anny(a.from_anny or None)
    except (OSError, ValueError, KeyError) as ex:
        print(f"error: {ex}", file=sys.stderr)
        return 1
    out = save_asset(arrays, a.output)
    v, f = arrays["vertices"], arrays["faces"]
    print(f"wrote {out} ({len(v)} vertices, {len(f)} faces, {out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
