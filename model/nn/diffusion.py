"""Gaussian diffusion over normalised 6D poses: cosine schedule, x0-prediction, respaced sampling.

Training regresses x0 (MSE) at timesteps drawn either uniformly from the 1000-step schedule (the
authors' recipe) or from the few timesteps the K-step sampler visits (``timesteps="sampler"``, optionally
spread by +-``spread`` around each): at a CPU budget the second converges ~2x faster per step, because
every update is spent on the inputs the model will actually see at inference. ``chain=P`` goes one step
further: a fraction P of the windows gets the input the K-step sampler at temperature 0 would feed the
model at that step (zeros at the first, then the posterior mean of each step from the model's own x0
prediction, computed without gradient), not the forward process's noisy x0. Sampling uses K of
those steps (K = 5 gives timesteps 800, 600, 400, 200, 0) as ancestral DDPM on the respaced schedule,
or deterministic DDIM (eta = 0). Randomness comes only from the generators passed in, so a run is
reproducible from its seed.
"""
from __future__ import annotations

import math
from typing import Callable

import torch
from ..errors import OptionError

Tensor = torch.Tensor
Denoiser = Callable[[Tensor, Tensor, Tensor], Tensor]  # (x_t, t, sparse) -> x0

NUM_TIMESTEPS = 1000


