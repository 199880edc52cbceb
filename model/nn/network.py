"""The MMD denoiser (Motion Mamba Diffusion) and the AGRoL-style MLP denoiser.

Read top to bottom: Mamba layer -> Temporal/Spatial Mamba Modules -> Motion Mamba Block -> stages of
the U-shape -> the denoiser. Every denoiser maps (noisy pose x_t, timestep t, sparse signal) -> x0.

Shapes: B batch, T frames in the window, D latent width of the stage, E = 2D Mamba inner width,
N = 16 SSM state size, G = number of scan directions (2 = bidirectional, 1 = forward only).
"""
from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from .ops import scan_cpu
from ..body.features import POSE_DIM, SPARSE_DIM
from .ops.scan import mamba_ssm_available, selective_scan

Tensor = torch.Tensor


@dataclass
class ModelConfig:
    """Architecture switches; defaults are the paper's best MMD model."""

    arch: str = "mmd"                      # "mmd" | "mlp"
    latent: int = 128                      # D
    window: int = 96                       # T
    blocks: list[int] = field(default_factory=lambda: [4, 2, 2, 2, 4])  # [E1, E2, M, D1, D2] MMBs
    bidirectional: bool = True             # False: forward-only TMM/SMM (ablation)
    spatial: bool = True                   # False: no SMM (ablation)
    d_state: int = 16
    expand: int = 2
    d_conv: int = 4
    mlp_layers: int = 1                    # feature-mapping MLP blocks before the U-shape
    steps: int = 5                         # sampling steps
    temperature: float = 1.0               # sampler noise scale used by default (Reconstructor.run)
    overlap: int | None = None             # window overlap (frames) used by default; None: window // 6
    scan_path: str = "auto"
    fused: bool = True                     # allow the fused no-grad inference forward (below)
    canonical: bool = False                # inputs/outputs in each window's body-centred frame (body.canonical)
    out_skip: bool = False                 # MMD only: the feature-mapping output also feeds pose_out (below)
    refine: int = 0                        # MMD only: per-frame MLP blocks on the U-shape's output (FrameRefine)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)

    def to_dict(self) -> dict:
        return asdict(self)

    def default_overlap(self) -> int:
        """Frames consecutive windows share at inference unless told: `overlap`, else window // 6."""
        return self.window // 6 if self.overlap is None else self.overlap


