"""Shared, bpy-free helpers for the tests (not collected: the name does not start with test_).

tests/conftest.py puts the repository root and tests/ on sys.path, so a test does ``from helpers import ROOT``.
Fixtures live in conftest.py files; Blender-only helpers live in tests/blender/blender_support.py.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
DATA = TESTS / "data"
SHARED = ROOT.parent / "shared"
SAMPLES = SHARED / "data" / "samples"


def random_rot(n, seed=0):
    """n random rotation matrices (float64), reproducible by seed."""
    import torch

    from model.geom import rotations as R

    g = torch.Generator().manual_seed(seed)
    return R.axis_angle_to_matrix(torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.5)


def synthetic_smpl_model(path: Path, kind: str = "smpl", seed: int = 0) -> dict[str, np.ndarray]:
    """A tiny SMPL-format model (the .npz layout of the real files): a cube per joint, 24 joints
    (22 body + 2 hands), mixed weights near the joints, random shape directions, no pose correctives."""
    from model.body import skeleton

    rng = np.random.default_rng(seed)
    rest = skeleton.rest_joints("male").double().numpy()
    parents = list(skeleton.PARENTS) + [20, 21]
    joints = np.concatenate([rest, rest[[20, 21]] + [[0.08, 0, 0], [-0.08, 0, 0]]])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * 0.02
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    v, f, w = [], [], []
    jreg = np.zeros((24, 24 * 8))
    for j in range(24):
        base = 8 * j
        v += list(joints[j] + corners)
        for q in quads:
            f += [(base + q[0], base + q[1], base + q[2]), (base + q[0], base + q[2], base + q[3])]
        for k in range(8):
            row = np.zeros(24)
            p = parents[j]
            if k % 2 and p >= 0:
                row[j], row[p] = 0.7, 0.3
            else:
                row[j] = 1.0
            w.append(row)
        jreg[j, base:base + 8] = 1.0 / 8
    n = len(v)
    kintree = np.array([[4294967295] + parents[1:], list(range(24))], dtype=np.int64)
    data = {"v_template": np.asarray(v), "f": np.asarray(f, dtype=np.uint32),
            "shapedirs": rng.normal(scale=0.01, size=(n, 3, 10)), "posedirs": np.zeros((n, 3, 207)),
            "J_regressor": jreg, "weights": np.asarray(w), "kintree_table": kintree}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **data)
    return data


def mamba_layer_grads(monkeypatch, kernel: str, usable: str, use: bool, *, G: int = 2, d_model: int = 24,
                      d_state: int = 5, bf16: bool = False, scan_path: str = "auto"):
    """One MambaLayer forward + backward on fixed inputs: (output, gradients by name incl. "u", kernel used).

    Calls of ``scan_cpu.<kernel>`` are counted; with ``use`` False, ``scan_cpu.<usable>`` refuses, so the
    layer takes its torch ops instead (the reference a CPU training kernel is checked against). Unless the
    kernel is mamba_inner_train itself, that one-node path (which runs the conv and scan kernels inside)
    is refused, so the layer calls the kernel under test on its own."""
    import contextlib

    import torch

    from model.nn import network
    from model.nn.ops import scan_cpu

    torch.manual_seed(0)
    layer = network.MambaLayer(d_model, G, d_state=d_state, scan_path=scan_path)
    u = torch.randn(G, 2, 13, d_model, generator=torch.Generator().manual_seed(1), requires_grad=True)
    calls = []
    real = getattr(scan_cpu, kernel)
    monkeypatch.setattr(scan_cpu, kernel, lambda *a: calls.append(1) or real(*a))
    if not use:
        monkeypatch.setattr(scan_cpu, usable, lambda *a: False)
    if kernel != "mamba_inner_train":
        monkeypatch.setattr(scan_cpu, "inner_train_usable", lambda *a: False)
    with torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext():
        y = layer(u)
    (y.float() ** 2).mean().backward()
    monkeypatch.undo()
    grads = {"u": u.grad, **{n: p.grad for n, p in layer.named_parameters()}}
    return y.detach().float(), grads, bool(calls)


def assert_same_training(a, b) -> None:
    """Two mamba_layer_grads results agree to float rounding (output and every gradient)."""
    import torch

    (y_a, g_a, _), (y_b, g_b, _) = a, b
    torch.testing.assert_close(y_a, y_b, rtol=1e-5, atol=1e-5 * y_b.abs().max().item())
    for name in g_b:
        torch.testing.assert_close(g_a[name], g_b[name], rtol=1e-4, atol=1e-5 * g_b[name].abs().max().item(),
                                   msg=lambda m, n=name: f"{n}: {m}")
