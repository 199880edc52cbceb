"""model/rotations_np.py: the numpy rotation math behind model/bvh.py and the tracking modules."""
import itertools
import subprocess
import sys

import numpy as np
import pytest
import torch

from model.mocap import bvh as B
from model.geom import rotations as R
from model.geom import rotations_np as N
from model.tracking import recording as TR
from model.tracking import formats as tf
from helpers import ROOT

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]


def _rand_quat(rng, shape):
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _t(x):
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))


def test_axis_rotation_is_right_handed_any_case_and_batched():
    for axis, (u, v) in {"x": (1, 2), "y": (2, 0), "z": (0, 1)}.items():
        for name in (axis, axis.upper()):
            r = N.axis_rotation(name, 90.0)
            assert r.shape == (3, 3) and r.dtype == np.float64
            np.testing.assert_allclose(r @ np.eye(3)[u], np.eye(3)[v], atol=1e-15)  # e_u -> e_v
    deg = np.random.default_rng(0).uniform(-360, 360, (4, 5))
    r = N.axis_rotation("y", deg)
    assert r.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(r[2, 3], N.axis_rotation("y", deg[2, 3]), atol=0)
    with pytest.raises(ValueError, match="axis"):
        N.axis_rotation("w", 10.0)


def test_euler_to_matrix_matches_torch_for_every_order_and_shorter_orders():
    rng = np.random.default_rng(1)
    for order in ORDERS + ["ZX", "Y", "xzy"]:
        a = rng.uniform(-360, 360, (7, 11, len(order)))
        got = N.euler_to_matrix(a, order)
        assert got.shape == (7, 11, 3, 3)
        np.testing.assert_allclose(got, R.euler_to_matrix(_t(a), order).numpy(), atol=1e-14)
    np.testing.assert_array_equal(N.euler_to_matrix(np.zeros((3, 0)), ""), np.broadcast_to(np.eye(3), (3, 3, 3)))
    with pytest.raises(ValueError):
        N.euler_to_matrix(np.zeros((5, 2)), "ZXY")


def test_matrix_to_euler_round_trips_every_order():
    rng = np.random.default_rng(2)
    for order in ORDERS + ["zxy"]:
        a = rng.uniform(-179.9, 179.9, (2000, 3))
        a[:, 1] = rng.uniform(-89.9, 89.9, 2000)
        r = N.euler_to_matrix(a, order)
        np.testing.assert_allclose(N.matrix_to_euler(r, order), a, atol=1e-9)
        # and from arbitrary rotations (angles outside the principal ranges): matrix round trip
        r = R.quaternion_to_matrix(_t(_rand_quat(rng, (3, 500)))).numpy()
        e = N.matrix_to_euler(r, order)
        assert e.shape == (3, 500, 3)
        assert np.all(np.abs(e[..., 1]) <= 90.0) and np.all(np.abs(e) <= 180.0)
        np.testing.assert_allclose(N.euler_to_matrix(e, order), r, atol=1e-12)
    with pytest.raises(ValueError, match="permutation"):
        N.matrix_to_euler(np.eye(3), "ZXZ")


@pytest.mark.parametrize("order", ORDERS)
def test_matrix_to_euler_at_and_near_gimbal_lock(order):
    rng = np.random.default_rng(3)
    a = rng.uniform(-180, 180, (300, 3))
    for sign in (1.0, -1.0):
        # exactly at lock the split between the outer angles is arbitrary: x2 = 0 and x0 takes it all
        a[:, 1] = 90.0 * sign
        r = N.euler_to_matrix(a, order)
        e = N.matrix_to_euler(r, order)
        np.testing.assert_array_equal(e[:, 2], 0.0)
        np.testing.assert_allclose(e[:, 1], 90.0 * sign, atol=1e-12)
        np.testing.assert_allclose(N.euler_to_matrix(e, order), r, atol=1e-12)
        # just off lock the angles are ill-conditioned but must still rebuild the matrix
        for off in (1e-3, 1e-5, 1e-7, 1e-9, 1e-11, 1e-13):
            a[:, 1] = sign * (90.0 - off)
            r = N.euler_to_matrix(a, order)
            e = N.matrix_to_euler(r, order)
            np.testing.assert_allclose(N.euler_to_matrix(e, order), r, atol=1e-11)
            np.testing.assert_allclose(e[:, 1], a[:, 1], atol=1e-6)
        a[:, 1] = sign * (90.0 - 1e-3)  # far enough from lock for the angles themselves to come back
        np.testing.assert_allclose(N.matrix_to_euler(N.euler_to_matrix(a, order), order), a, atol=1e-8)


