"""Evaluation pipeline, baselines and CLI on small synthetic takes (seconds on CPU)."""
from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from model.eval import baselines

from model.eval import evaluate

from model.body import features

from model.eval import metrics

from model.body import skeleton
from model.body.motion import Motion
from model.geom.rotations import axis_angle_to_matrix

FPS = 60.0
Y_UP_TO_Z_UP = axis_angle_to_matrix(torch.tensor([math.pi / 2, 0.0, 0.0]))


def make_motion(n: int = 200, seed: int = 0, yaw: float = 0.0, shift=(0.0, 0.0), still: bool = False,
                name: str = "") -> Motion:
    """A smooth synthetic SMPL take in the AMASS frame; ``still`` keeps the body pose constant."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float32)[:, None, None] / FPS
    amp = torch.rand(1, 22, 3, generator=g) * 0.4
    phase = torch.rand(1, 22, 3, generator=g) * 6.0
    aa = amp * torch.sin((0.0 if still else 2.0) * t + phase)
    rot = axis_angle_to_matrix(aa)
    turn = axis_angle_to_matrix(torch.tensor([0.0, 0.0, yaw]))
    heading = axis_angle_to_matrix(torch.stack([torch.zeros(n), torch.zeros(n), 0.5 * t[:, 0, 0]], -1))
    rot[:, 0] = turn @ heading @ Y_UP_TO_Z_UP
    trans = torch.zeros(n, 3)
    trans[:, 0] = 0.8 * t[:, 0, 0] + shift[0]
    trans[:, 1] = shift[1]
    trans[:, 2] = 0.9
    trans[:, :2] = (turn[:2, :2] @ trans[:, :2].T).T
    return Motion(local_rot=rot, trans=trans, fps=FPS, source=name or f"synthetic-{seed}")


def as_recon(m: Motion, trans: torch.Tensor | None = None) -> SimpleNamespace:
    t = m.trans if trans is None else trans
    return SimpleNamespace(local_rot=m.local_rot, trans=t, fps=m.fps)


def test_evaluate_motion_perfect_and_offset():
    gt = make_motion()
    m = evaluate.evaluate_motion(as_recon(gt), gt)
    assert set(m) == set(metrics.RESULT_KEYS)
    for k in ("mpjre", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe"):
        assert m[k] == pytest.approx(0.0, abs=1e-4), k
    assert m["jitter"] == pytest.approx(m["gt_jitter"]) and m["gt_jitter"] > 0
    m = evaluate.evaluate_motion(as_recon(gt, gt.trans + torch.tensor([0.0, 0.0, 0.02])), gt)
    assert m["mpjpe"] == pytest.approx(2.0, rel=1e-4) and m["root_pe"] == pytest.approx(2.0, rel=1e-4)
    assert m["mpjve"] == pytest.approx(0.0, abs=1e-3)
    err = evaluate.joint_errors(as_recon(gt, gt.trans + torch.tensor([0.0, 0.02, 0.0])), gt)
    assert err.shape == (gt.num_frames, 22)
    np.testing.assert_allclose(err, 2.0, rtol=1e-4)


def test_evaluate_motion_rejects_mismatch():
    gt = make_motion(50)
    short = make_motion(49)
    with pytest.raises(ValueError):
        evaluate.evaluate_motion(as_recon(short), gt)
    with pytest.raises(ValueError):
        evaluate.evaluate_motion(SimpleNamespace(local_rot=gt.local_rot, trans=gt.trans, fps=30.0), gt)


def test_sparse_input_is_the_protocol_features():
    gt = make_motion(30)
    s = evaluate.sparse_input(gt)
    assert s.shape == (30, features.SPARSE_DIM)
    torch.testing.assert_close(s, features.sparse_from_motion(gt.local_rot, gt.trans, skeleton.rest_joints("male")))


def test_mean_pose_recovers_a_constant_pose_under_turning():
    train = [make_motion(120, seed=1, still=True)]
    b = baselines.MeanPoseBaseline.fit(train)
    torch.testing.assert_close(b.local_rot[1:], train[0].local_rot[0, 1:], atol=1e-5, rtol=0)
    # same body pose, another heading and place: the baseline is exact
    test = make_motion(150, seed=1, still=True, yaw=2.0, shift=(3.0, -1.0))
    pred = b.run(evaluate.sparse_input(test))
    assert pred.local_rot.shape == (150, 22, 3, 3) and pred.joints.shape == (150, 22, 3)
    m = evaluate.evaluate_motion(pred, test)
    assert m["mpjpe"] < 1e-2 and m["mpjre"] < 1e-2


def test_mean_pose_head_is_on_the_tracked_head(tmp_path):
    b = baselines.MeanPoseBaseline.fit([make_motion(80, seed=2), make_motion(90, seed=3)])
    test = make_motion(60, seed=4)
    sparse = evaluate.sparse_input(test)
    pred = b.run(sparse)
    torch.testing.assert_close(pred.joints[:, skeleton.HEAD], features.head_position(sparse), atol=1e-5, rtol=0)
    b.save(tmp_path / "mp.npz")
    b2 = baselines.load_baseline(tmp_path / "mp.npz")
    assert isinstance(b2, baselines.MeanPoseBaseline)
    torch.testing.assert_close(b2.run(sparse).local_rot, pred.local_rot)


def test_nearest_window_copies_a_matching_training_window(tmp_path):
    train = make_motion(304, seed=5)  # 304 - 96 = 208 = 13 * 16: every test window is a database window
    b = baselines.NearestWindowBaseline.fit([train, make_motion(200, seed=6)], stride=16)
    # the training take turned and moved: features are heading- and position-free
    test = make_motion(304, seed=5, yaw=-1.3, shift=(2.0, 5.0))
    pred = b.run(evaluate.sparse_input(test))
    m = evaluate.evaluate_motion(pred, test)
    assert m["mpjpe"] < 0.05 and m["mpjre"] < 0.05
    b.save(tmp_path / "nn.npz")
    b2 = baselines.load_baseline(tmp_path / "nn.npz")
    assert isinstance(b2, baselines.NearestWindowBaseline)
    torch.testing.assert_close(b2.run(evaluate.sparse_input(test)).local_rot, pred.local_rot)


def test_nearest_window_features_are_what_a_canonical_model_sees():
    from model.body.canonical import to_canonical

    sparse = evaluate.sparse_input(make_motion(200, seed=4, yaw=0.7, shift=(1.0, -2.0)))
    starts = torch.tensor([0, 37, 104])
    feats, heading = baselines.window_features(sparse, starts, 96, 4)
    model_in, _, _ = to_canonical(torch.stack([sparse[s:s + 96] for s in starts]))
    sub = model_in[:, ::4]                                   # (3, 24, 54)
    want = torch.cat([sub[..., 0:18].reshape(3, 24, 3, 6), sub[..., 36:45].reshape(3, 24, 3, 3)], dim=-1)
    torch.testing.assert_close(feats, want.reshape(3, -1).float(), atol=1e-5, rtol=0)
    assert heading.shape == (3,)


def test_nearest_window_handles_any_length():
    b = baselines.NearestWindowBaseline.fit([make_motion(150, seed=7)], stride=8)
    for n in (1, 40, 96, 97, 250):
        pred = b.run(evaluate.sparse_input(make_motion(n, seed=8)))
        assert pred.local_rot.shape == (n, 22, 3, 3) and pred.trans.shape == (n, 3)
        assert torch.isfinite(pred.joints).all()
    assert baselines.agrol_windows(250, 96) == [(0, 0), (96, 0), (154, 38)]


def test_evaluate_takes_skips_failures_and_averages():
    b = baselines.MeanPoseBaseline.fit([make_motion(60, seed=9)])

    def broken() -> Motion:
        raise OSError("unreadable")

    takes = [evaluate.TakeRef("a", lambda: make_motion(50, seed=10)), evaluate.TakeRef("bad", broken),
             evaluate.TakeRef("b", lambda: make_motion(70, seed=11))]
    logs: list[str] = []
    r = evaluate.evaluate_takes(b, takes, progress=False, log=logs.append)
    assert r.metrics["n_sequences"] == 2 and r.metrics["n_frames"] == 120
    assert [n for n, _ in r.failures] == ["bad"] and "unreadable" in logs[0]
    assert r.per_joint_pe.shape == (22,)
    assert float(r.per_joint_pe.mean()) == pytest.approx(r.metrics["mpjpe"], rel=1e-5)
    mean_of_two = (r.per_sequence[0][1]["mpjpe"] + r.per_sequence[1][1]["mpjpe"]) / 2
    assert r.metrics["mpjpe"] == pytest.approx(mean_of_two)


def test_evaluate_takes_after_the_cleanup_scores_the_pinned_result():
    from model.cleanup.clean import CleanupOptions
    b = baselines.MeanPoseBaseline.fit([make_motion(60, seed=9)])
    takes = [evaluate.TakeRef("a", lambda: make_motion(50, seed=10))]
    raw = evaluate.evaluate_takes(b, takes, progress=False).metrics
    pinned = evaluate.evaluate_takes(b, takes, progress=False, cleanup=CleanupOptions(feet=False)).metrics
    assert raw["hand_pe"] > 5.0 and pinned["hand_pe"] < 0.2 * raw["hand_pe"]  # the hands go to the tracking


def test_cli_baselines_json_and_png(tmp_path, monkeypatch, capsys):
    data = {"train": [make_motion(200, seed=s, name=f"train{s}") for s in (12, 13)],
            "test": [make_motion(120, seed=14, name="test14"), make_motion(130, seed=15, name="test15")]}

    def fake_resolve(specs, *, split="test", joint_map=None, fps=60.0, cache=None):
        key = "train" if any("train" in s for s in specs) else "test"
        return [evaluate.TakeRef(m.source, (lambda m=m: m)) for m in data[key]]

    monkeypatch.setattr(evaluate, "resolve_data", fake_resolve)
    out, png = tmp_path / "r.json", tmp_path / "pj.png"
    rc = evaluate.main(["--baseline", "mean_pose", "--data", "bandai:test", "--json", str(out),
                        "--no-progress", "--baseline-cache", str(tmp_path / "cache")])
    assert rc == 0
    res = json.loads(out.read_text())
    assert list(res) == list(metrics.RESULT_KEYS)
    assert res["n_sequences"] == 2 and res["n_frames"] == 250
    assert (tmp_path / "cache" / "mean_pose.npz").is_file()
    assert "MPJPE [cm]" in capsys.readouterr().out
    rc = evaluate.main(["--baseline", "mean_pose", "--baseline", "nearest", "--data", "bandai:test",
                        "--json", str(out), "--per-joint-png", str(png), "--no-progress"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert set(res) == {"mean_pose", "nearest"} and list(res["nearest"]) == list(metrics.RESULT_KEYS)
    assert evaluate.main(["--baseline", "mean_pose", "--data", "bandai:test", "--json", str(out), "--no-progress",
                          "--cleanup"]) == 0
    assert json.loads(out.read_text())["hand_pe"] < 0.5 * res["mean_pose"]["hand_pe"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_per_joint(tmp_path):
    p = evaluate.plot_per_joint({"a": np.arange(22.0), "b": np.ones(22)}, tmp_path / "x" / "bars.png")
    assert p.is_file() and p.read_bytes()[:4] == b"\x89PNG"


def test_reconstructor_random_through_evaluate():
    from model.nn.inference import Reconstructor

    rec = Reconstructor.random(seed=0)
    takes = [evaluate.TakeRef("a", lambda: make_motion(40, seed=16)), evaluate.TakeRef("b", lambda: make_motion(9, seed=17))]
    r1 = evaluate.evaluate_takes(rec, takes, steps=2, seed=3, progress=False)
    r2 = evaluate.evaluate_takes(rec, takes, steps=2, seed=3, progress=False)
    assert not r1.failures and r1.metrics["n_sequences"] == 2 and r1.metrics["n_frames"] == 49
    assert all(math.isfinite(r1.metrics[k]) for k in metrics.METRIC_KEYS)
    assert r1.metrics == r2.metrics  # the seed fixes the sampling noise
    # the protocol root: the reconstructed head sits on the tracked head
    gt = make_motion(40, seed=16)
    rc = evaluate.reconstruct(rec, gt, steps=2)
    torch.testing.assert_close(rc.joints[:, skeleton.HEAD], evaluate.sparse_input(gt)[:, 36:39], atol=1e-4, rtol=0)


def _fake_cache(root, stems_by_split):
    """A tiny model.corpus.dataset cache + split files (synthetic takes)."""
    from model.corpus import dataset
    (root / "takes").mkdir(parents=True)
    seed = 20
    for stems in stems_by_split.values():
        for stem in stems:
            arrays = dataset.take_arrays(make_motion(100 + seed, seed=seed, name=stem))
            np.savez(root / "takes" / f"{stem}.npz", content=np.array("walk"), style=np.array("normal"), **arrays)
            seed += 1
    return dataset.write_splits(stems_by_split, root / "splits")


def test_bandai_split_from_the_cache(tmp_path):
    splits = {"train": ["dataset-2_walk_normal_001", "dataset-2_walk_normal_002"],
              "test": ["dataset-2_walk_normal_003", "dataset-2_walk_normal_004"]}
    files = _fake_cache(tmp_path / "cache", splits)
    split_file = str(files[1])  # read_split takes a split file path as well as a name
    takes = evaluate.resolve_data(["bandai:" + split_file], cache=tmp_path / "cache")
    assert [t.name for t in takes] == [f"bandai:{s}" for s in splits["test"]]
    m = takes[0].load()
    assert m.num_frames == 122 and m.fps == 60.0
    b = evaluate.build_baseline("mean_pose", train=["bandai:" + str(files[0])], data_cache=tmp_path / "cache",
                                cache=tmp_path / "bl" / "mean_pose.npz", log=lambda s: None)
    r = evaluate.evaluate_takes(b, takes, progress=False)
    assert r.metrics["n_sequences"] == 2 and r.metrics["n_frames"] == 122 + 123
    assert (tmp_path / "bl" / "mean_pose.npz").is_file()
    # a stem missing from the cache is a reported failure, not a crash
    (tmp_path / "cache" / "takes" / f"{splits['test'][1]}.npz").unlink()
    r = evaluate.evaluate_takes(b, takes, progress=False, log=lambda s: None)
    assert r.metrics["n_sequences"] == 1 and r.failures[0][0].endswith("004")
    with pytest.raises(FileNotFoundError):
        evaluate.resolve_data(["bandai:test"], cache=tmp_path / "nowhere")


def test_cli_with_weights_file(tmp_path, monkeypatch):
    from model.nn.inference import Reconstructor
    from model.nn.weights import save_weights

    rec = Reconstructor.random(seed=1)
    w = save_weights(tmp_path / "tiny.safetensors", rec.model, rec.cfg, rec.mean, rec.std)
    take = make_motion(50, seed=30, name="t30")
    monkeypatch.setattr(evaluate, "resolve_data", lambda specs, **kw: [evaluate.TakeRef("t30", lambda: take)])
    out = tmp_path / "r.json"
    assert evaluate.main(["--weights", str(w), "--data", "x", "--steps", "2", "--seed", "1", "--json", str(out),
                          "--no-progress"]) == 0
    res = json.loads(out.read_text())
    assert list(res) == list(metrics.RESULT_KEYS) and res["n_frames"] == 50
    direct = evaluate.evaluate_takes(rec, [evaluate.TakeRef("t30", lambda: take)], steps=2, seed=1, progress=False)
    assert res["mpjpe"] == pytest.approx(direct.metrics["mpjpe"], rel=1e-6)


def test_real_bvh_samples(samples_dir, tmp_path):
    import model.mocap.retarget  # noqa: F401  (a plain import: a broken module must fail, not skip)
    files = sorted(samples_dir.glob("*.bvh"))
    walk = [f for f in files if "_walk_" in f.name][0]
    run = [f for f in files if "_run_" in f.name][0]
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nnonsense\n")
    b = evaluate.build_baseline("mean_pose", train=[str(walk)], log=lambda s: None)
    r = evaluate.evaluate_takes(b, evaluate.resolve_data([str(run), str(bad)]), progress=False, log=lambda s: None)
    assert r.metrics["n_sequences"] == 1 and [n for n, _ in r.failures] == [str(bad)]
    m = r.metrics
    assert 1.0 < m["mpjpe"] < 60.0 and 0.0 < m["mpjre"] < 60.0
    assert m["gt_jitter"] > 0 and math.isfinite(m["jitter"])
    lib = evaluate.evaluate_files(b, [str(run), str(bad)], progress=False)  # the library entry point
    assert lib == pytest.approx(m, nan_ok=True)
