"""Reconstruct a whole recording: sparse features for N frames -> SMPL motion for N frames.

Short inputs are padded by repeating the first frame (as the protocol does). Long inputs are cut
into windows that overlap by ``overlap`` frames; windows run in batches (so memory stays bounded for
hour-long recordings) and are cross-faded linearly over the overlaps in 6D, then orthonormalised.
Each window draws its noise from its own generator seeded by (seed, window index), so the result
does not depend on the batch size or device order.
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable

import torch

from ..errors import InputError, OptionError, WeightsError
from ..body import features
from ..body.motion import Motion
from ..body import skeleton
from ..body.canonical import model_frame, pose_from_model_frame
from .diffusion import Diffusion
from .network import ModelConfig, build_denoiser, named_config
from .weights import DEFAULT_WEIGHTS, Checkpoint, load_weights

Tensor = torch.Tensor


class Cancelled(Exception):
    """Raised by Reconstructor.run when its cancel event is set."""


def available_devices() -> list[str]:
    devs = ["cpu"]
    if torch.cuda.is_available():
        devs.append("cuda")
    return devs


def resolve_device(device: str | None = "auto") -> str:
    """The one device resolver: 'auto' (also '', 'prefs', any case) -> 'cuda' when torch sees a GPU, else
    'cpu'; 'cpu', 'cuda', 'cuda:N' are checked against what is available here (OptionError if not)."""
    d = (device or "auto").strip().lower()
    if d in ("auto", "prefs"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if d == "cpu":
        return d
    if d == "cuda" or (d.startswith("cuda:") and d[5:].isdigit()):
        if not torch.cuda.is_available() or (d != "cuda" and int(d[5:]) >= torch.cuda.device_count()):
            raise OptionError(f"device {device!r} is not available here (available: {', '.join(available_devices())})")
        return d
    raise OptionError(f"device must be auto, cpu or cuda, got {device!r}")


class Reconstructor:
    """A loaded denoiser plus everything needed to turn sparse tracking into SMPL motion."""

    fps = 60.0

    def __init__(self, weights: str | Path | None = None, device: str = "auto",
                 checkpoint: Checkpoint | None = None):
        self.device = resolve_device(device)
        ckpt = checkpoint if checkpoint is not None else load_weights(weights or DEFAULT_WEIGHTS, self.device)
        self.weights_source = str(weights or DEFAULT_WEIGHTS) if checkpoint is None else "checkpoint"
        self.model = ckpt.model.to(self.device).eval()
        self.cfg: ModelConfig = ckpt.config
        self.mean, self.std = ckpt.mean.to(self.device), ckpt.std.to(self.device)
        self.meta = ckpt.meta
        self.diffusion = Diffusion()
        self.rest = skeleton.rest_joints("male")

    @classmethod
    def random(cls, config: dict | str | None = None, seed: int = 0, device: str = "cpu") -> "Reconstructor":
        """An untrained model (tests, plumbing): config is a name from network.CONFIGS or a dict."""
        if config is None or isinstance(config, str):
            cfg = named_config(config or "mmd_tiny")
        else:
            cfg = ModelConfig.from_dict(config)
        torch.manual_seed(seed)
        model = build_denoiser(cfg)
        ckpt = Checkpoint(model, cfg, torch.zeros(features.POSE_DIM), torch.ones(features.POSE_DIM),
                          {"note": "random weights"})
        return cls(device=device, checkpoint=ckpt)

    @property
    def config(self) -> dict:
        return self.cfg.to_dict()

    def window_starts(self, n: int, overlap: int) -> list[int]:
        T = self.cfg.window
        if n <= T:
            return [0]
        stride = T - overlap
        starts = list(range(0, n - T, stride))
        starts.append(n - T)
        return starts

    def run(self, sparse: Tensor, *, steps: int | None = None, seed: int = 0, overlap: int | None = None,
            sampler: str = "ddpm", temperature: float | None = None, batch_windows: int = 16,
            progress: Callable[[int, int], None] | None = None,
            cancel: threading.Event | None = None) -> Motion:
        """sparse (N, 54) at 60 fps -> Motion with N frames (joint positions included).

        ``temperature`` scales the sampler's noise (the initial sample and every ancestral step), default
        the weights' own (ModelConfig.temperature): 1 is the trained diffusion, a different motion per
        seed; lower trades that variety for accuracy; 0 gives one result whatever the seed.
        """
        if sparse.dim() != 2 or sparse.shape[1] != features.SPARSE_DIM:
            raise InputError(f"sparse input must be (N, {features.SPARSE_DIM}), got {tuple(sparse.shape)}")
        n = sparse.shape[0]
        if n < 1:
            raise InputError("sparse input has no frames")
        if not torch.isfinite(sparse).all():
            raise InputError("sparse input contains NaN or infinite values")
        T = self.cfg.window
        steps = steps or self.cfg.steps
        overlap = self.cfg.default_overlap() if overlap is None else int(overlap)
        if not 0 <= overlap < T:
            raise OptionError(f"overlap must be in 0..{T - 1} frames, got {overlap}")
        temperature = self.cfg.temperature if temperature is None else temperature
        if not 0.0 <= float(temperature) <= 1.0:
            raise OptionError(f"temperature must be in 0..1, got {temperature}")
        sparse = sparse.float()
        pad = max(0, T - n)
        if pad:
            sparse = torch.cat([sparse[:1].expand(pad, -1), sparse], dim=0)
        total = sparse.shape[0]
        starts = self.window_starts(total, overlap)
        ramp = self._blend_weights(T, overlap)
        acc = torch.zeros(total, features.POSE_DIM)
        wsum = torch.zeros(total)
        done = 0
        if progress:
            progress(0, len(starts))
        for b0 in range(0, len(starts), batch_windows):
            if cancel is not None and cancel.is_set():
                raise Cancelled()
            batch = starts[b0:b0 + batch_windows]
            win, _, turn = model_frame(self.cfg.canonical, torch.stack([sparse[s:s + T] for s in batch]))
            noise = torch.stack([self._window_noise(seed, b0 + i, steps) for i in range(len(batch))], dim=1)
            if temperature != 1.0:
                noise = noise * float(temperature)
            x0 = self.diffusion.sample(self.model, win.to(self.device), features.POSE_DIM, steps=steps,
                                       sampler=sampler, noise=noise)
            pose = pose_from_model_frame((x0 * self.std + self.mean).float().cpu(), turn)
            for i, s in enumerate(batch):
                w = ramp.clone()
                if s == 0:
                    w[:overlap] = 1.0
                if s + T == total:
                    w[T - overlap:] = 1.0
                acc[s:s + T] += pose[i] * w[:, None]
                wsum[s:s + T] += w
            done += len(batch)
            if progress:
                progress(done, len(starts))
        pose6d = (acc / wsum[:, None])[pad:]
        out = self._finish(pose6d, sparse[pad:])
        self._check_output(out)
        return out

    def _check_output(self, out: Motion) -> None:
        """The model's output is checked before anyone writes it: NaN/inf means broken weights (load_weights
        refuses non-finite tensors, so this is weights that overflow), never an animation to ship."""
        bad = ~(torch.isfinite(out.local_rot).flatten(1).all(1) & torch.isfinite(out.trans).all(1))
        if bool(bad.any()):
            first = int(bad.nonzero()[0, 0])
            raise WeightsError(f"the model's output holds NaN/inf in {int(bad.sum())} of {bad.numel()} frames "
                               f"(first: frame {first}); these weights do not work", path=self.weights_source)

    @staticmethod
    def _blend_weights(T: int, overlap: int) -> Tensor:
        w = torch.ones(T)
        if overlap:
            r = (torch.arange(overlap, dtype=torch.float32) + 1) / (overlap + 1)
            w[:overlap] = r
            w[T - overlap:] = r.flip(0)
        return w

    def _window_noise(self, seed: int, index: int, steps: int) -> Tensor:
        g = torch.Generator().manual_seed(int(seed) * 1_000_003 + index)
        return torch.randn(steps, self.cfg.window, features.POSE_DIM, generator=g)

    def _finish(self, pose6d: Tensor, sparse: Tensor, chunk: int = 20000) -> Motion:
        n = pose6d.shape[0]
        local = torch.empty(n, skeleton.NUM_JOINTS, 3, 3)
        trans = torch.empty(n, 3)
        joints = torch.empty(n, skeleton.NUM_JOINTS, 3)
        head = features.head_position(sparse)
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            lr = features.pose_from_6d(pose6d[a:b])
            tr = features.root_from_head(lr, head[a:b], self.rest)
            local[a:b], trans[a:b] = lr, tr
            joints[a:b] = skeleton.forward_kinematics(lr, tr, self.rest)[0]
        return Motion(local, trans, self.fps, source="mmd", joints=joints)
