"""Training end to end on the sample takes: a few steps, checkpoint, resume, export, load."""
import json

import pytest
import torch
from safetensors.torch import load_file

from model.corpus import dataset
from model.train import loop as train
from model.nn.inference import Reconstructor
from model.nn.network import ModelConfig, build_denoiser, named_config
from model.nn.weights import read_info


@pytest.mark.slow
def test_train_resume_export(tmp_path, samples_dir, monkeypatch, capsys):
    cache = tmp_path / "cache"
    dataset.build_cache(sorted(samples_dir.glob("*.bvh")), cache, progress=False)
    out = tmp_path / "run"
    common = ["--config", "mmd_tiny", "--data", str(cache), "--out", str(out), "--batch", "4",
              "--val-every", "2", "--ckpt-every", "2", "--threads", "1"]
    assert train.main(common + ["--steps", "3"]) == 0
    assert (out / "checkpoint.safetensors").is_file() and (out / "loss.png").is_file()
    assert train.main(common + ["--steps", "5"]) == 0  # resumes at step 3
    info = read_info(out / "final.safetensors")
    assert info["meta"]["steps"] == 5
    # each process is a segment of the run, with its own recipe (a resume may change the rate or the data)
    segs = info["meta"]["segments"]
    assert [(g["from_step"], g["to_step"]) for g in segs] == [(0, 3), (3, 5)]
    assert all(g["recipe"]["config"] == "mmd_tiny" and g["recipe"]["batch"] == 4 for g in segs)
    assert "CC BY-NC" in info["meta"]["licence"]
    assert json.loads((out / "final.json").read_text())["config"]["latent"] == 16
    rec = Reconstructor(out / "final.safetensors", device="cpu")
    res = rec.run(torch.zeros(20, 54), steps=2)
    assert torch.isfinite(res.local_rot).all()
    exported = train.export_checkpoint(out, tmp_path / "again.safetensors")
    assert read_info(exported)["meta"]["steps"] == 5
    assert Reconstructor(exported, device="cpu").cfg.temperature == 1.0
    # an export may set how the weights are sampled by default (a temperature chosen on validation) ...
    assert train.main(["--out", str(out), "--export", str(tmp_path / "t0.safetensors"), "--set", "temperature=0.0"]) == 0
    assert Reconstructor(tmp_path / "t0.safetensors", device="cpu").cfg.temperature == 0.0
    # ... or the window overlap, checked against the window before anything is written; a repeated --set
    # adds to the earlier ones (it once replaced them, silently dropping the first setting)
    assert train.main(["--out", str(out), "--export", str(tmp_path / "o5.safetensors"), "--set", "temperature=0.0",
                       "--set", "overlap=5"]) == 0
    cfg5 = Reconstructor(tmp_path / "o5.safetensors", device="cpu").cfg
    assert (cfg5.default_overlap(), cfg5.temperature) == (5, 0.0)
    with pytest.raises(SystemExit):
        train.main(["--out", str(out), "--export", str(tmp_path / "o_bad.safetensors"), "--set", "overlap=16"])
    assert not (tmp_path / "o_bad.safetensors").exists()
    # ... but not what they compute
    with pytest.raises(SystemExit):
        train.main(["--out", str(out), "--export", str(tmp_path / "bad.safetensors"), "--set", "latent=32"])
    assert not (tmp_path / "bad.safetensors").exists()
    with pytest.raises(SystemExit):  # a misspelt key is refused, not dropped
        train.main(["--out", str(out), "--export", str(tmp_path / "typo.safetensors"), "--set", "temprature=0.0"])
    assert "temprature is not a config key" in capsys.readouterr().err
    from model.train import fit
    report = fit.fit_report(out, windows=4)  # train vs val windows of the checkpoint
    assert report["step"] == 5 and all(report[s]["mpjpe"] > 0 for s in ("train", "val"))
    each = fit.fit_report(out, windows=4, per_dataset=True)["datasets"]  # the sample cache: Bandai-2 only
    assert list(each) == ["bandai2"] and each["bandai2"]["val"]["mpjpe"] == pytest.approx(report["val"]["mpjpe"])
    # a later session without the checkpoint resumes from the committed weights: config, normalisation
    # and step count come from the file, the optimiser restarts
    out2 = tmp_path / "run2"
    more = ["--data", str(cache), "--out", str(out2), "--batch", "4", "--threads", "1", "--val-every", "2"]
    assert train.main(more + ["--init", str(out / "final.safetensors"), "--steps", "7", "--share", "bandai2=1.0",
                              "--val-per-dataset", "4"]) == 0  # (the sample cache has no Bandai-1 take)
    meta = read_info(out2 / "final.safetensors")["meta"]
    assert meta["share"] == ["bandai2=1.0"]
    assert [(g["from_step"], g["to_step"]) for g in meta["segments"]] == [(0, 3), (3, 5), (5, 7)]
    assert meta["segments"][-1]["recipe"]["share"] == ["bandai2=1.0"] and meta["segments"][0]["recipe"]["share"] == []
    for bad in (["bandai2"], ["bandai3=0.5"], ["bandai2=1.5"]):  # a clear usage error, not a traceback
        with pytest.raises(SystemExit):
            train.main(more + ["--steps", "8", "--share", *bad])
    assert meta["steps"] == 7 and meta["init"] == str(out / "final.safetensors") and meta["cpu_hours"] >= 0
    # CPU-hours are the process time recorded in the history, carried over from the --init file's
    hist = train.load_run(out2).history
    cpu = [h["cpu"] for h in hist if "cpu" in h]
    assert cpu == sorted(cpu) and cpu[0] == pytest.approx(info["meta"]["cpu_hours"] * 3600)
    assert meta["cpu_hours"] == round(train.cpu_seconds(hist, 1) / 3600, 2)
    assert read_info(out2 / "final.safetensors")["config"] == read_info(out / "final.safetensors")["config"]
    # resuming a run begun with --init keeps the checkpoint's network (it once rebuilt the default `mmd`
    # config and failed loading the checkpoint); asking for another network is one clear error, nothing written
    assert train.main(more + ["--steps", "8"]) == 0
    meta8 = read_info(out2 / "final.safetensors")["meta"]
    assert meta8["steps"] == 8 and meta8["segments"][-1]["recipe"]["config"] == "mmd_tiny"
    before = (out2 / "config.json").read_text()
    for other in (["--config", "mmd"], ["--set", "latent=32"]):
        with pytest.raises(SystemExit):
            train.main(more + ["--steps", "9", *other])
    assert (out2 / "config.json").read_text() == before
    with pytest.raises(SystemExit):  # a take balance outside 0..1: a usage error
        train.main(more + ["--steps", "9", "--take-balance", "1.5"])
    with pytest.raises(SystemExit):  # a speed range the wrong way round: a usage error
        train.main(more + ["--steps", "9", "--speed", "1.25", "0.8"])
    assert train.main(more + ["--steps", "9", "--config", "mmd_tiny", "--take-balance", "1", "--pad-short",
                              "--speed", "0.8", "1.25"]) == 0
    last = read_info(out2 / "final.safetensors")["meta"]["segments"][-1]["recipe"]  # (a named same network: fine)
    assert last["take_balance"] == 1.0 and last["pad_short"] is True
    assert last["speed"] == [0.8, 1.25] and last["speed_p"] == 0.5
    # a resume may grow the network (refine: per-frame blocks from zero); the run keeps its step, moments, EMA
    # (a prefix naming no parameter of the network is a usage error, before anything is written)
    with pytest.raises(SystemExit):
        train.main(more + ["--steps", "11", "--set", "refine=1", "--lr-scale", "refin.=10"])
    assert read_info(out2 / "final.safetensors")["meta"]["steps"] == 9
    assert train.main(more + ["--steps", "11", "--set", "refine=1", "--lr-scale", "refine.=10"]) == 0
    info11 = read_info(out2 / "final.safetensors")
    assert info11["config"]["refine"] == 1 and info11["meta"]["steps"] == 11
    assert info11["meta"]["segments"][-1]["recipe"]["set"] == ["refine=1"]
    assert info11["meta"]["segments"][-1]["recipe"]["lr_scale"] == ["refine.=10"]  # the grown blocks' rate
    ckpt = load_file(str(out2 / "checkpoint.safetensors"))
    assert "ema.refine.0.fc2.weight" in ckpt and "opt.refine.0.fc2.weight.exp_avg" in ckpt
    assert ckpt["model.refine.0.fc2.weight"].abs().sum() > 0  # the new block learnt from its zero start
    for shrink in (["--set", "refine=0"], ["--set", "refine=2", "latent=32"]):
        with pytest.raises(SystemExit):
            train.main(more + ["--steps", "12", *shrink])
    # --init may grow the network by a switch whose parameters start at zero (out_skip), nothing else
    grown = ["--data", str(cache), "--batch", "4", "--threads", "1", "--val-every", "2",
             "--init", str(out / "final.safetensors")]
    assert train.main(grown + ["--out", str(tmp_path / "grown"), "--steps", "6", "--set", "out_skip=true"]) == 0
    grown_info = read_info(tmp_path / "grown" / "final.safetensors")
    assert grown_info["config"]["out_skip"] is True
    assert grown_info["meta"]["segments"][-1]["recipe"]["set"] == ["out_skip=true"]  # how it was grown, on record
    with pytest.raises(SystemExit):
        train.main(grown + ["--out", str(tmp_path / "changed"), "--steps", "6", "--set", "latent=32"])
    assert not (tmp_path / "changed" / "checkpoint.safetensors").exists()
    # --chain: a share of the windows gets the sampler's own inputs; out of range or with timesteps the
    # sampler never visits it is a usage error before anything is written
    for bad in (["--chain", "1.5"], ["--chain", "0.5", "--t-spread", "20"], ["--chain", "0.5", "--timesteps", "uniform"]):
        with pytest.raises(SystemExit):
            train.main(grown + ["--out", str(tmp_path / "chain_bad"), "--steps", "3", *bad])
    assert not (tmp_path / "chain_bad").exists()
    capsys.readouterr()
    assert train.main(grown + ["--out", str(tmp_path / "chain"), "--steps", "3", "--chain", "0.5",
                               "--val-temperature", "0"]) == 0
    chain_meta = read_info(tmp_path / "chain" / "final.safetensors")["meta"]
    assert chain_meta["segments"][-1]["recipe"]["chain"] == 0.5
    # ... its validation MPJPE and raw / EMA choice at the temperature the weights ship with, said so
    assert "(temperature 0)" in capsys.readouterr().out and chain_meta["val_temperature"] == 0.0
    # a model in the window frame trains, resumes and runs the same way; the frame is in its file
    out3 = tmp_path / "run3"
    canon = ["--config", "mmd_tiny", "--set", "canonical=true", "--data", str(cache), "--out", str(out3),
             "--batch", "4", "--threads", "1", "--val-every", "2"]
    assert train.main(canon + ["--steps", "2", "--mirror", "0.5"]) == 0 and train.main(canon + ["--steps", "3"]) == 0
    assert read_info(out3 / "final.safetensors")["config"]["canonical"] is True
    assert read_info(out3 / "final.safetensors")["meta"]["steps"] == 3
    rec3 = Reconstructor(out3 / "final.safetensors", device="cpu")
    assert rec3.cfg.canonical and torch.isfinite(rec3.run(torch.zeros(20, 54), steps=2).local_rot).all()
    # --bf16 on a CPU without bf16 hardware trains in float32 and says so (autocast there is ~20x slower);
    # the recipe records what ran
    monkeypatch.setattr(train, "bf16_fallback_note", lambda device: "--bf16: no bf16 hardware here; float32")
    capsys.readouterr()
    assert train.main(canon + ["--steps", "4", "--bf16"]) == 0
    assert "no bf16 hardware here" in capsys.readouterr().out
    assert read_info(out3 / "final.safetensors")["meta"]["segments"][-1]["recipe"]["bf16"] is False


