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
    "Trained on the Bandai Namco Research Motion Datasets 1 and 2 (Bandai Namco Research Inc., CC BY-NC 4.0, "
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
                 meta: dict | None = None, dtype: torch.dtype | None = None) -> Path:
    """Write NAME.safetensors + NAME.json. ``dtype`` (e.g. torch.float16, for the bundled file: half the
    bytes) stores the network's floating-point tensors in it; loading copies them into float32 parameters.
    The normalisation stays float32."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: (v.to(dtype) if dtype is not None and v.is_floating_point() else v).detach().cpu().contiguous()
               for k, v in model.state_dict().items()}
    tensors["norm.mean"] = mean.detach().cpu().float().contiguous()
    tensors["norm.std"] = std.detach().cpu().float().contiguous()
    info = {"config": config.to_dict(), "meta": meta or {}}
    save_file(tensors, str(path), metadata={"mmd": json.dumps(info)})
    path.with_suffix(".json").write_text(json.dumps(info, indent=2) + "\n")
    return path


def _weights_error(path, msg: str) -> WeightsError:
    return WeightsError(msg, path=path)


def read_info(path: str | Path) -> dict:
    """Config and provenance of a weights file, without loading its tensors."""
    try:
        with safe_open(str(path), framework="pt") as f:
            md = f.metadata() or {}
    except FileNotFoundError:
        raise
    except Exception as e:  # safetensors raises its own SafetensorError (and OSError) for what is not one
        raise _weights_error(path, f"not a safetensors weights file ({type(e).__name__}: {e})") from None
    if "mmd" not in md:
        raise _weights_error(path, "not an MMD weights file (no 'mmd' metadata)")
    try:
        info = json.loads(md["mmd"])
    except RecursionError:
        raise _weights_error(path, "the 'mmd' metadata is nested too deeply") from None
    except ValueError as e:
        raise _weights_error(path, f"the 'mmd' metadata is not JSON ({e})") from None
    if not isinstance(info, dict) or not isinstance(info.get("config"), dict):
        raise _weights_error(path, "the 'mmd' metadata has no 'config' object")
    if not isinstance(info.get("meta", {}), dict):
        raise _weights_error(path, "the 'mmd' metadata's 'meta' is not an object")
    return info


# field: (type, smallest, largest) for the integer settings of a config in a weights file
_INT_FIELDS = {"latent": (1, 4096), "window": (4, 4096), "d_state": (1, 1024), "expand": (1, 16),
               "d_conv": (1, 64), "mlp_layers": (0, 64), "steps": (1, 1000)}
_BOOL_FIELDS = ("bidirectional", "spatial", "fused", "canonical")
_FLOAT_FIELDS = {"temperature": (0.0, 1.0)}


def config_from_info(info: dict, path: str | Path = "weights") -> ModelConfig:
    """The ModelConfig of a weights file's metadata, every field checked (WeightsError names the field)."""
    raw = info["config"]
    for k, (lo, hi) in _INT_FIELDS.items():
        if k in raw:
            v = raw[k]
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise WeightsError(f"must be an integer in {lo}..{hi}, got {str(v)[:40]}", path=path,
                                   field=f"config.{k}")
    for k in _BOOL_FIELDS:
        if k in raw and not isinstance(raw[k], bool):
            raise WeightsError(f"must be true or false, got {str(raw[k])[:40]}", path=path, field=f"config.{k}")
    for k, (lo, hi) in _FLOAT_FIELDS.items():
        v = raw.get(k, lo)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            raise WeightsError(f"must be a number in {lo:g}..{hi:g}, got {str(v)[:40]}", path=path, field=f"config.{k}")
    ov = raw.get("overlap")
    window = raw.get("window", ModelConfig.window)
    if ov is not None and (isinstance(ov, bool) or not isinstance(ov, int) or not 0 <= ov < window):
        raise WeightsError(f"must be null or an integer in 0..{window - 1} (frames), got {str(ov)[:40]}", path=path,
                           field="config.overlap")
    if "arch" in raw and raw["arch"] not in ("mmd", "mlp"):
        raise WeightsError(f"must be 'mmd' or 'mlp', got {str(raw['arch'])[:40]!r}", path=path, field="config.arch")
    if "scan_path" in raw and not isinstance(raw["scan_path"], str):
        raise WeightsError("must be a string", path=path, field="config.scan_path")
    if "blocks" in raw:
        b = raw["blocks"]
        if (not isinstance(b, list) or not 1 <= len(b) <= 64
                or any(isinstance(x, bool) or not isinstance(x, int) or not 0 <= x <= 64 for x in b)):
            raise WeightsError(f"must be a list of block counts (0..64), got {str(b)[:40]}", path=path,
                               field="config.blocks")
    cfg = ModelConfig.from_dict(raw)
    if cfg.arch == "mmd" and (len(cfg.blocks) != 5 or cfg.window % 4):
        raise WeightsError(f"an 'mmd' model needs 5 block counts and a window divisible by 4, got blocks "
                           f"{cfg.blocks}, window {cfg.window}", path=path, field="config")
    return cfg


