"""The benchmark harness runs end to end on tiny shapes and writes a complete JSON (not a speed test)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from helpers import ROOT


def _positive(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_quick_bench_writes_every_section(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    res = subprocess.run([sys.executable, "-m", "model.bench", "--quick", "--json", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out.read_text())
    assert (tmp_path / "bench.png").stat().st_size > 1000  # the plot, next to the JSON

    m = r["machine"]
    assert m["cpu"] and m["torch"] and _positive(m["threads"]) and _positive(m["logical_cores"])
    assert len(r["load"]["start"]["loadavg"]) == 3 and "end" in r["load"]

    scan_rows = r["tables"]["scan"]
    paths = {row["path"] for row in scan_rows}
    assert {"reference", "torch"} <= paths
    for row in scan_rows:
        assert _positive(row["fwd_ms"]) and _positive(row["fwd_speedup"])
        assert row["fwd_bwd_ms"] is None or _positive(row["fwd_bwd_ms"])
    assert {"temporal E1/D2", "spatial M"} <= {row["module"] for row in scan_rows}

    for name in ("mmd", "mmd_small", "agrol"):
        c = r["configs"][name]
        for key in ("poses_per_s", "latency_ms", "poses_per_s_bf16", "latency_ms_bf16"):
            assert _positive(c[key]), (name, key)
        for dtype in ("fp32", "bf16"):
            batches = r["throughput"][name][dtype]["batches"]
            assert [b["batch"] for b in batches] == [1, 2]
            assert all(_positive(b["poses_per_s"]) and _positive(b["ms"]) for b in batches)
    err = r["configs"]["mmd"]["bf16_vs_fp32"]
    assert err["rot_max_deg"] >= err["rot_mean_deg"] >= 0 and err["joint_max_mm"] >= 0

    peak = r["peak"]
    assert _positive(peak["matmul"]["fp32"]["gflops"]) and _positive(peak["matmul"]["bf16"]["gflops"])
    f = peak["flops"]["mmd"]
    assert _positive(f["matmul_conv_flops_per_window"]) and _positive(f["scan_flops_per_window"])
    assert all(_positive(row["fraction"]) for row in peak["fraction_of_limit"])

    train_rows = r["train"]
    assert [t["config"] for t in train_rows] == ["mmd_small", "mmd"]
    for t in train_rows:
        assert _positive(t["fp32_s_per_step"]) and _positive(t["bf16_s_per_step"]) and _positive(t["speedup_bf16"])
        assert _positive(t["bf16_unfused_s_per_step"]) and _positive(t["speedup_fused"])
        assert _positive(t["fp32_unfused_s_per_step"]) and _positive(t["speedup_fused_fp32"])
        assert 0.9 < t["grad_cosine_bf16_vs_fp32"] <= 1.0001  # bf16 rounding, same direction
    mem = r["memory"]
    assert mem["status"] == "ok", mem
    assert _positive(mem["peak_rss_mb"]) and mem["frames"] == 1000


@pytest.mark.slow
def test_cuda_request_without_a_gpu_says_so(tmp_path: Path) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA GPU is present: this checks the no-GPU fallback")
    out = tmp_path / "b.json"
    res = subprocess.run([sys.executable, "-m", "model.bench", "--quick", "--device", "cuda", "--only", "peak",
                          "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "CUDA was requested but is not available" in res.stdout
    r = json.loads(out.read_text())
    assert r["device_requested"] == "cuda" and r["machine"]["device"] == "cpu" and r["notes"]


@pytest.mark.skipif(not __import__("model.nn.ops.scan_cpu", fromlist=["x"]).available(), reason="no C compiler")
def test_kernel_ab_builds_a_revision_beside_the_current_kernel(tmp_path: Path, monkeypatch) -> None:
    """model.bench.kernel_ab at HEAD: both builds run the same shapes and agree (same source, same bits)."""
    from model.bench import kernel_ab

    monkeypatch.setattr(kernel_ab, "SHAPES", [(2, 1, 8, 40, 16, 3)])
    rows = kernel_ab.compare(kernel_ab.build_at("HEAD", tmp_path), repeats=1)
    assert [r["dtype"] for r in rows] == ["float32", "bfloat16"]
    assert all(r["old_ms"] > 0 and r["new_ms"] > 0 and r["max_abs_diff"] == 0 for r in rows)


@pytest.mark.slow
def test_train_ab_times_a_revision_and_the_working_tree(tmp_path: Path) -> None:
    """model.bench.train_ab at HEAD: the unpacked revision and the working tree each time a tiny step;
    the same code trains to the same bits."""
    from model.bench import train_ab

    old = train_ab.unpack("HEAD", tmp_path)
    assert (old / "model" / "nn" / "network.py").is_file()
    a, b = train_ab.time_tree(old, "mmd_tiny", 1), train_ab.time_tree(ROOT, "mmd_tiny", 1)
    assert a["mmd_tiny"]["s"] > 0 and b["mmd_tiny"]["s"] > 0
    assert a["mmd_tiny"]["hash"] == b["mmd_tiny"]["hash"]


@pytest.mark.slow
def test_train_cli_times_model_train_steps(tmp_path: Path, samples_dir: Path) -> None:
    """model.bench.train_cli: the marginal step time of model.train runs (the loop reports its own time)."""
    from model.bench import train_cli
    from model.corpus import dataset

    cache = tmp_path / "cache"
    dataset.build_cache(sorted(samples_dir.glob("*.bvh")), cache, progress=False)
    res = train_cli.measure(["mmd_tiny"], str(cache), 1, 3, threads=1, rounds=1, extra=["--datasets", "bandai2"])
    row = res["mmd_tiny"]
    assert row["steps"] == [1, 3] and len(row["rounds"]) == 1
    assert row["rounds"][0]["long_s"] > 0 and row["rounds"][0]["short_s"] > 0
    assert row["s_per_step"] == row["rounds"][0]["marginal_s_per_step"]
    with pytest.raises(ValueError, match="two step counts"):
        train_cli.measure(["mmd_tiny"], str(cache), 3, 3, threads=1, rounds=1)


def test_bf16_ratio_times_both_training_paths() -> None:
    """model.bench.bf16_ratio: one step of each path and each matmul, timed side by side in one process."""
    from model.bench import bf16_ratio
    res = bf16_ratio.measure("mmd_tiny", rounds=1, matmul_seconds=0.01)
    assert all(_positive(res["step_s"][k]) and _positive(res["matmul256_gflops"][k]) for k in ("fp32", "bf16"))
    assert res["step_ratio_bf16_over_fp32"] == pytest.approx(res["step_s"]["bf16"] / res["step_s"]["fp32"])
    assert isinstance(res["native_bf16_matmul"], bool)


def test_train_section_skips_emulated_bf16() -> None:
    """Without bf16 hardware the train section times fused against unfused fp32 (what model.train runs),
    not the emulated bf16 path; with it (or on CUDA), bf16 against fp32 as before."""
    from model.bench import bench
    from model.nn.network import named_config
    assert bench.default_train_paths("cpu", native_bf16=False) == ("fp32", "fp32_unfused")
    assert "bf16" in bench.default_train_paths("cpu", native_bf16=True)
    assert "bf16" in bench.default_train_paths("cuda", native_bf16=False)
    row, = bench.bench_train([("mmd_tiny", named_config("mmd_tiny"))], batch=2, repeats=1, warmup=0,
                             paths=("fp32", "fp32_unfused"))
    assert _positive(row["fp32_s_per_step"]) and _positive(row["fp32_unfused_s_per_step"])
    assert row["speedup_fused_fp32"] == pytest.approx(row["fp32_unfused_s_per_step"] / row["fp32_s_per_step"])
    assert "bf16_s_per_step" not in row and "bf16" in row["bf16_note"]
    with pytest.raises(ValueError, match="against fp32"):
        bench.bench_train([("mmd_tiny", named_config("mmd_tiny"))], batch=2, repeats=1, paths=("bf16",))


def test_step_profile_splits_a_step_and_times_variants_side_by_side(tmp_path: Path) -> None:
    from model.bench import step_profile
    out = tmp_path / "p.json"
    assert step_profile.main(["--config", "mmd_tiny", "--vary", "d_state=8", "--rounds", "1", "--batch", "2",
                              "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["seconds_per_step"]) == {"mmd_tiny", "d_state=8"} and all(map(_positive, r["seconds_per_step"].values()))
    assert r["ops"] and 0 < sum(o["share"] for o in r["ops"]) <= 1 + 1e-9
    assert r["bmm"] and all(_positive(b["gflops"]) for b in r["bmm"])
    for bad in ("d_sate=8", "d_state"):  # a misspelt key or no value: one usage error, no traceback
        with pytest.raises(SystemExit):
            step_profile.main(["--config", "mmd_tiny", "--vary", bad, "--rounds", "1"])


def test_detect_sweep_counts_what_it_reads_back():
    """model.bench.detect_sweep on the sample take: one recording per (convention, offsets), read right."""
    from model.mocap.io import load_motion
    from model.bench import detect_sweep

    sample = load_motion(ROOT / "assets" / "sample_take.bvh", fps=60.0)
    res = detect_sweep.sweep([("sample", sample)], ["unity", "openxr"], ["quest"],
                             progress=False)
    assert set(res) == {("unity", "quest"), ("openxr", "quest")}
    for row in res.values():
        assert row["takes"] == 1 and row["convention_wrong"] == 0 and row["offsets_wrong"] == 0 and row["silent"] == 0