def test_quaternion_matrix_agree_with_torch_and_round_trip():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(6, 400, 4)) * rng.uniform(0.1, 10.0, (6, 400, 1))  # not unit: normalised
    m = N.quat_to_matrix(q)
    assert m.shape == (6, 400, 3, 3)
    np.testing.assert_allclose(m, R.quaternion_to_matrix(_t(q)).numpy(), atol=1e-14)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-14)
    back = N.matrix_to_quat(m)
    assert np.all(back[..., 0] >= 0)
    np.testing.assert_allclose(back, R.matrix_to_quaternion(_t(m)).numpy(), atol=1e-14)
    qn = q / np.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(back, np.where(qn[..., :1] < 0, -qn, qn), atol=1e-13)
    np.testing.assert_allclose(N.quat_to_matrix(back), m, atol=1e-14)


def test_matrix_to_quat_every_branch_and_half_turns():
    # rotations by ~180 degrees make w ~ 0, so the x, y or z branch must be taken
    eye = np.eye(3)
    cases = [eye, N.axis_rotation("x", 180.0), N.axis_rotation("y", 180.0), N.axis_rotation("z", 180.0),
             N.axis_rotation("x", 179.999), N.euler_to_matrix(np.array([180.0, 90.0, 0.0]), "ZXY"),
             R.axis_angle_to_matrix(_t(np.array([1.0, 1.0, 1.0]) / np.sqrt(3) * np.pi)).numpy()]
    m = np.stack(cases)
    q = N.matrix_to_quat(m)
    np.testing.assert_allclose(N.quat_to_matrix(q), m, atol=1e-12)
    np.testing.assert_allclose(q[:4], [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(np.abs(q), np.abs(R.matrix_to_quaternion(_t(m)).numpy()), atol=1e-12)
    # NaN matrices (missing tracking samples) give NaN quaternions, not an exception
    bad = np.full((2, 3, 3), np.nan)
    with np.errstate(invalid="ignore"):
        assert np.isnan(N.matrix_to_quat(bad)).all()


def test_slerp_agrees_with_torch_and_handles_edge_cases():
    rng = np.random.default_rng(5)
    a, b = _rand_quat(rng, (1000,)), _rand_quat(rng, (1000,))
    t = rng.uniform(0, 1, 1000)
    got = N.quat_slerp(a, b, t)
    np.testing.assert_allclose(got, R.quaternion_slerp(_t(a), _t(b), _t(t)).numpy(), atol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(N.quat_slerp(a, b, np.zeros(1000)), a, atol=1e-15)
    bb = np.where(np.sum(a * b, -1, keepdims=True) < 0, -b, b)  # shortest path: b or -b
    np.testing.assert_allclose(N.quat_slerp(a, b, np.ones(1000)), bb, atol=1e-15)
    np.testing.assert_allclose(N.quat_slerp(a, -b, t), got, atol=1e-15)
    # constant angular speed: the angle to a grows linearly in t
    ang = 2 * np.arccos(np.clip(np.abs(np.sum(got * a, -1)), 0, 1))
    full = 2 * np.arccos(np.clip(np.abs(np.sum(a * b, -1)), 0, 1))
    np.testing.assert_allclose(ang, t * full, atol=1e-7)
    # identical and nearly identical endpoints: no 0/0
    for eps in (0.0, 1e-12, 1e-8):
        c = a + eps * rng.normal(size=a.shape)
        c /= np.linalg.norm(c, axis=-1, keepdims=True)
        q = N.quat_slerp(a, c, t)
        assert np.isfinite(q).all()
        np.testing.assert_allclose(q, a, atol=10 * eps + 1e-15)
    # one pair, scalar t; and t broadcasting over a batch of pairs with shape (..., 4)
    np.testing.assert_allclose(N.quat_slerp(a[0], b[0], 0.25), N.quat_slerp(a[:1], b[:1], [0.25])[0], atol=1e-15)
    assert N.quat_slerp(a.reshape(10, 100, 4), b.reshape(10, 100, 4), t.reshape(10, 100)).shape == (10, 100, 4)


def test_rotation_between_takes_u_to_v_batched_and_at_the_edges():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        r = N.rotation_between(a, b)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(r), 1.0)
        assert np.allclose(r @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
    r = N.rotation_between([0, 0, 1], [0, 0, -1])
    assert np.allclose(r @ [0, 0, 1], [0, 0, -1]) and np.isclose(np.linalg.det(r), 1.0)
    u, v = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    v[0], v[1], v[2], v[3] = -u[0], 2.5 * u[1], -u[2] + 1e-10, u[3] + 1e-13  # antiparallel, parallel, nearly
    r = N.rotation_between(u, v)
    assert r.shape == (100, 3, 3)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    got = np.einsum("nab,nb->na", r, u / np.linalg.norm(u, axis=-1, keepdims=True))
    np.testing.assert_allclose(got, v / np.linalg.norm(v, axis=-1, keepdims=True), atol=1e-9)
    for k in range(100):
        np.testing.assert_allclose(N.rotation_between(u[k], v[k]), r[k], atol=1e-15)
    np.testing.assert_allclose(N.rotation_between(np.zeros(3), [1.0, 0, 0]), np.eye(3))


def test_project_to_rotation_nearest_proper_rotation_and_residual():
    rng = np.random.default_rng(1)
    rot = N.quat_to_matrix(_rand_quat(rng, (50,)))
    scaled = rot * np.array([1.0, 1.02, 0.97])[None, None, :]  # columns scaled: the polar factor is rot
    r, res = N.project_to_rotation(scaled)
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(res, 0.03, atol=1e-12)
    r, res = N.project_to_rotation(-np.eye(3))  # a reflection: the nearest proper rotation, det +1
    assert np.isclose(np.linalg.det(r), 1.0) and np.allclose(r @ r.T, np.eye(3)) and res.shape == ()
    m = rng.normal(size=(4, 5, 3, 3))
    r, res = N.project_to_rotation(m)
    assert r.shape == (4, 5, 3, 3) and res.shape == (4, 5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # the torch SVD agrees (the projection is unique for these)
    u, _, vh = torch.linalg.svd(_t(m))
    d = torch.linalg.det(u @ vh)
    fix = torch.ones(m.shape[:-2] + (3,), dtype=torch.float64)
    fix[..., 2] = d
    np.testing.assert_allclose(r, ((u * fix.unsqueeze(-2)) @ vh).numpy(), atol=1e-10)


def test_callers_use_the_one_implementation():
    from model.tracking.formats import bvh as TFB, jsonl as TFJ
    assert tf.matrix_to_euler is N.matrix_to_euler
    for mod in (TFB, TFJ):  # the format modules that turn matrices and quaternions into each other
        for name in ("matrix_to_quat", "quat_to_matrix"):
            assert getattr(mod, name) is getattr(N, name)
    from model.tracking import offsets as TO, screen as TS, world as TW
    for mod, names in ((TR, ("matrix_to_quat", "project_to_rotation")), (TW, ("matrix_to_quat", "quat_to_matrix")),
                       (TO, ("axis_rotation",)), (TS, ("matrix_to_quat", "quat_to_matrix"))):
        for name in names:  # each tracking module that converts rotations uses the numpy ones
            assert getattr(mod, name) is getattr(N, name)
    from model.body import mesh as ME
    from model.eval import baselines as BL
    from model.mocap import retarget as RT
    assert ME.rotation_between is N.rotation_between and RT.rotation_between is N.rotation_between
    assert RT.project_to_rotation is N.project_to_rotation and BL.project_to_rotation is N.project_to_rotation
    assert not hasattr(R, "rotation_between")  # one implementation, the numpy one
    assert B.euler_to_matrix is N.euler_to_matrix and B.matrix_to_euler is N.matrix_to_euler
    r = N.euler_to_matrix(np.random.default_rng(6).uniform(-80, 80, (50, 3)), "ZXY")
    np.testing.assert_allclose(tf.matrix_to_euler_zxy(r), N.matrix_to_euler(r, "ZXY"), atol=0)


NO_TORCH = r'''
import sys

sys.modules["torch"] = None  # any `import torch` (or torch.*) now raises ImportError, as in a stock Blender
import numpy as np
import model.geom.rotations_np, model.geom.frames, model.geom.resample
import model.tracking.formats, model.tracking.recording, model.mocap.bvh
assert sys.modules["torch"] is None
b = model.mocap.bvh.parse_bvh("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
                        " End Site\n {\n OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n10 20 30\n")
assert np.allclose(model.mocap.bvh.local_to_channels(b), [[10, 20, 30]])
print("ok")
'''


def test_numpy_modules_import_without_torch():
    res = subprocess.run([sys.executable, "-c", NO_TORCH], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


def test_axis_angle_rotation_agrees_with_torch_and_is_batched():
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(5, 4, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    rad = rng.uniform(-np.pi, np.pi, size=(5, 4))
    m = N.axis_angle_rotation(axis, rad)
    assert m.shape == (5, 4, 3, 3)
    ref = R.axis_angle_to_matrix(torch.from_numpy(axis * rad[..., None])).numpy()
    np.testing.assert_allclose(m, ref, atol=1e-12)
    np.testing.assert_array_equal(N.axis_angle_rotation(axis[0], np.zeros(4)), np.broadcast_to(np.eye(3), (4, 3, 3)))
    # a quarter turn about +z takes +x to +y (right-handed)
    np.testing.assert_allclose(N.axis_angle_rotation(np.array([0.0, 0.0, 1.0]), np.array(np.pi / 2)) @ [1.0, 0, 0],
                               [0.0, 1.0, 0.0], atol=1e-15)