def test_segments_of_an_older_history_start_with_the_unrecorded_steps():
    hist = [{"step": 50, "loss": 1.0, "time": 9.0}, {"segment": {"lr": 2e-4}, "step": 100, "time": 10.0},
            {"segment": {"lr": 1e-4}, "step": 100, "time": 10.0}, {"segment": {"lr": 5e-5}, "step": 150}]
    assert train.segments(hist, 180) == [{"from_step": 0, "to_step": 100, "recipe": None},
                                         {"from_step": 100, "to_step": 150, "recipe": {"lr": 1e-4}},
                                         {"from_step": 150, "to_step": 180, "recipe": {"lr": 5e-5}}]
    assert train.segments([], 0) == [{"from_step": 0, "to_step": 0, "recipe": None}]


def test_cpu_seconds_are_the_recorded_process_time_else_the_wall_clock_times_threads():
    old = [{"segment": None, "step": 0, "time": 0.0}, {"step": 50, "loss": 1.0, "time": 600.0}]
    assert train.cpu_seconds(old, 2) == 1200.0  # before process time was recorded: the upper bound it always was
    # a resume records where it starts ("cpu" of the segment mark) and counts the process time from there, so a
    # stretch the process sat stopped (kill -STOP) adds wall-clock seconds but no CPU seconds
    resumed = old + [{"segment": {}, "step": 50, "time": 600.0, "cpu": 1200.0},
                     {"step": 100, "loss": 0.9, "time": 1800.0, "cpu": 1500.0}]
    assert train.cpu_seconds(resumed, 1) == 1500.0 and train.trained_seconds(resumed) == 1800.0
    assert train.cpu_seconds([], 1) == 0.0
    meta = train.run_meta({"threads": 1}, ["bandai2"], 100, 30.0, {}, resumed)
    assert (meta["train_minutes"], meta["cpu_hours"]) == (30.0, round(1500 / 3600, 2))