def config_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` strings (VALUE in JSON; a bare word is taken as a string) -> {key: value}, for --set and
    --vary. A key that is not a ModelConfig field or an item without ``=`` is a ValueError naming it."""
    out = {}
    for kv in items:
        k, eq, v = kv.partition("=")
        if not eq or not k:
            raise ValueError(f"{kv!r}: expected KEY=VALUE")
        if k not in ModelConfig.__dataclass_fields__:
            raise ValueError(f"{kv!r}: {k} is not a config key (known: {', '.join(ModelConfig.__dataclass_fields__)})")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def agrol_config(**overrides) -> ModelConfig:
    """The AGRoL MLP baseline: 12 blocks, latent 512, window 196."""
    base = dict(arch="mlp", latent=512, window=196, blocks=[12], mlp_layers=12)
    base.update(overrides)
    return ModelConfig(**base)


# ----------------------------------------------------------------------------- fused fast paths

# Without autograd, MambaLayer/MambaModule run a fused forward (same parameters, same outputs to float
# rounding; tests/nn/test_network_fast.py): on the CPU, per module, the compiled kernels of scan_cpu do the
# residual + RMSNorm of both directions in one pass, conv+SiLU in one, and dt_proj+softplus, the scan,
# the D skip and the SiLU(z) gate in one, with no tensor flips (direction 1 runs backwards in time
# inside the kernels) and one matmul for both out_projs and their sum; float32 or bf16 autocast. On
# CUDA with mamba_ssm: its fused selective_scan_fn, one call per direction. With autograd (training) on
# the CPU, dt_proj+softplus, the scan, the D skip and the gate run as one kernel pair with its backward
# (scan_cpu.scan_train; tests/nn/ops/test_scan_train_kernel.py). The one switch is per model:
# ModelConfig.fused (constructor) or fused_kernels(model, False) (temporarily) selects the plain forward
# (torch ops, with the compiled scan and conv + SiLU under autograd on the CPU unless scan_path is
# "torch" or "reference"): the reference for both fused paths.


@contextlib.contextmanager
def fused_kernels(model: nn.Module, enabled: bool) -> Iterator[None]:
    """Temporarily allow (True) or forbid (False) the fused kernels (the no-grad forward; in training the
    one-node mixer and the modules' pre-norm) in every Mamba layer of model: off, training runs the
    torch reference ops (the conv + SiLU kernel aside)."""
    layers = [m for m in model.modules() if isinstance(m, MambaLayer)]
    prev = [m.fused for m in layers]
    for m in layers:
        m.fused = bool(enabled)
    try:
        yield
    finally:
        for m, p in zip(layers, prev):
            m.fused = p


def _fused_mode(x: Tensor, layer: "MambaLayer") -> str | None:
    """'cpu' / 'cuda' when the layer's fused no-grad forward applies to x, else None."""
    scan_path, N = layer.scan_path, layer.N
    if not layer.fused or torch.is_grad_enabled():
        return None
    if x.device.type == "cpu":
        ok = scan_path in ("auto", "fast", "kernel") and scan_cpu.fused_usable(x, N)
        return "cpu" if ok else None
    if x.is_cuda and scan_path in ("auto", "cuda") and mamba_ssm_available():
        return "cuda"
    return None


def _cpu_autocast_dtype() -> torch.dtype:
    """bfloat16 inside CPU bf16 autocast (the in_proj matmul would cast to it anyway), else float32."""
    return torch.bfloat16 if scan_cpu.cpu_autocast_dtype() == torch.bfloat16 else torch.float32


# ----------------------------------------------------------------------------- building pieces

class RMSNorm(nn.Module):
    """RMSNorm with one weight vector per scan direction: x (G, ..., d)."""

    def __init__(self, groups: int, dim: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(groups, dim))

    def forward(self, x: Tensor) -> Tensor:
        w = self.weight.view(self.weight.shape[0], *([1] * (x.dim() - 2)), -1)
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * w


class GroupedLinear(nn.Module):
    """G independent linear maps applied as one batched matmul: (G, ..., i) -> (G, ..., o)."""

    def __init__(self, groups: int, fan_in: int, fan_out: int, bias: bool = True):
        super().__init__()
        bound = 1.0 / math.sqrt(fan_in)
        self.weight = nn.Parameter(torch.empty(groups, fan_in, fan_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(groups, 1, fan_out).uniform_(-bound, bound)) if bias else None

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape
        x2 = x.reshape(shape[0], -1, shape[-1])
        y = torch.baddbmm(self.bias, x2, self.weight) if self.bias is not None else torch.bmm(x2, self.weight)
        return y.reshape(*shape[:-1], y.shape[-1])


class MambaLayer(nn.Module):
    """G Mamba (S6) mixers of Gu & Dao run side by side, one per scan direction.

    Per direction: in_proj -> (x, z); depthwise causal conv1d(k=4) + SiLU on x; x_proj -> (dt, B, C);
    delta = softplus(dt_proj(dt)); selective scan with A = -exp(A_log) and skip D; y * SiLU(z); out_proj.
    Direction g > 0 sees the sequence time-flipped and its output is flipped back.
    """

    def __init__(self, d_model: int, groups: int, d_state: int = 16, expand: int = 2, d_conv: int = 4,
                 scan_path: str = "auto", fused: bool = True):
        super().__init__()
        self.G, self.d_model, self.N = groups, d_model, d_state
        self.fused = fused
        self.E = expand * d_model
        self.R = math.ceil(d_model / 16)
        self.scan_path = scan_path
        E, R, N, G = self.E, self.R, self.N, groups
        self.in_proj = GroupedLinear(G, d_model, 2 * E, bias=False)
        self.conv_weight = nn.Parameter(torch.empty(G * E, 1, d_conv).uniform_(-1 / math.sqrt(d_conv), 1 / math.sqrt(d_conv)))
        self.conv_bias = nn.Parameter(torch.empty(G * E).uniform_(-1 / math.sqrt(d_conv), 1 / math.sqrt(d_conv)))
        self.x_proj = GroupedLinear(G, E, R + 2 * N, bias=False)
        self.dt_proj = GroupedLinear(G, R, E, bias=True)
        with torch.no_grad():  # standard Mamba init: dt in [1e-3, 1e-1] log-uniformly
            self.dt_proj.weight.uniform_(-R ** -0.5, R ** -0.5)
            dt = torch.exp(torch.rand(G, 1, E) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3)).clamp_min(1e-4)
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.A_log = nn.Parameter(torch.log(torch.arange(1, N + 1, dtype=torch.float32)).repeat(G, E, 1))
        self.D = nn.Parameter(torch.ones(G, E))
        self.out_proj = GroupedLinear(G, E, d_model, bias=False)

    def forward(self, u: Tensor, flip_inside: bool = False) -> Tensor:
        """u: (G, B, L, d_model), already flipped for g > 0 -> (G, B, L, d_model).

        With ``flip_inside`` the groups g > 0 come and go in the original time order and the layer
        treats them as time-flipped itself: the same result as flipping them before and after.
        """
        mode = _fused_mode(u, self)
        if mode == "cpu":
            return self._forward_fused_cpu(u, 1 if flip_inside else self.G, sum_groups=False)
        if flip_inside and self.G > 1:
            u = torch.cat([u[:1], u[1:].flip(2)])
        y = self._forward_cuda(u) if mode == "cuda" else self._forward_plain(u)
        if flip_inside and self.G > 1:
            y = torch.cat([y[:1], y[1:].flip(2)])
        return y

    def _forward_fused_cpu(self, u: Tensor, reverse_from: int, sum_groups: bool) -> Tensor:
        """No-grad CPU forward through the compiled kernels; groups >= reverse_from run time-reversed.

        Returns (G, B, L, d_model), or with ``sum_groups`` the sum over groups (B, L, d_model) from one
        matmul over the groups' channels side by side (out_proj has no bias).
        """
        G, B, L, _ = u.shape
        E, R = self.E, self.R
        xz = self.in_proj(u)                                        # (G, B, L, 2E)
        x = scan_cpu.conv_silu(xz, E, self.conv_weight, self.conv_bias, reverse_from)  # (G, B, L, E)
        dbc = self.x_proj(x)                                        # (G, B, L, R + 2N)
        A = -torch.exp(self.A_log)                                  # (G, E, N)
        # (scan(x, softplus(dt_proj(dt)), A, B, C) + D x) * SiLU(z), dt_proj inside the kernel
        y = scan_cpu.scan_fused(x, dbc, R, self.dt_proj.weight, self.dt_proj.bias, A, self.D, xz, reverse_from,
                                side_by_side=sum_groups)
        if not sum_groups:
            return self.out_proj(y)
        w = self.out_proj.weight.reshape(G * E, self.d_model)       # (G*E, d): [W_0; W_1] stacked
        return torch.matmul(y, w.to(y.dtype))                       # sum_g y_g W_g

    def _forward_cuda(self, u: Tensor) -> Tensor:
        """No-grad CUDA forward: mamba_ssm's fused scan (softplus, D skip and SiLU(z) gate inside), per group."""
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn

        G, B, L, _ = u.shape
        E, R, N = self.E, self.R, self.N
        xz = self.in_proj(u)
        x, z = xz[..., :E], xz[..., E:]
        x = x.permute(1, 0, 3, 2).reshape(B, G * E, L)
        x = F.conv1d(F.pad(x, (self.conv_weight.shape[-1] - 1, 0)), self.conv_weight, self.conv_bias, groups=G * E)
        x = F.silu(x).reshape(B, G, E, L).permute(1, 0, 3, 2)       # (G, B, L, E)
        dbc = self.x_proj(x)
        dt = self.dt_proj(dbc[..., :R])
        A = -torch.exp(self.A_log.float())
        ys = []
        for g in range(G):  # one A per call: no per-sample A (and no host sync, so CUDA graphs can capture it)
            ch = lambda t: t[g].transpose(1, 2).contiguous()  # noqa: E731  (B, L, C) -> (B, C, L)
            y = selective_scan_fn(ch(x), ch(dt), A[g].contiguous(), ch(dbc[..., R:R + N]), ch(dbc[..., R + N:]),
                                  self.D[g].float(), z=ch(z), delta_softplus=True)
            ys.append(y.transpose(1, 2))
        return self.out_proj(torch.stack(ys))

    def _forward_plain(self, u: Tensor) -> Tensor:
        """The training forward (autograd, any device, any scan path), in torch ops except for the scan
        path's kernels and, on the CPU with a kernel scan path, everything from the conv to the gate in one
        autograd node (scan_cpu.mamba_inner_train), or with self.fused off the conv + SiLU alone
        (scan_cpu.conv_silu_train: the same values to float rounding without the permute/pad copies); the
        torch code below them is the reference. (scan_cpu.scan_train, dt_proj to the gate, is the fused
        path's middle piece where the conv kernel cannot run.)
        """
        G, B, L, _ = u.shape
        E, N, R = self.E, self.N, self.R
        xz = self.in_proj(u)                                        # (G, B, L, 2E)
        kernels = u.device.type == "cpu" and self.scan_path in ("auto", "fast", "kernel")
        if kernels and self.fused and scan_cpu.inner_train_usable(xz, self.conv_weight, self.conv_bias, R, N):
            # conv + SiLU, x_proj, dt_proj, softplus, the scan, the D skip and the SiLU(z) gate in one node
            y = scan_cpu.mamba_inner_train(xz, E, self.conv_weight, self.conv_bias, self.x_proj.weight, R,
                                           self.dt_proj.weight, self.dt_proj.bias, -torch.exp(self.A_log),
                                           self.D)                  # (G, B, L, E) float32
            return self.out_proj(y)
        x, z = xz[..., :E], xz[..., E:]
        if kernels and scan_cpu.conv_train_usable(xz, self.conv_weight, self.conv_bias):
            x = scan_cpu.conv_silu_train(xz, E, self.conv_weight, self.conv_bias)  # (G, B, L, E) float32
        else:
            x = x.permute(1, 0, 3, 2).reshape(B, G * E, L)          # depthwise causal conv over time
            x = F.conv1d(F.pad(x, (self.conv_weight.shape[-1] - 1, 0)), self.conv_weight, self.conv_bias, groups=G * E)
            x = F.silu(x).reshape(B, G, E, L).permute(1, 0, 3, 2)   # (G, B, L, E)
        dbc = self.x_proj(x)                                        # (G, B, L, R + 2N)
        if self.fused and kernels and scan_cpu.scan_train_usable(x, dbc, xz, R, N):
            # dt_proj, softplus, the scan, the D skip and the SiLU(z) gate in one kernel pair
            y = scan_cpu.scan_train(x, dbc, R, self.dt_proj.weight, self.dt_proj.bias, -torch.exp(self.A_log),
                                    self.D, xz)                     # (G, B, L, E) float32
            return self.out_proj(y)
        dt, Bm, Cm = dbc.split([R, N, N], dim=-1)                  # split, not slices: no zero-filled grads
        delta = F.softplus(self.dt_proj(dt))                        # (G, B, L, E)
        A = -torch.exp(self.A_log)                                  # (G, E, N)
        y = selective_scan(
            x.reshape(G * B, L, E), delta.reshape(G * B, L, E),
            A.unsqueeze(1).expand(G, B, E, N).reshape(G * B, E, N),
            Bm.reshape(G * B, L, N), Cm.reshape(G * B, L, N),
            self.D.unsqueeze(1).expand(G, B, E).reshape(G * B, E), path=self.scan_path,
        ).reshape(G, B, L, E)
        return self.out_proj(y * F.silu(z))


class MambaModule(nn.Module):
    """A (bi)directional Mamba residual block over axis 1 of (B, L, d): Algorithm 1 of the paper.

    Each direction adds the timestep embedding, adds into the residual stream, pre-norms and mixes;
    the directions' outputs and residual streams are summed.
    """

    def __init__(self, d_model: int, emb_dim: int, groups: int, cfg: ModelConfig):
        super().__init__()
        self.G = groups
        self.emb_fc = GroupedLinear(groups, emb_dim, d_model)
        self.norm = RMSNorm(groups, d_model)
        self.mixer = MambaLayer(d_model, groups, cfg.d_state, cfg.expand, cfg.d_conv, cfg.scan_path, cfg.fused)

    def forward(self, h: Tensor, r: Tensor | None, emb: Tensor) -> tuple[Tensor, Tensor]:
        """h, r: (B, L, d); emb: (B, 1, emb_dim) -> new (h, r)."""
        e = self.emb_fc(F.silu(emb).unsqueeze(0).expand(self.G, *emb.shape))  # (G, B, 1, d)
        if _fused_mode(h, self.mixer) == "cpu":
            return self._forward_fused_cpu(h, r, e)
        if self._pre_kernel(h, r):
            # (h + r) + e_g, the RMSNorms, direction 1 flipped and the new residual stream in one kernel pass
            x, r_new = scan_cpu.module_pre_train(h, r, e[:, :, 0], self.norm.weight, self.norm.eps,
                                                 _cpu_autocast_dtype())    # (G, B, L, d), (B, L, d)
            y = self.mixer(x)
            if self.G == 2:  # unbind, not indexing: its backward stacks the grads instead of zero-filling
                y0, y1 = y.unbind(0)
                return y0 + y1.flip(1), r_new
            return y.squeeze(0), r_new
        hg = h.unsqueeze(0) + e                                               # (G, B, L, d)
        rg = hg if r is None else r.unsqueeze(0) + hg
        x = self.norm(rg)
        if self.G == 2:  # unbind, not indexing: its backward stacks the grads instead of zero-filling
            x0, x1 = x.unbind(0)
            x = torch.stack([x0, x1.flip(1)])
        y = self.mixer(x)
        if self.G == 2:
            (y0, y1), (r0, r1) = y.unbind(0), rg.unbind(0)
            return y0 + y1.flip(1), r0 + r1
        return y.squeeze(0), rg.squeeze(0)

    def _pre_kernel(self, h: Tensor, r: Tensor | None) -> bool:
        """The training forward takes scan_cpu.module_pre_train (the torch ops below it are its reference):
        CPU, a kernel scan path, the mixer's fused kernels on."""
        m = self.mixer
        return (m.fused and m.scan_path in ("auto", "fast", "kernel") and self.G <= 2
                and scan_cpu.module_pre_usable(h, r, self.norm.weight))

    def _forward_fused_cpu(self, h: Tensor, r: Tensor | None, e: Tensor) -> tuple[Tensor, Tensor]:
        """forward() without autograd through the compiled kernels: fewer passes, no flips.

        One kernel pass for (h + r) + e_g (instead of r + (h + e_g): float rounding only), the groups'
        RMSNorms and the new residual stream (reading the spatial modules' transposed views in place);
        the mixer runs direction 1 backwards in time itself and sums the directions' out_proj in one
        matmul.
        """
        x, r_new = scan_cpu.module_pre(h, r, e[:, :, 0], self.norm.weight, self.norm.eps,
                                       _cpu_autocast_dtype())                   # norm(rg) (G, B, L, d), sum_g rg
        y = self.mixer._forward_fused_cpu(x, reverse_from=1, sum_groups=True)  # sum over directions
        return y, r_new


class MotionMambaBlock(nn.Module):
    """MMB: Temporal Mamba Module (scan over frames) then Spatial Mamba Module (scan over channels)."""

    def __init__(self, d_model: int, frames: int, emb_dim: int, cfg: ModelConfig):
        super().__init__()
        groups = 2 if cfg.bidirectional else 1
        self.temporal = MambaModule(d_model, emb_dim, groups, cfg)                      # TemporalMamba
        self.spatial = MambaModule(frames, emb_dim, groups, cfg) if cfg.spatial else None  # SpatialMamba

    def forward(self, h: Tensor, r: Tensor | None, emb: Tensor) -> tuple[Tensor, Tensor]:
        h, r = self.temporal(h, r, emb)                       # tokens = frames    (B, T, D)
        if self.spatial is not None:                          # tokens = channels  (B, D, T)
            h, r = self.spatial(h.transpose(1, 2), r.transpose(1, 2), emb)
            h, r = h.transpose(1, 2), r.transpose(1, 2)
        return h, r


class MambaStage(nn.Module):
    """A stack of MMBs at one resolution of the U-shape, closed by a norm of the residual stream."""

    def __init__(self, depth: int, d_model: int, frames: int, emb_dim: int, cfg: ModelConfig):
        super().__init__()
        self.blocks = nn.ModuleList(MotionMambaBlock(d_model, frames, emb_dim, cfg) for _ in range(depth))
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h, r = x, None
        for block in self.blocks:
            h, r = block(h, r, emb)
        return self.norm(h if r is None else r + h)


def stage_mlp(fan_in: int, fan_out: int) -> nn.Sequential:
    """The MLP at each change of stage (after pooling / upsampling)."""
    return nn.Sequential(nn.Linear(fan_in, fan_out), nn.LayerNorm(fan_out), nn.SiLU(), nn.Linear(fan_out, fan_out))


class MLPBlock(nn.Module):
    """AGRoL's MLP block: timestep embedding in, frame-mixing 1x1 conv over time, channel linear."""

    def __init__(self, dim: int, frames: int, fan_in: int | None = None):
        super().__init__()
        self.concat = nn.Linear(fan_in, dim) if fan_in and fan_in != dim else nn.Identity()
        self.emb_fc = nn.Linear(dim, dim)
        self.frame_mix = nn.Conv1d(frames, frames, 1)
        self.channel = nn.Linear(dim, dim)
        self.norm0, self.norm1 = nn.LayerNorm(dim), nn.LayerNorm(dim)

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        x = self.concat(x) + self.emb_fc(F.silu(emb))        # (B, T, dim)
        x = x + F.silu(self.frame_mix(self.norm0(x)))
        return x + F.silu(self.channel(self.norm1(x)))


class FrameRefine(nn.Module):
    """A per-frame residual MLP (width 4D) on the U-shape's output h, fed also the feature mapping's output
    h0 and the timestep: the per-frame depth the MLP peer has (12 blocks) and MMD's stages lack (one channel
    mix per block). Its last layer starts at zero, so a network grown with it computes what it did."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(2 * dim)
        self.fc1 = nn.Linear(2 * dim, 4 * dim)
        self.emb_fc = nn.Linear(dim, 4 * dim)
        self.fc2 = nn.Linear(4 * dim, dim)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, h: Tensor, h0: Tensor, emb: Tensor) -> Tensor:
        """h, h0 (B, T, D), emb (B, 1, D) -> (B, T, D)."""
        return h + self.fc2(F.silu(self.fc1(self.norm(torch.cat([h, h0], -1))) + self.emb_fc(F.silu(emb))))


def timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding of integer timesteps: (B,) -> (B, 1, dim)."""
    half = torch.arange(0, dim, 2, dtype=torch.float32, device=t.device)
    freq = torch.exp(-math.log(10000.0) * half / dim)
    ang = t.float().unsqueeze(-1) * freq
    emb = torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(-2)
    return emb.unsqueeze(1)


# ----------------------------------------------------------------------------- denoisers

class MMDDenoiser(nn.Module):
    """Feature mapping -> U-shape over time of Motion Mamba stages -> 6D pose (x0-prediction)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.window % 4:
            raise ValueError(f"window must be divisible by 4 for the U-shape, got {cfg.window}")
        if len(cfg.blocks) != 5:
            raise ValueError(f"blocks must list [E1, E2, M, D1, D2], got {cfg.blocks}")
        self.cfg = cfg
        D, T = cfg.latent, cfg.window
        e1, e2, m, d1, d2 = cfg.blocks
        self.pose_in = nn.Linear(POSE_DIM, D)
        self.sparse_in = nn.Linear(SPARSE_DIM, D)
        self.mapping = nn.ModuleList(MLPBlock(D, T, 2 * D if i == 0 else None) for i in range(cfg.mlp_layers))
        self.enc1 = MambaStage(e1, D, T, D, cfg)                       # (B, T, D)
        self.down1 = stage_mlp(D, 2 * D)
        self.enc2 = MambaStage(e2, 2 * D, T // 2, D, cfg)              # (B, T/2, 2D)
        self.down2 = stage_mlp(2 * D, 4 * D)
        self.mid = MambaStage(m, 4 * D, T // 4, D, cfg)                # (B, T/4, 4D)
        self.up2 = nn.ConvTranspose1d(4 * D, 4 * D, 2, 2)
        self.up2_mlp = stage_mlp(6 * D, 2 * D)
        self.dec1 = MambaStage(d1, 2 * D, T // 2, D, cfg)              # (B, T/2, 2D)
        self.up1 = nn.ConvTranspose1d(2 * D, 2 * D, 2, 2)
        self.up1_mlp = stage_mlp(3 * D, D)
        self.dec2 = MambaStage(d2, D, T, D, cfg)                       # (B, T, D)
        self.pose_out = nn.Linear(D, POSE_DIM)
        # out_skip: a path from the feature mapping straight to the output, around the U-shape, so the
        # tracked head and hands can reach their own joints as directly as in the MLP peer. Zero at the
        # start: a network grown from weights without it computes what they did (grow_state_dict).
        self.skip_out = nn.Linear(D, POSE_DIM, bias=False) if cfg.out_skip else None
        if self.skip_out is not None:
            nn.init.zeros_(self.skip_out.weight)
        self.refine = nn.ModuleList(FrameRefine(D) for _ in range(cfg.refine))   # (B, T, D) -> (B, T, D)

    def forward(self, x_t: Tensor, t: Tensor, sparse: Tensor) -> Tensor:
        """x_t (B, T, 132), t (B,), sparse (B, T, 54) -> predicted x0 (B, T, 132)."""
        emb = timestep_embedding(t, self.cfg.latent)
        h = torch.cat([self.sparse_in(sparse), self.pose_in(x_t)], dim=-1)
        for blk in self.mapping:
            h = blk(h, emb)
        h0 = h                                                         # (B, T, D)
        s1 = self.enc1(h, emb)
        s2 = self.enc2(self.down1(_pool(s1)), emb)
        h = self.mid(self.down2(_pool(s2)), emb)
        h = self.dec1(self.up2_mlp(torch.cat([_up(self.up2, h), s2], -1)), emb)
        h = self.dec2(self.up1_mlp(torch.cat([_up(self.up1, h), s1], -1)), emb)
        for blk in self.refine:
            h = blk(h, h0, emb)                                        # (B, T, D)
        out = self.pose_out(h)                                         # (B, T, 132)
        return out if self.skip_out is None else out + self.skip_out(h0)


def _pool(x: Tensor) -> Tensor:
    return F.max_pool1d(x.transpose(1, 2), 2).transpose(1, 2)


def _up(conv: nn.ConvTranspose1d, x: Tensor) -> Tensor:
    return conv(x.transpose(1, 2)).transpose(1, 2)


class MLPDenoiser(nn.Module):
    """AGRoL's denoiser: the same interface with 12 MLP blocks at latent 512."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        D, T = cfg.latent, cfg.window
        self.pose_in = nn.Linear(POSE_DIM, D)
        self.sparse_in = nn.Linear(SPARSE_DIM, D)
        self.blocks = nn.ModuleList(MLPBlock(D, T, 2 * D if i == 0 else None) for i in range(cfg.mlp_layers))
        self.pose_out = nn.Linear(D, POSE_DIM)

    def forward(self, x_t: Tensor, t: Tensor, sparse: Tensor) -> Tensor:
        emb = timestep_embedding(t, self.cfg.latent)
        h = torch.cat([self.sparse_in(sparse), self.pose_in(x_t)], dim=-1)
        for blk in self.blocks:
            h = blk(h, emb)
        return self.pose_out(h)


def build_denoiser(cfg: ModelConfig) -> nn.Module:
    if cfg.out_skip and cfg.arch != "mmd":
        raise ValueError("out_skip is an MMD switch (the MLP's output already sees its input directly)")
    if cfg.refine and cfg.arch != "mmd":
        raise ValueError("refine is an MMD switch (the MLP is per-frame blocks already: mlp_layers)")
    if cfg.refine < 0:
        raise ValueError(f"refine counts blocks: 0 or more, got {cfg.refine}")
    if cfg.arch == "mmd":
        return MMDDenoiser(cfg)
    if cfg.arch == "mlp":
        return MLPDenoiser(cfg)
    raise ValueError(f"unknown architecture {cfg.arch!r} (expected 'mmd' or 'mlp')")


# Switches that only add parameters starting at zero: a network with them computes what one without did
# (raising `refine` adds blocks after the ones there).
GROWABLE = {"out_skip": ("skip_out.",), "refine": ("refine.",)}
# Fields that say how the network is sampled by default, never what it computes.
SAMPLING_SETTINGS = ("steps", "temperature", "overlap")


def grow_state_dict(model: nn.Module, state: dict[str, Tensor], old: ModelConfig, new: ModelConfig) -> None:
    """Load `state` (weights of config `old`) into `model` (config `new`), where `new` differs from `old` only by
    switching on (or raising) GROWABLE switches; their parameters keep their zero start. Anything else is a
    ValueError."""
    bad = growth_errors(old, new)
    if bad:
        raise ValueError(f"weights of one network cannot start another that differs in {', '.join(bad)} "
                         f"(only switching on or raising {', '.join(GROWABLE)} keeps what they compute)")
    grown = tuple(p for k, ps in GROWABLE.items() if getattr(new, k) != getattr(old, k) for p in ps)
    # `state` fits `old`: strict loading checks the rest
    model.load_state_dict({**{k: v for k, v in model.state_dict().items() if k.startswith(grown)}, **state}, strict=True)


def growth_errors(old: ModelConfig, new: ModelConfig) -> list[str]:
    """The switches in which `new` differs from `old` other than by growing (GROWABLE, switched on or raised)
    or by a sampling setting."""
    a, b = old.to_dict(), new.to_dict()
    return sorted(k for k in b if b[k] != a[k] and k not in SAMPLING_SETTINGS
                  and (k not in GROWABLE or not b[k] > a[k]))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# Named configurations: the paper's ablations (Tables 4-6) are switches on the default.
CONFIGS: dict[str, dict] = {
    "mmd": {},
    "mmd_small": dict(latent=64, blocks=[2, 1, 1, 1, 2]),
    "mmd_mid": dict(latent=128, blocks=[2, 1, 1, 1, 2]),   # the AGRoL peer's size and step time on CPU
    "mmd_mid_skip": dict(latent=128, blocks=[2, 1, 1, 1, 2], out_skip=True),
    "mmd_mid_refine": dict(latent=128, blocks=[2, 1, 1, 1, 2], out_skip=True, refine=2),
    "mmd_tiny": dict(latent=16, window=16, blocks=[1, 1, 1, 1, 1]),
    "mmd_forward_tmm": dict(bidirectional=False),
    "mmd_no_smm": dict(spatial=False),
    "mmd_blocks_22222": dict(blocks=[2, 2, 2, 2, 2]),
    "mmd_blocks_44444": dict(blocks=[4, 4, 4, 4, 4]),
    **{f"mmd_window{w}": dict(window=w) for w in (64, 96, 144, 196, 256)},
    "agrol": agrol_config().to_dict(),
    "agrol_small": agrol_config(latent=256, mlp_layers=6, window=96).to_dict(),
}


def named_config(name: str, **overrides) -> ModelConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; known: {', '.join(CONFIGS)}")
    return ModelConfig.from_dict({**CONFIGS[name], **overrides})
