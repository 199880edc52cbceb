"""Weights on disk: safetensors for tensors, JSON for everything else (no pickle anywhere).

A weights file `NAME.safetensors` holds the denoiser's state dict plus `norm.mean` / `norm.std`
(the 132-D pose normalisation) and, in its metadata, the model config and provenance as JSON.
A human-readable copy of that JSON sits beside it as `NAME.json`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, safe_open, save_file

from ..errors import WeightsError
from .network import ModelConfig, build_denoiser
from ..paths import ASSETS_DIR

Tensor = torch.Tensor

DEFAULT_WEIGHTS = ASSETS_DIR / "mmd_weights.safetensors"
LICENCE_NOTE = (
    "Trained on the Bandai Namco Research Motion Dataset 2 (Bandai Namco Research Inc., CC BY-NC 4.0, "
    "https://github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset). "
    "These weights are for non-commercial use only."
)


@dataclass
class Checkpoint:
    model: torch.nn.Module
    config: ModelConfig
    mean: Tensor
    std: Tensor
    meta: dict = field(default_factory=dict)


def save_weights(path: str | Path, model: torch.nn.Module, config: ModelConfig, mean: Tensor, std: Tensor,
                 meta: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tensors["norm.mean"] = mean.detach().cpu().float().contiguous()
    tensors["norm.std"] = std.detach().cpu().float().contiguous()
    info = {"config": config.to_dict(), "meta": meta or {}}
    save_file(tensors, str(path), metadata={"mmd": json.dumps(info)})
    path.with_suffix(".json").write_text(json.dumps(info, indent=2) + "\n")
    return path


def read_info(path: str | Path) -> dict:
    """Config and provenance of a weights file, without loading its tensors."""
    with safe_open(str(path), framework="pt") as f:
        md = f.metadata() or {}
    if "mmd" not in md:
        raise WeightsError(f"{path}: not an MMD weights file (no 'mmd' metadata)")
    return json.loads(md["mmd"])


def load_weights(path: str | Path | None = None, device: str = "cpu") -> Checkpoint:
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}")
    info = read_info(path)
    cfg = ModelConfig.from_dict(info["config"])
    tensors = load_file(str(path), device="cpu")
    mean, std = tensors.pop("norm.mean"), tensors.pop("norm.std")
    model = build_denoiser(cfg)
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise WeightsError(f"{path}: weights do not match config {cfg.arch} (missing {missing[:3]}, unexpected {unexpected[:3]})")
    model.to(device).eval()
    return Checkpoint(model, cfg, mean.to(device), std.to(device), info.get("meta", {}))
