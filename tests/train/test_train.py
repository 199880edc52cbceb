"""Training end to end on the sample takes: a few steps, checkpoint, resume, export, load."""
import json

import pytest
import torch

from model.corpus import dataset

from model.train import loop as train
from model.nn.inference import Reconstructor
from model.nn.weights import read_info


@pytest.mark.slow
def test_train_resume_export(tmp_path, samples_dir):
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
    assert "CC BY-NC" in info["meta"]["licence"]
    assert json.loads((out / "final.json").read_text())["config"]["latent"] == 16
    rec = Reconstructor(out / "final.safetensors", device="cpu")
    res = rec.run(torch.zeros(20, 54), steps=2)
    assert torch.isfinite(res.local_rot).all()
    exported = train.export_checkpoint(out, tmp_path / "again.safetensors")
    assert read_info(exported)["meta"]["steps"] == 5