def test_lr_scale_puts_a_prefix_in_its_own_group_at_its_factor():
    model = build_denoiser(named_config("mmd_tiny", refine=1))
    opt = train.make_optimizer(model, 1e-3, 0.0, train.parse_lr_scale(["refine.=10"]))
    rest, grown = opt.param_groups
    names = {id(p): n for n, p in model.named_parameters()}
    assert rest["lr_scale"] == 1.0 and grown["lr_scale"] == 10.0
    assert {names[id(p)] for p in grown["params"]} == {n for n, _ in model.named_parameters() if n.startswith("refine.")}
    assert len(rest["params"]) + len(grown["params"]) == len(list(model.parameters()))
    assert len(train.make_optimizer(model, 1e-3).param_groups) == 1
    with pytest.raises(ValueError, match="no parameter is named skip_out"):
        train.make_optimizer(model, 1e-3, lr_scale={"skip_out.": 2.0})
    for bad in (["refine."], ["refine.=0"], ["=2"], ["refine.=x"]):
        with pytest.raises(ValueError):
            train.parse_lr_scale(bad)


def test_cfg_name_is_the_name_or_the_nearest_name_with_the_overrides_that_build_it():
    assert train.cfg_name(named_config("mmd_mid_skip")) == "mmd_mid_skip"
    cfg = named_config("mmd_mid_skip", canonical=True, overlap=32)
    name = train.cfg_name(cfg)
    assert name.startswith("mmd_mid_skip --set ")  # a resumed canonical run is no longer just "mmd"
    base, _, sets = name.partition(" --set ")
    assert named_config(base, **train.config_overrides(sets.split())) == cfg  # it rebuilds exactly this network


