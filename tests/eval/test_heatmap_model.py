"""Heatmap math without Blender: colour maps, per-vertex errors, summaries, exports, the body meshes."""
from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

from model.body import mesh as body_mesh

from model.eval import colormap

from model.eval import heatmap

from model.body import skeleton
from model.eval.metrics import RESULT_KEYS

from helpers import ROOT, synthetic_smpl_model


# ----------------------------------------------------------------------------------------------- colours

@pytest.mark.parametrize("name", ["viridis", "inferno"])
def test_colormap_ends_clipping_and_nan(name):
    stops = colormap.table(name)
    c = colormap.apply(np.array([-5.0, 0.0, 15.0, 99.0, np.nan]), 0.0, 15.0, name)
    assert np.allclose(c[0], stops[0]) and np.allclose(c[1], stops[0]) and np.isclose(c[4], stops[0]).all()
    assert np.allclose(c[2], stops[-1]) and np.allclose(c[3], stops[-1])
    mid = colormap.apply(7.5, 0.0, 15.0, name)
    assert np.allclose(mid, stops[16])  # 33 stops: the middle one sits exactly at 0.5
    lum = colormap.apply(np.linspace(0, 15, 64), 0, 15, name) @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(lum) > 0)  # perceptual maps: lightness rises monotonically


def test_colormap_matches_matplotlib_within_quantisation():
    mpl = pytest.importorskip("matplotlib", reason="matplotlib is only a dev tool here")
    t = np.linspace(0, 1, 256)
    for name in ("viridis", "inferno"):
        ref = mpl.colormaps[name](t)[:, :3]
        assert np.abs(colormap.apply(t, 0, 1, name) - ref).max() < 4.5 / 255


def test_srgb_round_trip_and_legend():
    x = np.linspace(0, 1, 101)
    assert np.allclose(colormap.linear_to_srgb(colormap.srgb_to_linear(x)), x, atol=1e-12)
    assert colormap.srgb_to_linear(0.5) == pytest.approx(0.21404, abs=1e-5)
    leg = colormap.legend(0, 15, 4)
    assert [v for v, _ in leg] == [0.0, 5.0, 10.0, 15.0]
    assert np.allclose(leg[-1][1], colormap.table()[-1])
    with pytest.raises(ValueError, match="unknown colour map"):
        colormap.table("jet")
    with pytest.raises(ValueError, match="max > min"):
        colormap.apply(1.0, 5.0, 5.0)


# ----------------------------------------------------------------------------------------------- errors

def test_vertex_colours_blend_errors_by_weight_then_map():
    w = np.zeros((3, 22))
    w[0, 20] = 1.0
    w[1, [18, 20]] = [0.25, 0.75]
    w[2, [0, 3]] = [2.0, 2.0]  # unnormalised rows are renormalised
    e = np.arange(22, dtype=float)
    v = heatmap.vertex_errors(w, e)
    assert np.allclose(v, [20.0, 0.25 * 18 + 0.75 * 20, 1.5])
    rgba = heatmap.vertex_colours(w, e, 0.0, 21.0, "inferno")
    assert rgba.dtype == np.float32 and rgba.shape == (3, 4) and np.all(rgba[:, 3] == 1)
    assert np.allclose(rgba[:, :3], colormap.srgb_to_linear(colormap.apply(v, 0.0, 21.0, "inferno")), atol=1e-6)


def test_errors_at_interpolates_and_clamps():
    e = np.stack([np.full(22, 1.0), np.full(22, 3.0)])
    assert np.allclose(heatmap.errors_at(e, 0.25), 1.5)
    assert np.allclose(heatmap.errors_at(e, -4), 1.0) and np.allclose(heatmap.errors_at(e, 9), 3.0)


