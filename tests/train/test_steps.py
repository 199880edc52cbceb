"""model.train.steps: each sampler step's error on fixed windows, from a weights file."""
import json

from model.corpus import dataset
from model.nn.network import build_denoiser, named_config
from model.nn.weights import save_weights
from model.train import steps

import torch


def test_the_report_has_a_row_per_sampler_step_and_the_result_is_the_last(tmp_path, samples_dir, capsys):
    cache = tmp_path / "cache"
    dataset.build_cache(sorted(samples_dir.glob("*.bvh")), cache, progress=False)
    torch.manual_seed(0)
    cfg = named_config("mmd_tiny", temperature=0.0)
    w = save_weights(tmp_path / "w.safetensors", build_denoiser(cfg), cfg, torch.zeros(132), torch.ones(132), {})
    out = tmp_path / "steps.json"
    split = next(s for s in ("val", "train") if steps.main([str(w), "--data", str(cache), "--datasets", "bandai2",
                                                              "--split", s, "--windows", "4", "--json", str(out)]) == 0)
    r = json.loads(out.read_text())
    assert r["temperature"] == 0.0 and [s["t"] for s in r["steps"]] == [800, 600, 400, 200, 0]
    assert abs(r["steps"][-1]["mpjpe"] - r["mpjpe"]) < 1e-9  # the sampler returns the last step's x0
    assert r["steps"][0]["x_rms"] == 0.0
    printed = capsys.readouterr().out
    assert f"temperature 0, MPJPE {r['mpjpe']:.3f} cm on 4 {split} windows" in printed and printed.count("t ") >= 5
    # a missing weights file: one line, no traceback
    assert steps.main([str(tmp_path / "none.safetensors"), "--data", str(cache)]) == 1
    assert "error: " in capsys.readouterr().err