def test_learning_rate_warms_up_then_decays_to_the_floor():
    lr = train.learning_rate
    assert lr(0.0, 0, 1e-3, 100, "cosine") == pytest.approx(1e-5)          # step 1 of 100 warm-up steps
    assert lr(0.0, 99, 1e-3, 100, "cosine") == pytest.approx(1e-3)
    assert lr(0.5, 500, 1e-3, 100, "cosine") == pytest.approx(1e-3 * (0.02 + 0.98 * 0.5))
    assert lr(1.0, 900, 1e-3, 100, "cosine") == pytest.approx(2e-5)        # 2 % of the peak at the budget
    assert lr(3.0, 900, 1e-3, 100, "cosine") == pytest.approx(2e-5)        # and stays there
    assert lr(0.7, 900, 1e-3, 100, "constant") == 1e-3
    with pytest.raises(ValueError):
        lr(0.1, 1, 1e-3, 0, "linear")


def test_sampler_timesteps_are_the_few_step_samplers():
    from model.nn.diffusion import Diffusion
    d = Diffusion()
    g = torch.Generator().manual_seed(0)
    t = d.training_timesteps(4000, "sampler", 5, generator=g)
    assert set(t.tolist()) == {800, 600, 400, 200, 0}
    t = d.training_timesteps(4000, "sampler", 5, spread=10, generator=g)
    assert t.min() >= 0 and t.max() <= 810 and len(set(t.tolist())) > 5
    assert all(min(abs(x - c) for c in (800, 600, 400, 200, 0)) <= 10 for x in t.tolist())
    u = d.training_timesteps(4000, "uniform", generator=g)
    assert u.min() >= 0 and u.max() <= 999 and len(set(u.tolist())) > 500
    with pytest.raises(ValueError):
        d.training_timesteps(4, "nearby")