def test_summary_finds_worst_joints_frame_and_window(tmp_path):
    fps = 10.0
    e = np.ones((50, 22))
    e[:, 21] = 4.0  # right wrist is the worst joint
    e[:, 15] = 3.0
    e[30:40] += 5.0  # one bad second
    e[33, 7] = 60.0  # and its single worst frame
    s = heatmap.summarise(e, fps)
    assert [j for j, _ in s.worst_joints] == ["right_wrist", "head", "left_ankle"]
    assert s.worst_frame == 33 and s.worst_range == (30, 39) and s.window_s == 1.0
    assert s.worst_frame_cm == pytest.approx(e[33].mean())
    path = heatmap.write_errors_csv(tmp_path / "e.csv", e, fps, frame_start=1, scene_fps=30)
    rows = path.read_text().splitlines()
    assert rows[0].split(",")[:4] == ["frame", "scene_frame", "time_s", "pelvis_cm"] and len(rows) == 51
    assert rows[2].split(",")[1] == "4"  # model frame 1 = 0.1 s = scene frame 1 + 3
    assert np.allclose(heatmap.read_errors_csv(path), e, atol=1e-6)
    metrics = {k: 1.0 for k in RESULT_KEYS} | {"jitter": float("nan")}
    out = heatmap.write_summary_json(tmp_path / "s.json", metrics, s, take="x")
    d = json.loads(out.read_text())
    assert list(d["metrics"]) == list(RESULT_KEYS) and d["metrics"]["jitter"] is None
    assert d["summary"]["worst_joints"][0] == {"joint": "right_wrist", "mean_cm": pytest.approx(5.0)}
    assert d["take"] == "x"


# ----------------------------------------------------------------------------------------------- body

def test_bundled_body_asset_is_complete_and_cc0():
    body = body_mesh.load_body_mesh()
    v, f, w = body.vertices, body.faces, body.weights
    assert 10_000 < len(v) < 20_000 and f.shape[1] == 4 and f.max() < len(v) and f[:, :3].min() >= 0
    assert w.shape == (len(v), 22) and np.allclose(w.sum(1), 1.0, atol=1e-6) and (w >= 0).all()
    assert (w > 0).any(axis=0).all()  # every SMPL bone moves some skin
    assert "CC0" in body.notice and body.meta["rig"] == "game_engine"
    assert np.allclose(body.rest_joints, skeleton.rest_joints("male").numpy(), atol=1e-6)
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.6 < height < 1.9  # head top to soles on the SMPL male skeleton
    notice = ROOT / "assets" / "body_mesh.LICENSE.txt"
    assert notice.is_file() and "CC0" in notice.read_text()


def test_refit_onto_another_skeleton_moves_the_limbs_with_it():
    with np.load(body_mesh.DEFAULT_ASSET) as z:
        src_j, src_t = z["source_joints"].astype(float), z["source_tips"].astype(float)
    female = skeleton.rest_joints("female").double().numpy()
    mats, offs = body_mesh.bone_transforms(src_j, src_t, female)
    for j in range(22):  # each bone takes its source joint onto the SMPL joint
        assert np.allclose(mats[j] @ src_j[j] + offs[j], female[j], atol=1e-9)
    for j, c in ((16, 18), (18, 20), (1, 4), (4, 7)):  # limbs also land their far end (stretched to length)
        assert np.allclose(mats[j] @ src_j[c] + offs[j], female[c], atol=1e-9)
    body = body_mesh.load_body_mesh(female)
    hand = body.weights[:, 20] > 0.99
    near = np.linalg.norm(body.vertices[hand] - female[20], axis=1)
    assert near.min() < 0.05 and near.max() < 0.25  # the left hand's skin is around the left wrist


def test_derivation_from_the_anny_wheel_reproduces_the_asset():
    wheel = os.environ.get("MMD_ANNY_WHEEL", "")
    if not wheel:
        import importlib.util

        if importlib.util.find_spec("anny") is None:
            pytest.skip("set MMD_ANNY_WHEEL to an anny wheel (pip download --no-deps anny) to check the derivation")
    arrays = body_mesh.derive_from_anny(wheel or None)
    with np.load(body_mesh.DEFAULT_ASSET) as z:
        for k in ("vertices", "faces", "weights", "source_vertices", "source_joints"):
            assert np.array_equal(arrays[k], z[k]), k


# ----------------------------------------------------------------------------------------------- SMPL files