def cosine_alphas_cumprod(num_steps: int = NUM_TIMESTEPS, s: float = 0.008, max_beta: float = 0.999) -> Tensor:
    """alpha-bar_t of Nichol & Dhariwal's cosine schedule, through betas clipped at max_beta (float64)."""
    f = lambda t: math.cos((t / num_steps + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    betas = torch.tensor([min(1 - f(i + 1) / f(i), max_beta) for i in range(num_steps)], dtype=torch.float64)
    return torch.cumprod(1 - betas, dim=0)


def respaced_timesteps(k: int, num_steps: int = NUM_TIMESTEPS) -> list[int]:
    """K evenly spaced timesteps, descending, ending at 0: k=5 -> [800, 600, 400, 200, 0]."""
    if not 1 <= k <= num_steps:
        raise OptionError(f"sampling steps must be in 1..{num_steps}, got {k}")
    return sorted({round(i * num_steps / k) for i in range(k)}, reverse=True)


class Diffusion:
    def __init__(self, num_steps: int = NUM_TIMESTEPS):
        self.num_steps = num_steps
        self.alphas_cumprod = cosine_alphas_cumprod(num_steps)

    # ------------------------------------------------------------------ training
    def q_sample(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        ab = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype).view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def training_timesteps(self, b: int, mode: str = "uniform", sampler_steps: int = 5, spread: int = 0,
                           generator: torch.Generator | None = None) -> Tensor:
        """(b,) long timesteps: uniform in 0..T-1, or one of the K-step sampler's timesteps +- spread."""
        if mode == "uniform":
            return torch.randint(0, self.num_steps, (b,), generator=generator)
        if mode != "sampler":
            raise OptionError(f"timestep mode must be 'uniform' or 'sampler', got {mode!r}")
        ts = torch.tensor(respaced_timesteps(sampler_steps, self.num_steps))
        t = ts[torch.randint(0, len(ts), (b,), generator=generator)]
        if spread:
            t = t + torch.randint(-spread, spread + 1, (b,), generator=generator)
        return t.clamp(0, self.num_steps - 1)

    def training_loss(self, model: Denoiser, x0: Tensor, sparse: Tensor, generator: torch.Generator | None = None,
                      *, timesteps: str = "uniform", sampler_steps: int = 5, spread: int = 0, chain: float = 0.0,
                      aux: Callable[[Tensor, Tensor], Tensor] | None = None) -> Tensor:
        """MSE between the model's x0 prediction and x0 (+ ``aux(pred, x0)``, e.g. FK position terms)."""
        b = x0.shape[0]
        t = self.training_timesteps(b, timesteps, sampler_steps, spread, generator).to(x0.device)
        noise = torch.randn(x0.shape, generator=generator, device="cpu", dtype=x0.dtype).to(x0.device)
        x_t = self.q_sample(x0, t, noise)
        if chain:
            if timesteps != "sampler" or spread:
                raise OptionError("chain needs timesteps='sampler' without spread (the sampler's own timesteps)")
            pick = (torch.rand(b, generator=generator) < chain).to(x0.device)
            if pick.any():  # x_t is q_sample's own new tensor: overwritten in place
                x_t[pick] = self.sampler_inputs(model, sparse[pick], t[pick], x0.shape[-1], sampler_steps).to(x_t.dtype)
        pred = model(x_t, t, sparse)
        loss = torch.mean((pred.float() - x0) ** 2)
        if aux is not None:
            loss = loss + aux(pred.float(), x0)
        return loss

    @torch.no_grad()
    def sampler_inputs(self, model: Denoiser, sparse: Tensor, t: Tensor, pose_dim: int, steps: int = 5) -> Tensor:
        """(B, T, pose_dim) float32 x_t that the K-step sampler at temperature 0 feeds the model at each
        window's timestep ``t`` (B,), one of its own: zeros at the first step, then each step's posterior mean
        from the model's x0 prediction. The windows share the chain up to the deepest step any of them needs."""
        ts = respaced_timesteps(steps, self.num_steps)
        depth = torch.tensor([ts.index(int(v)) for v in t.tolist()], device=t.device)
        x = torch.zeros(sparse.shape[:2] + (pose_dim,), device=sparse.device)
        for i in range(int(depth.max()) if len(depth) else 0):
            live = depth > i
            x_i = x[live]
            tt = torch.full((len(x_i),), ts[i], dtype=torch.long, device=t.device)
            x0 = model(x_i.to(sparse.dtype), tt, sparse[live]).float()
            c0, ct, _ = self.posterior(ts[i], ts[i + 1])
            x[live] = c0 * x0 + ct * x_i
        return x

    def posterior(self, t: int, t_prev: int) -> tuple[float, float, float]:
        """q(x_prev | x_t, x0) of the respaced chain: x_prev = c0 x0 + ct x_t + sqrt(var) noise."""
        ab, ab_prev = float(self.alphas_cumprod[t]), float(self.alphas_cumprod[t_prev])
        beta = 1 - ab / ab_prev
        return (math.sqrt(ab_prev) * beta / (1 - ab), math.sqrt(1 - beta) * (1 - ab_prev) / (1 - ab),
                beta * (1 - ab_prev) / (1 - ab))

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(self, model: Denoiser, sparse: Tensor, pose_dim: int, steps: int = 5, sampler: str = "ddpm",
               noise: Tensor | None = None, generator: torch.Generator | None = None,
               trace: list | None = None) -> Tensor:
        """Draw x0 for each window of ``sparse`` (B, T, 54) -> (B, T, pose_dim).

        ``noise`` (steps, B, T, pose_dim), if given, supplies the initial sample and the ancestral
        noise of every step (so each window's randomness can be fixed independently of batching).
        ``trace``, if given, gets (t, x_t, x0) of every step: what the model was fed and what it predicted.
        """
        if sampler not in ("ddpm", "ddim"):
            raise OptionError(f"sampler must be 'ddpm' or 'ddim', got {sampler!r}")
        ts = respaced_timesteps(steps, self.num_steps)
        b, T = sparse.shape[:2]
        shape = (b, T, pose_dim)
        if noise is None:
            noise = torch.randn((len(ts),) + shape, generator=generator, dtype=sparse.dtype, device="cpu")
        noise = noise.to(sparse.device, sparse.dtype)
        ab_all = self.alphas_cumprod
        x = noise[0]
        x0 = x
        for i, t in enumerate(ts):
            tt = torch.full((b,), t, dtype=torch.long, device=sparse.device)
            x0 = model(x, tt, sparse)
            if trace is not None:
                trace.append((t, x, x0))
            if i == len(ts) - 1:
                break
            ab, ab_prev = float(ab_all[t]), float(ab_all[ts[i + 1]])
            if sampler == "ddim":
                eps = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)
                x = math.sqrt(ab_prev) * x0 + math.sqrt(1 - ab_prev) * eps
            else:  # posterior q(x_prev | x_t, x0) of the respaced chain
                c0, ct, var = self.posterior(t, ts[i + 1])
                x = c0 * x0 + ct * x + math.sqrt(var) * noise[i + 1]
        return x0