def test_fk_loss_is_zero_at_the_target_and_pulls_towards_it():
    from model.body import features
    n = 2 * 16
    torch.manual_seed(0)
    x0 = features.pose_to_6d(torch.linalg.qr(torch.randn(n, 22, 3, 3))[0] * torch.tensor([1., 1., 1.])).reshape(2, 16, 132)
    mean, std = torch.zeros(132), torch.ones(132)
    aux = train.fk_loss(mean, std, w_pos=1.0, w_vel=0.1)
    assert aux(x0, x0).item() == pytest.approx(0.0, abs=1e-6)
    pred = (x0 + 0.05 * torch.randn_like(x0)).requires_grad_(True)
    loss = aux(pred, x0)
    loss.backward()
    assert loss.item() > 0 and torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0
    # the hand term sees only the head -> wrist vectors: a turn of a leg leaves it at zero
    hand = train.fk_loss(mean, std, w_pos=0.0, w_vel=0.0, w_hand=1.0)
    from model.body import features as Fe
    from model.geom.rotations import axis_angle_to_matrix
    legs = Fe.pose_from_6d(x0).clone()
    legs[..., 4, :, :] = axis_angle_to_matrix(torch.tensor([0.7, 0.0, 0.0])) @ legs[..., 4, :, :]
    assert hand(Fe.pose_to_6d(legs), x0).item() == pytest.approx(0.0, abs=1e-6)
    arm = Fe.pose_from_6d(x0).clone()
    arm[..., 18, :, :] = axis_angle_to_matrix(torch.tensor([0.0, 0.7, 0.0])) @ arm[..., 18, :, :]
    assert hand(Fe.pose_to_6d(arm), x0).item() > 1e-3
    # the head term sees every joint from the head: a knee moves the foot under it; the head's own turn
    # (a leaf of the 22 joints) moves nothing
    head = train.fk_loss(mean, std, w_pos=0.0, w_vel=0.0, w_head=1.0)
    assert head(Fe.pose_to_6d(legs), x0).item() > 1e-3
    nod = Fe.pose_from_6d(x0).clone()
    nod[..., 15, :, :] = axis_angle_to_matrix(torch.tensor([0.5, 0.0, 0.0])) @ nod[..., 15, :, :]
    assert head(Fe.pose_to_6d(nod), x0).item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("canonical", [False, True])