def _check_tensor(path, name: str, t: Tensor, want: Tensor) -> None:
    if tuple(t.shape) != tuple(want.shape):
        raise WeightsError(f"tensor {name!r} has shape {tuple(t.shape)}, the config needs {tuple(want.shape)}",
                           path=path)
    if want.is_floating_point():
        if not t.is_floating_point():
            raise WeightsError(f"tensor {name!r} is {str(t.dtype).replace('torch.', '')}, expected floating point",
                               path=path)
        bad = int((~torch.isfinite(t)).sum())
        if bad:
            raise WeightsError(f"tensor {name!r} holds {bad} NaN/inf value(s) of {t.numel()}", path=path)


def load_weights(path: str | Path | None = None, device: str = "cpu") -> Checkpoint:
    """Load and check a weights file: its config (every field), the normalisation (finite, std > 0) and every
    tensor against the network that config builds (names, shapes, dtypes, finite). WeightsError otherwise."""
    from ..body.features import POSE_DIM

    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(2, "weights file not found", str(path))
    info = read_info(path)
    cfg = config_from_info(info, path)
    try:
        tensors = load_file(str(path), device="cpu")
    except Exception as e:  # SafetensorError: a header that lies about its tensors, a truncated file
        raise _weights_error(path, f"cannot read the tensors ({type(e).__name__}: {e})") from None
    norm = {}
    for k in ("norm.mean", "norm.std"):
        if k not in tensors:
            raise _weights_error(path, f"no {k!r} tensor (the pose normalisation)")
        t = tensors.pop(k)
        _check_tensor(path, k, t, torch.zeros(POSE_DIM))
        norm[k] = t.float()
    if not bool((norm["norm.std"] > 0).all()):
        i = int((norm["norm.std"] <= 0).nonzero()[0, 0])
        raise _weights_error(path, f"tensor 'norm.std' must be positive everywhere, value {i} is "
                             f"{float(norm['norm.std'][i]):g}")
    try:
        model = build_denoiser(cfg)
    except (ValueError, TypeError, RuntimeError, ZeroDivisionError) as e:
        raise WeightsError(f"the config does not build a network ({type(e).__name__}: {e})", path=path,
                           field="config") from None
    want = model.state_dict()
    missing = [k for k in want if k not in tensors]
    unexpected = [k for k in tensors if k not in want]
    if missing or unexpected:
        raise _weights_error(path, f"weights do not match config {cfg.arch} (missing {missing[:3]}, "
                             f"unexpected {unexpected[:3]})")
    for k, w in want.items():
        _check_tensor(path, k, tensors[k], w)
    model.load_state_dict(tensors, strict=True)
    model.to(device).eval()
    return Checkpoint(model, cfg, norm["norm.mean"].to(device), norm["norm.std"].to(device), info.get("meta", {}))