def test_model_files_are_found_and_pickle_is_refused(tmp_path):
    synthetic_smpl_model(tmp_path / "smpl" / "SMPL_MALE.npz")
    synthetic_smpl_model(tmp_path / "smplh" / "female" / "model.npz")
    assert body_mesh.find_model_file(tmp_path, "male") == (tmp_path / "smpl" / "SMPL_MALE.npz", "smpl")
    assert body_mesh.find_model_file(tmp_path, "female") == (tmp_path / "smplh" / "female" / "model.npz", "smplh")
    assert body_mesh.find_model_file(tmp_path, "neutral")[1] in ("smpl", "smplh")  # falls back to another gender
    pkl_only = tmp_path / "pkl"
    pkl_only.mkdir()
    (pkl_only / "SMPL_MALE.pkl").write_bytes(b"not read")
    with pytest.raises(FileNotFoundError, match="pickle is not read"):
        body_mesh.find_model_file(pkl_only, "male")
    bad = tmp_path / "bad.npz"
    np.savez(bad, v_template=np.zeros((3, 3)), f=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError, match="needs pickle, refused"):
        body_mesh.read_model_npz(bad)


def test_fold_weights_sends_hand_joints_to_the_wrists():
    parents = np.array(list(skeleton.PARENTS) + [20, 21, 22])
    w = np.zeros((2, 25))
    w[0, 24] = 1.0  # a finger below the left hand joint
    w[1, [21, 23]] = [0.5, 0.5]
    out = body_mesh.fold_weights(w, parents)
    assert out.shape == (2, 22) and out[0, 20] == 1.0 and out[1, 21] == 1.0


def test_smpl_body_without_smplx_says_what_to_install(tmp_path, monkeypatch):
    synthetic_smpl_model(tmp_path / "SMPL_NEUTRAL.npz")
    monkeypatch.setitem(sys.modules, "smplx", None)
    with pytest.raises(ImportError, match="pip install --no-deps smplx"):
        body_mesh.smpl_body(tmp_path, "neutral")


def test_smpl_body_via_smplx_from_a_synthetic_model(tmp_path):
    pytest.importorskip("smplx", reason="smplx is not installed: the SMPL-mesh path is optional "
                                        "(pip install --no-deps smplx to test it)")
    data = synthetic_smpl_model(tmp_path / "SMPL_FEMALE.npz")
    betas = np.linspace(-1, 1, 16)
    body = body_mesh.smpl_body(tmp_path, "female", betas)
    shaped = data["v_template"] + data["shapedirs"] @ betas[:10]
    assert np.allclose(body.vertices, shaped, atol=1e-12)
    assert np.allclose(body.rest_joints, data["J_regressor"][:22] @ shaped, atol=1e-12)
    assert body.weights.shape == (len(shaped), 22) and np.allclose(body.weights.sum(1), 1)
    assert body.weights[8 * 22, 20] == 1.0  # the hand cube folds into the left wrist
    assert body.meta["kind"] == "smpl" and body.meta["betas"] == pytest.approx(list(betas[:10]))
    assert body.faces.shape == (len(data["f"]), 4) and (body.faces[:, 3] == -1).all()


def test_smplx_layout_uses_only_the_shape_columns(tmp_path):
    pytest.importorskip("smplx", reason="smplx is not installed: the SMPL-mesh path is optional "
                                        "(pip install --no-deps smplx to test it)")
    data = synthetic_smpl_model(tmp_path / "smplx" / "SMPLX_NEUTRAL.npz")
    expr = np.concatenate([data["shapedirs"], np.full_like(data["shapedirs"], 5.0)], axis=2)  # + 10 expression
    np.savez(tmp_path / "smplx" / "SMPLX_NEUTRAL.npz", **(data | {"shapedirs": expr}))
    betas = np.ones(16)
    body = body_mesh.smpl_body(tmp_path, "female", betas)  # no female file: falls back to neutral
    assert body.meta["kind"] == "smplx" and len(body.meta["betas"]) == 10
    assert np.allclose(body.vertices, data["v_template"] + data["shapedirs"] @ betas[:10], atol=1e-12)