def test_window_metrics_of_a_perfect_denoiser_are_zero(tmp_path, samples_dir, canonical):
    from model.body.canonical import model_frame
    from model.nn.diffusion import Diffusion
    cache = tmp_path / "cache"
    dataset.build_cache(sorted(samples_dir.glob("*.bvh"))[:2], cache, progress=False)
    stems = [p.stem for p in (cache / "takes").glob("*.npz")]
    batches = train.metric_windows(cache, stems, window=32, n=32)
    sparse, pose = batches[0]
    seen = model_frame(canonical, sparse, pose)[1]  # what a canonical model predicts: the body-centred pose
    mean, std = seen.reshape(-1, 132).mean(0), seen.reshape(-1, 132).std(0).clamp_min(1e-2)
    target = (seen - mean) / std

    class Perfect(torch.nn.Module):
        cfg = ModelConfig(canonical=canonical)

        def forward(self, x, t, sp):
            return target
    m = train.window_metrics(Perfect(), Diffusion(), batches, mean, std, "cpu")
    assert m["mpjpe"] < 1e-3 and m["mpjre"] < 1e-2
    # per step: every step's x0 is perfect; at temperature 0 the first step is fed zeros, the later ones the
    # noiseless posterior means, smaller than the forward process's noisy x_t
    steps = train.window_metrics(Perfect(), Diffusion(), batches, mean, std, "cpu", temperature=0.0, per_step=True)
    assert [s["t"] for s in steps["steps"]] == [800, 600, 400, 200, 0]
    assert all(s["mpjpe"] < 1e-3 for s in steps["steps"]) and steps["steps"][0]["x_rms"] == 0.0
    assert all(s["x_rms"] < s["forward_rms"] for s in steps["steps"][1:3])
    noisy = train.window_metrics(Zero(), Diffusion(), batches, mean, std, "cpu")
    assert noisy["mpjpe"] > 1.0


class Zero(torch.nn.Module):
    cfg = ModelConfig()

    def forward(self, x, t, sp):
        return torch.zeros_like(x)


@pytest.mark.slow
def test_gpu_run_script_trains_from_a_compact_kit(tmp_path, samples_dir):
    """model/train/gpu_run.sh end to end on the CPU (tiny config, the pure-torch scan a GPU without
    mamba_ssm takes): unpack the kit, train, export into $OUT."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from model.corpus import compact

    root = Path(__file__).resolve().parents[2]
    cache = tmp_path / "cache"
    dataset.build_cache(sorted(samples_dir.glob("*.bvh")), cache, progress=False)
    kit = tmp_path / "kit.npz"
    compact.pack(cache, sorted(p.stem for p in (cache / "takes").glob("*.npz")), kit)
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "OUT": str(out), "KIT": str(kit), "WORK": str(tmp_path / "work"), "CONFIG": "mmd_tiny",
           "DEVICE": "cpu", "BATCH": "4", "STEPS": "2", "MINUTES": "5", "SHARE": "", "DATASETS": "bandai2",
           "PYTHON": sys.executable, "OMP_NUM_THREADS": "1", "SET": 'scan_path="torch"'}
    res = subprocess.run(["bash", str(root / "model" / "train" / "gpu_run.sh")], cwd=root, env=env,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert read_info(out / "gpu_weights.safetensors")["meta"]["steps"] == 2
    assert (out / "loss.png").is_file() and "trained 2 steps" in (out / "train.log").read_text()
    assert json.loads((out / "config.json").read_text())["config"]["scan_path"] == "torch"


def test_ema_is_the_moving_average_of_every_float_tensor():
    from model.train.loop import EMA
    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    ema = EMA(net, 0.9)
    start = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    net.train()(torch.randn(4, 3))  # moves the running stats and the (integer) batch counter
    ema.update(net)
    for k, v in net.state_dict().items():
        want = 0.9 * start[k] + 0.1 * v if v.dtype.is_floating_point else v
        assert torch.allclose(ema.shadow[k], want, atol=1e-6), k
    assert ema.shadow["1.num_batches_tracked"].item() == 1
