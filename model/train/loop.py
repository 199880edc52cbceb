"""Train a denoiser on cached mocap windows.

    python -m model.train --config mmd --data ~/.cache/mmd-data/cache --out runs/mmd [--minutes 60]

AdamW (lr 3e-4, weight decay 1e-4, as the authors), x0-prediction MSE, EMA of the weights, periodic
validation loss, checkpoint + resume (safetensors, no pickle), a loss curve PNG in the run folder and
a final export of the EMA weights with normalisation stats, provenance and the licence note.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from ..errors import WeightsError
from ..nn.diffusion import Diffusion
from ..nn.ops.cpu_features import bf16_fallback_note
from ..nn.network import (CONFIGS, GROWABLE, SAMPLING_SETTINGS, ModelConfig, build_denoiser, config_overrides,
                          count_parameters, grow_state_dict, growth_errors, named_config)
from ..nn.weights import LICENCE_NOTE, config_from_info, save_weights
from ..body.canonical import model_frame, pose_from_model_frame

Tensor = torch.Tensor


def estimate_normalisation(sampler, batches: int = 64, canonical: bool = False) -> tuple[Tensor, Tensor]:
    """Mean/std of the 132-D pose over random training windows, in the model's frame (std floored: some
    6D entries barely move)."""
    poses = torch.cat([model_frame(canonical, *sampler.sample())[1].reshape(-1, 132) for _ in range(batches)])
    return poses.mean(0), poses.std(0).clamp_min(1e-2)


class EMA:
    """Exponential moving average of a model's state: shadow <- decay * shadow + (1 - decay) * current."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}
        self._float = [k for k, v in self.shadow.items() if v.dtype.is_floating_point]
        self._other = [k for k, v in self.shadow.items() if not v.dtype.is_floating_point]

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        # one foreach lerp over all float tensors: a single pass each (half the time of mul_ + add_ per tensor)
        state = model.state_dict()
        torch._foreach_lerp_([self.shadow[k] for k in self._float], [state[k] for k in self._float], 1 - self.decay)
        for k in self._other:
            self.shadow[k].copy_(state[k])


def save_checkpoint(path: Path, model, ema: EMA, opt: torch.optim.Optimizer, step: int, mean, std, cfg: ModelConfig,
                    history: list) -> None:
    tensors = {f"model.{k}": v.contiguous() for k, v in model.state_dict().items()}
    tensors.update({f"ema.{k}": v.contiguous() for k, v in ema.shadow.items()})
    names = {id(p): n for n, p in model.named_parameters()}
    opt_step = 0.0
    for group in opt.param_groups:
        for p in group["params"]:
            st = opt.state.get(p)
            if st:
                n = names[id(p)]
                tensors[f"opt.{n}.exp_avg"] = st["exp_avg"].contiguous()
                tensors[f"opt.{n}.exp_avg_sq"] = st["exp_avg_sq"].contiguous()
                opt_step = float(st["step"])
    tensors["norm.mean"], tensors["norm.std"] = mean, std
    meta = {"step": str(step), "config": json.dumps(cfg.to_dict()), "history": json.dumps(history),
            "opt_step": str(opt_step)}
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    tmp.replace(path)


def checkpoint_meta(path: str | Path) -> dict[str, str]:
    """A checkpoint's metadata (step, config, history, opt_step as JSON strings), without loading its tensors."""
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        return f.metadata()


def checkpoint_config(path: str | Path) -> ModelConfig:
    """The network config a checkpoint was saved with: what a resume, an export and model.train.fit build."""
    return ModelConfig.from_dict(json.loads(checkpoint_meta(path)["config"]))


def cfg_name(cfg: ModelConfig) -> str:
    """The name in CONFIGS that builds exactly this network, else the nearest name of its arch with the
    --set overrides that build it (e.g. ``mmd_mid_skip --set canonical=true``): for logs and recipes."""
    exact = next((n for n in CONFIGS if named_config(n) == cfg), None)
    if exact:
        return exact
    have = cfg.to_dict()

    def diff(name: str) -> list[str]:
        base = named_config(name).to_dict()
        return [f"{k}={json.dumps(v)}" for k, v in have.items() if v != base[k]]

    near = min((n for n in CONFIGS if named_config(n).arch == cfg.arch), key=lambda n: len(diff(n)), default=None)
    return f"{near} --set {' '.join(diff(near))}" if near else cfg.arch


def load_checkpoint(path: Path, model, ema: EMA, opt: torch.optim.Optimizer, grown_from: ModelConfig | None = None):
    """Restore a run (model, EMA, Adam moments) into `model`; with `grown_from` (the checkpoint's config) the
    model is that network grown by GROWABLE switches: the new parameters, their EMA and moments start afresh."""
    meta = checkpoint_meta(path)
    t = load_file(str(path))
    state = {k[6:]: v for k, v in t.items() if k.startswith("model.")}
    if grown_from is None:
        model.load_state_dict(state)
    else:
        grow_state_dict(model, state, grown_from, model.cfg)
    ema.shadow = {**ema.shadow, **{k[4:]: v for k, v in t.items() if k.startswith("ema.")}}
    opt_step = torch.tensor(float(meta["opt_step"]))
    for n, p in model.named_parameters():
        if f"opt.{n}.exp_avg" in t:
            opt.state[p] = {"step": opt_step.clone(), "exp_avg": t[f"opt.{n}.exp_avg"],
                            "exp_avg_sq": t[f"opt.{n}.exp_avg_sq"]}
    return int(meta["step"]), t["norm.mean"], t["norm.std"], json.loads(meta["history"])


def plot_history(history: list, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tr = [(h["step"], h["loss"]) for h in history if "loss" in h]
    va = [(h["step"], h["val"]) for h in history if "val" in h]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    if tr:
        ax.plot(*zip(*tr), label="train (x0 MSE, running mean)", lw=1)
    if va:
        ax.plot(*zip(*va), "o-", label="validation", lw=1.5)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@torch.no_grad()
def validation_loss(model, diffusion: Diffusion, batches: list[tuple[Tensor, Tensor]], mean, std, device) -> float:
    """Loss on fixed validation windows with fixed timesteps/noise, so values are comparable across steps."""
    model.eval()
    g = torch.Generator().manual_seed(1234)
    tot = 0.0
    for sparse, pose in batches:
        sparse, pose, _ = model_frame(model.cfg.canonical, sparse, pose)
        x0 = ((pose - mean) / std).to(device)
        tot += diffusion.training_loss(model, x0, sparse.to(device), generator=g).item()
    model.train()
    return tot / max(1, len(batches))


@torch.no_grad()
def window_metrics(model, diffusion: Diffusion, batches: list[tuple[Tensor, Tensor]], mean, std, device,
                   steps: int = 5, fps: float = 60.0, temperature: float = 1.0,
                   per_step: bool = False) -> dict:
    """MPJPE (cm), MPJRE (deg) and jitter of the K-step sampler on fixed windows, fixed noise.

    Root translation from the tracked head as at inference, for prediction and ground truth alike
    (the ground truth's head is exactly its FK head, so its root comes back unchanged). ``temperature``
    scales the sampler's noise (1: the training log's figure; 0: what the shipped weights run). With
    ``per_step``, also "steps": each step's t, the MPJPE of its x0 prediction and the rms of the x_t it was
    fed beside the rms the forward process gives at that t (what training showed the model).
    """
    from ..body import features
    from ..eval import metrics
    from ..body import skeleton
    from ..nn.diffusion import respaced_timesteps
    model.eval()
    rest = skeleton.rest_joints("male")
    g = torch.Generator().manual_seed(4321)
    ts = respaced_timesteps(steps, diffusion.num_steps)
    err, rot, jit, n = 0.0, 0.0, 0.0, 0
    step_err, x_sq, x0_sq = [0.0] * len(ts), [0.0] * len(ts), [0.0] * len(ts)

    def positions(x0, turn, head):
        pred = pose_from_model_frame((x0.float() * std.to(device) + mean.to(device)).cpu(), turn)
        for p6, h in zip(pred, head):
            pr = features.pose_from_6d(p6)
            yield pr, skeleton.forward_kinematics(pr, features.root_from_head(pr, h, rest), rest)[0]

    for sparse, pose in batches:
        seen, _, turn = model_frame(model.cfg.canonical, sparse)
        noise = torch.randn((len(ts), *sparse.shape[:2], features.POSE_DIM), generator=g, dtype=seen.dtype)
        trace = [] if per_step else None
        x0 = diffusion.sample(model, seen.to(device), features.POSE_DIM, steps=steps, noise=noise * temperature,
                              trace=trace)
        head = features.head_position(sparse)
        truth = [(gr, skeleton.forward_kinematics(gr, features.root_from_head(gr, h, rest), rest)[0])
                 for gr, h in ((features.pose_from_6d(g6), h) for g6, h in zip(pose, head))]
        for (pr, pp), (gr, gp) in zip(positions(x0, turn, head), truth):
            err += metrics.position_error(pp, gp)
            rot += metrics.rotation_error(pr, gr)
            jit += metrics.jitter(pp, fps)
            n += 1
        for i, (_, x_t, x0_i) in enumerate(trace or []):
            step_err[i] += sum(metrics.position_error(pp, gp) for (_, pp), (_, gp) in zip(positions(x0_i, turn, head), truth))
            x_sq[i] += float(x_t.float().pow(2).mean()) * len(x_t)
            x0_sq[i] += float(x0_i.float().pow(2).mean()) * len(x_t)
    model.train()
    out: dict = {"mpjpe": err / n, "mpjre": rot / n, "jitter": jit / n}
    if per_step:
        ab = diffusion.alphas_cumprod
        # the forward process's rms at t for an x0 of the predictions' rms: sqrt(ab x0^2 + 1 - ab)
        out["steps"] = [{"t": t, "mpjpe": step_err[i] / n, "x_rms": math.sqrt(x_sq[i] / n),
                         "forward_rms": math.sqrt(float(ab[t]) * x0_sq[i] / n + 1 - float(ab[t]))}
                        for i, t in enumerate(ts)]
    return out


def trained_seconds(history: list) -> float:
    """Wall-clock seconds of training behind a run's history (all sessions; 0 for an empty history)."""
    return max([h.get("time", 0.0) for h in history] or [0.0])


def cpu_seconds(history: list, threads: int) -> float:
    """CPU seconds behind a run's history: the process CPU time each session recorded ("cpu"), which does
    not count minutes the process sat stopped or waiting for a core; a history from before it was recorded
    counts its wall-clock seconds times `threads` (an upper bound), as its CPU-hours always did."""
    cpu = [h["cpu"] for h in history if "cpu" in h]
    return max(cpu) if cpu else trained_seconds(history) * threads


def learning_rate(progress: float, step: int, peak: float, warmup: int, schedule: str, floor: float = 0.02) -> float:
    """Linear warm-up over `warmup` steps, then constant or cosine decay to floor*peak at progress 1."""
    w = min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0
    if schedule == "constant":
        return peak * w
    if schedule != "cosine":
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    p = min(1.0, max(0.0, progress))
    return peak * w * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def fk_loss(mean: Tensor, std: Tensor, w_pos: float, w_vel: float, w_hand: float = 0.0, w_head: float = 0.0):
    """Auxiliary loss on FK joint positions (root-relative, metres, L1) and their per-frame velocities;
    with ``w_hand`` on the wrists seen from the head (L1 of head -> wrist vectors, metres): what the
    evaluation's root-from-head placement turns into the hand error; with ``w_head`` on every joint seen
    from the head (L1, metres): that placement's whole-body error, MPJPE's own frame (a spine bent too
    little puts the pelvis and feet too low under a tracked head, a root-relative loss barely sees it).

    Acts on the un-normalised x0 prediction, as AvatarPoser/AGRoL-style position losses do.
    """
    from ..body import features
    from ..body import skeleton
    rest = skeleton.rest_joints("male").to(mean.device)

    def positions(x: Tensor) -> Tensor:
        # float32 with autocast off: under bf16 autocast each of FK's 3x3 products became a cast and a
        # bf16 bmm (measured 86 vs 46 ms per FK forward + backward at batch 32, 1 thread), and bf16's
        # 8-bit mantissa put millimetres of rounding into a metre-scale chain
        with torch.autocast(x.device.type, enabled=False):
            local = features.pose_from_6d(x.float() * std + mean)
            return skeleton.forward_kinematics(local, None, rest)[0]

    def aux(pred: Tensor, x0: Tensor) -> Tensor:
        pp, gp = positions(pred), positions(x0)
        loss = w_pos * (pp - gp).abs().mean()
        if w_vel:
            loss = loss + w_vel * ((pp[:, 1:] - pp[:, :-1]) - (gp[:, 1:] - gp[:, :-1])).abs().mean() * 60.0
        if w_hand or w_head:  # every joint seen from the head; the hand term is its two wrists
            head = slice(skeleton.HEAD, skeleton.HEAD + 1)
            err = (pp - pp[..., head, :]) - (gp - gp[..., head, :])
            if w_hand:
                loss = loss + w_hand * err[..., [skeleton.LEFT_WRIST, skeleton.RIGHT_WRIST], :].abs().mean()
            if w_head:
                loss = loss + w_head * err.abs().mean()
        return loss

    return aux


def make_optimizer(model: torch.nn.Module, lr: float = 1e-3, weight_decay: float = 1e-4,
                   lr_scale: dict[str, float] | None = None) -> torch.optim.AdamW:
    """AdamW over the model's parameters, the fused implementation (one kernel for all tensors: 3-4x faster
    than the default on this CPU, measured 41 vs 13 ms per mmd_mid step; the same update rule).

    ``lr_scale`` {name prefix: factor}: the parameters under a prefix (the first that matches) form their
    own group, its rate the schedule's times the factor (``lr_scale`` in the group): e.g. blocks a resume
    grew (``refine.``) learning at a rate the trained rest would not survive. The first group is the rest.
    A prefix that names no parameter is a ValueError."""
    scales = dict(lr_scale or {})
    groups: dict[str, list] = {"": [], **{k: [] for k in scales}}
    for name, p in model.named_parameters():
        groups[next((k for k in scales if name.startswith(k)), "")].append(p)
    empty = sorted(k for k in scales if not groups[k])
    if empty:
        raise ValueError(f"no parameter is named {', '.join(k + '...' for k in empty)}")
    param_groups = [{"params": ps, "lr_scale": scales.get(k, 1.0)} for k, ps in groups.items() if ps]
    return torch.optim.AdamW(param_groups, lr=lr, weight_decay=weight_decay, fused=True)


def key_floats(items: list[str]) -> dict[str, float]:
    """``KEY=NUMBER`` strings (--share, --lr-scale) -> {key: number}; a malformed one is a ValueError naming it."""
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        try:
            if not (sep and k):
                raise ValueError
            out[k] = float(v)
        except ValueError:
            raise ValueError(item) from None
    return out


def parse_lr_scale(items: list[str]) -> dict[str, float]:
    """``PREFIX=FACTOR`` strings (--lr-scale) -> {prefix: factor}; a malformed one or a factor <= 0 is a ValueError."""
    try:
        out = key_floats(items)
    except ValueError as e:
        raise ValueError(f"takes PREFIX=FACTOR with a factor > 0, got {str(e)!r}") from None
    bad = [f"{k}={v:g}" for k, v in out.items() if not v > 0]
    if bad:
        raise ValueError(f"takes PREFIX=FACTOR with a factor > 0, got {bad[0]!r}")
    return out


def train_step(model, opt: torch.optim.Optimizer, diffusion: Diffusion, x0: Tensor, sparse: Tensor,
               generator: torch.Generator, *, timesteps: str = "sampler", sampler_steps: int = 5, spread: int = 0,
               chain: float = 0.0, aux=None, bf16: bool = False, clip: float = 1.0) -> float:
    """One AdamW step on a batch (what `main` runs and `model.bench`'s train section times); returns the loss.

    ``bf16``: forward and loss under CPU/CUDA bf16 autocast (weights, optimiser state and the loss
    reduction stay fp32; autocast picks bf16 for the matmuls, the scan kernels stay fp32).
    """
    ctx = torch.autocast(x0.device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    with ctx:
        loss = diffusion.training_loss(model, x0, sparse, generator=generator, timesteps=timesteps,
                                       sampler_steps=sampler_steps, spread=spread, chain=chain, aux=aux)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    opt.step()
    return float(loss.detach())


def data_note(datasets) -> str:
    names = {"bandai2": "Bandai Namco Research Motion Dataset 2 (splits/bandai_train.txt)",
             "bandai1": "Bandai Namco Research Motion Dataset 1 (splits/bandai1_train.txt)"}
    return " + ".join(names.get(d, d) for d in datasets) + ", train splits, retargeted to SMPL, 60 fps"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=None,
                    help="a name from model.network.CONFIGS (default mmd); a resumed run keeps its checkpoint's config")
    ap.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                    help="config overrides, JSON values (repeatable: --set a=1 --set b=2 sets both); with --init or "
                         "a resume only switches that grow the network (out_skip=true, refine=N), their new "
                         "parameters starting at zero")
    ap.add_argument("--data", default=None, help="dataset cache folder (python -m model.corpus.dataset)")
    ap.add_argument("--datasets", default="bandai2,bandai1", help="comma-separated: bandai2, bandai1 or both")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--init", default=None, metavar="WEIGHTS",
                    help="start from a weights file (its config, normalisation and step count) when --out has no checkpoint")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3, help="peak learning rate")
    ap.add_argument("--warmup", type=int, default=200, help="linear warm-up steps")
    ap.add_argument("--schedule", choices=("cosine", "constant"), default="cosine",
                    help="cosine: decay to 2%% of the peak at the end of --minutes (or --steps)")
    ap.add_argument("--timesteps", choices=("sampler", "uniform"), default="sampler",
                    help="sampler: train at the K-step sampler's timesteps (800, 600, 400, 200, 0); uniform: 0..999")
    ap.add_argument("--t-spread", type=int, default=0, help="with --timesteps sampler, draw t within +-this")
    ap.add_argument("--chain", type=float, default=0.0, metavar="P",
                    help="share of the windows whose x_t is what the sampler at temperature 0 would feed the model "
                         "at that step (its own no-grad predictions; needs --timesteps sampler, no --t-spread); 0: off")
    ap.add_argument("--fk-pos", type=float, default=0.0, help="weight of the FK joint-position L1 loss (m)")
    ap.add_argument("--fk-vel", type=float, default=0.0, help="weight of the FK joint-velocity L1 loss (m/s)")
    ap.add_argument("--fk-hand", type=float, default=0.0,
                    help="weight of the L1 loss on head -> wrist vectors (m), the hands as the tracking places them")
    ap.add_argument("--fk-head", type=float, default=0.0,
                    help="weight of the L1 loss on head -> joint vectors (m), the body as the evaluation places it")
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast for forward + loss (fp32 master weights)")
    ap.add_argument("--mirror", type=float, default=0.0, metavar="P",
                    help="probability that a training window is mirrored left-right (body.mirror); 0: off")
    ap.add_argument("--share", nargs="*", default=[], metavar="DATASET=FRACTION",
                    help="fraction of the training windows drawn from a dataset (e.g. bandai1=0.33); the others "
                         "share the rest by frames; default: every frame equally likely")
    ap.add_argument("--take-balance", type=float, default=0.0, metavar="B",
                    help="spread each dataset's windows over its takes by starts ** (1 - B): 0 every window "
                         "start equally likely, 1 every take equally likely (the evaluation's mean over takes)")
    ap.add_argument("--pad-short", action="store_true",
                    help="train on takes shorter than a window too, held at their first frame as inference pads a "
                         "short recording (default: skipped; 206 of Bandai-2's 2,320 training takes)")
    ap.add_argument("--speed", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                    help="replay training windows at a speed log-uniform in LOW..HIGH (body.tempo: e.g. 0.8 1.25, "
                         "the same action at other tempi); default: off")
    ap.add_argument("--speed-p", type=float, default=0.5, metavar="P",
                    help="with --speed, the probability that a window is re-timed (default 0.5)")
    ap.add_argument("--lr-scale", nargs="*", default=[], metavar="PREFIX=FACTOR",
                    help="the parameters whose names start with PREFIX learn at FACTOR times the rate (e.g. "
                         "refine.=15 for blocks a resume grew); repeat per prefix")
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--ema", type=float, default=0.999)
    ap.add_argument("--steps", type=int, default=200000, help="stop after this many optimiser steps")
    ap.add_argument("--minutes", type=float, default=None, help="stop after this much wall-clock time (this process)")
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--val-minutes", type=float, default=5.0, help="validation MPJPE every this many minutes")
    ap.add_argument("--val-windows", type=int, default=128)
    ap.add_argument("--val-temperature", type=float, default=1.0, metavar="T",
                    help="the sampler's noise scale of validation MPJPE and of the raw / EMA choice (1: the "
                         "figure of every earlier log; 0: what the shipped weights run, the one --chain trains for)")
    ap.add_argument("--val-per-dataset", type=int, default=0, metavar="N",
                    help="with several datasets, also validation MPJPE on N fixed windows of each; 0: off")
    ap.add_argument("--ckpt-every", type=int, default=250)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--export", metavar="WEIGHTS", help="only export the best weights of --out's checkpoint to WEIGHTS")
    ap.add_argument("--export-dtype", choices=("float32", "float16"), default="float32",
                    help="tensor type of the exported file (float16: half the size, e.g. for assets/)")
    args = ap.parse_args(argv)
    try:
        overrides = config_overrides(args.set)
    except ValueError as e:
        ap.error(f"--set {e}")
    try:
        lr_scale = parse_lr_scale(args.lr_scale)
    except ValueError as e:
        ap.error(f"--lr-scale {e}")
    if args.export:
        bad = sorted(set(overrides) - set(SAMPLING_SETTINGS))
        if bad:
            ap.error(f"--set with --export takes only the sampling settings {', '.join(SAMPLING_SETTINGS)}, got {', '.join(bad)}")
        try:
            path = export_checkpoint(args.out, args.export, getattr(torch, args.export_dtype), overrides)
        except WeightsError as e:
            ap.error(str(e))
        print(f"exported {path}")
        return 0

    if not args.data:
        ap.error("--data is required for training")
    if not 0 <= args.chain <= 1:
        ap.error(f"--chain takes a share in 0..1, got {args.chain:g}")
    if args.chain and (args.timesteps != "sampler" or args.t_spread):
        ap.error("--chain needs --timesteps sampler without --t-spread (the sampler's own timesteps)")
    from ..corpus.dataset import WindowSampler, read_splits
    from ..nn.inference import resolve_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if args.bf16 and (note := bf16_fallback_note(str(device))):
        print(note)  # a CPU without bf16 hardware: autocast would slow every matmul by an order of magnitude
        args.bf16 = False
    datasets = [d.strip() for d in args.datasets.split(",") if d.strip()]
    try:
        shares = key_floats(args.share)
    except ValueError:
        ap.error(f"--share takes DATASET=FRACTION, got {' '.join(args.share)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.safetensors"
    init = grown_from = None
    if ckpt_path.exists():  # resume: the network is the checkpoint's, however the run was started ...
        cfg = checkpoint_config(ckpt_path)
        if args.config is not None or overrides:
            asked = (named_config(args.config, **overrides) if args.config
                     else ModelConfig.from_dict({**cfg.to_dict(), **overrides}))
            if asked != cfg and growth_errors(cfg, asked):
                ap.error(f"{ckpt_path} holds a different network than --config/--set ask for; a resume keeps its "
                         f"checkpoint's config (or grows it: --set with {', '.join(GROWABLE)} alone): drop "
                         f"--config/--set, or train into a new --out")
            if asked != cfg:  # ... or that network grown by GROWABLE switches (new parameters from zero)
                grown_from, cfg = cfg, asked
    elif args.init:
        from ..nn.weights import load_weights
        init = load_weights(args.init)
        cfg = ModelConfig.from_dict({**init.config.to_dict(), **overrides}) if overrides else init.config
    else:
        cfg = named_config(args.config or "mmd", **overrides)
    args.config = args.config or cfg_name(cfg)
    (out / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "args": vars(args)}, indent=2))

    torch.manual_seed(args.seed)
    try:
        sampler = WindowSampler(args.data, read_splits("train", datasets), window=cfg.window, batch=args.batch,
                                seed=args.seed, augment=True, mirror=args.mirror, shares=shares or None,
                                take_balance=args.take_balance, pad_short=args.pad_short,
                                speed=tuple(args.speed) if args.speed else None, speed_p=args.speed_p)
    except ValueError as e:  # --share / --mirror / --take-balance / --speed out of range, no cached take: one line
        ap.error(str(e))
    val_sampler = WindowSampler(args.data, read_splits("val", datasets), window=cfg.window, batch=args.batch,
                                seed=99, augment=False)
    val_batches = [val_sampler.sample() for _ in range(8)]
    metric_batches = metric_windows(args.data, read_splits("val", datasets), cfg.window, args.val_windows)
    per_dataset = {}
    if args.val_per_dataset and len(datasets) > 1:
        per_dataset = dataset_windows(args.data, "val", datasets, cfg.window, args.val_per_dataset,
                                      note=lambda d, e: print(f"no per-dataset validation for {d}: {e}"))

    model = build_denoiser(cfg).to(device)
    print(f"{cfg.arch} ({args.config}): {count_parameters(model) / 1e6:.2f} M parameters on {device}; "
          f"{sampler.num_frames} training frames from {', '.join(datasets)}"
          + (", drawn " + ", ".join(f"{d} {p:.0%}" for d, p in sampler.shares.items()) if sampler.shares else "")
          + (f", take balance {sampler.take_balance:g}" if sampler.take_balance else "")
          + (f", {len(sampler.padded_short)} short takes padded" if sampler.padded_short else "")
          + (f", {sampler.speed_p:.0%} of windows re-timed at {sampler.speed[0]:g}-{sampler.speed[1]:g}x"
             if sampler.speed else ""))
    try:
        opt = make_optimizer(model, args.lr, args.weight_decay, lr_scale)
    except ValueError as e:
        ap.error(f"--lr-scale: {e} in this {args.config} network")
    diffusion = Diffusion()
    history: list = []
    elapsed0 = cpu0 = 0.0
    if ckpt_path.exists():
        ema = EMA(model, args.ema)
        step, mean, std, history = load_checkpoint(ckpt_path, model, ema, opt, grown_from)
        elapsed0, cpu0 = trained_seconds(history), cpu_seconds(history, args.threads or torch.get_num_threads())
        print(f"resumed from {ckpt_path} at step {step} ({elapsed0 / 60:.1f} min trained)"
              + (f", the network changed by --set {' '.join(args.set)}" if grown_from else ""))
    elif init is not None:
        try:  # --set may switch on what only grows the network (GROWABLE), never what changes it
            grow_state_dict(model, init.model.state_dict(), init.config, cfg)
        except ValueError as e:
            ap.error(f"--init {args.init}: {e}")
        mean, std = init.mean.cpu(), init.std.cpu()
        step = int(init.meta.get("steps", 0))
        elapsed0 = float(init.meta.get("train_minutes", 0.0)) * 60
        cpu0 = float(init.meta.get("cpu_hours", 0.0)) * 3600
        ema = EMA(model, args.ema)
        print(f"initialised from {args.init} (step {step}); optimiser restarts")
    else:
        ema = EMA(model, args.ema)
        step = 0
        mean, std = estimate_normalisation(sampler, canonical=cfg.canonical)
    mean_d, std_d = mean.to(device), std.to(device)
    aux = (fk_loss(mean_d, std_d, args.fk_pos, args.fk_vel, args.fk_hand, args.fk_head)
           if (args.fk_pos or args.fk_vel or args.fk_hand or args.fk_head) else None)
    g = torch.Generator().manual_seed(args.seed + step)
    start_step = step
    if init is not None:  # the starting file's own segments, so the provenance stays whole
        history.extend(inherited_marks(init.meta))
    history.append({"segment": recipe(vars(args), datasets), "step": step, "time": elapsed0, "cpu": cpu0})

    t0, c0 = time.time(), time.process_time()
    last_val = last_ckpt = t0

    def progress() -> float:
        if args.minutes:
            return (time.time() - t0) / (args.minutes * 60)
        return (step - start_step) / max(1, args.steps - start_step)

    def validate() -> None:
        temp = args.val_temperature
        m = window_metrics(model, diffusion, metric_batches, mean, std, device, temperature=temp)
        each = {d: window_metrics(model, diffusion, b, mean, std, device, temperature=temp)["mpjpe"]
                for d, b in per_dataset.items()}
        history.append({"step": step, "time": elapsed0 + time.time() - t0, "cpu": cpu0 + time.process_time() - c0,
                        "val_mpjpe": m["mpjpe"], "val_temperature": temp,
                        "val_mpjre": m["mpjre"], "val_jitter": m["jitter"], "lr": opt.param_groups[0]["lr"],
                        **{f"val_mpjpe_{d}": v for d, v in each.items()}})
        tqdm.write(f"step {step} ({(elapsed0 + time.time() - t0) / 60:.1f} min): val MPJPE {m['mpjpe']:.2f} cm, "
                   f"MPJRE {m['mpjre']:.2f} deg, jitter {m['jitter']:.1f}"
                   + (f" (temperature {temp:g})" if temp != 1.0 else "")
                   + "".join(f"; {d} {v:.2f} cm" for d, v in each.items()))

    running = None
    bar = tqdm(total=args.steps, initial=step, desc="train", unit="step", dynamic_ncols=True, mininterval=10)
    try:
        while step < args.steps:
            if args.minutes is not None and time.time() - t0 > args.minutes * 60:
                print(f"time budget of {args.minutes} min reached")
                break
            rate = learning_rate(progress(), step - start_step, args.lr, args.warmup, args.schedule)
            for group in opt.param_groups:
                group["lr"] = group["lr_scale"] * rate
            sparse, pose, _ = model_frame(cfg.canonical, *sampler.sample())
            x0 = ((pose.to(device) - mean_d) / std_d)
            lv = train_step(model, opt, diffusion, x0, sparse.to(device), g, timesteps=args.timesteps,
                            sampler_steps=cfg.steps, spread=args.t_spread, chain=args.chain, aux=aux, bf16=args.bf16)
            ema.update(model)
            step += 1
            if not math.isfinite(lv):
                raise RuntimeError(f"loss became {lv} at step {step}")
            running = lv if running is None else 0.98 * running + 0.02 * lv
            bar.update(1)
            bar.set_postfix(loss=f"{running:.4f}", refresh=False)
            now = time.time()
            if step % 50 == 0:
                history.append({"step": step, "loss": running, "time": elapsed0 + now - t0,
                                "cpu": cpu0 + time.process_time() - c0})
            if step % args.val_every == 0:
                history.append({"step": step, "val": validation_loss(model, diffusion, val_batches, mean, std, device)})
            if now - last_val > args.val_minutes * 60:
                validate()
                last_val = time.time()
            if step % args.ckpt_every == 0 or time.time() - last_ckpt > 300:
                save_checkpoint(ckpt_path, model, ema, opt, step, mean, std, cfg, history)
                plot_history(history, out / "loss.png")
                last_ckpt = time.time()
    finally:
        bar.close()
    loop_s = time.time() - t0
    print(f"trained {step - start_step} steps in {loop_s:.2f} s"
          + (f" ({loop_s / (step - start_step):.3f} s/step)" if step > start_step else ""))
    validate()
    save_checkpoint(ckpt_path, model, ema, opt, step, mean, std, cfg, history)
    plot_history(history, out / "loss.png")
    final, choice = pick_final_weights(model, ema, diffusion, metric_batches, mean, std, device,
                                       args.val_temperature)
    minutes = round(trained_seconds(history) / 60, 1)
    meta = {**run_meta(vars(args), datasets, step, minutes, choice, history), "device": device}
    path = save_weights(out / "final.safetensors", final, cfg, mean, std, meta)
    print(f"exported {path}")
    return 0


def pick_final_weights(model, ema: EMA, diffusion: Diffusion, metric_batches, mean, std, device,
                       temperature: float = 1.0) -> tuple[torch.nn.Module, dict]:
    """The raw or the EMA weights, whichever has the lower validation MPJPE (5-step sampler at ``temperature``).

    EMA helps long runs; in a short CPU run a 0.999 EMA still averages in early, worse weights
    (measured: validation loss 0.145 EMA vs 0.104 raw after 2,478 steps).
    """
    raw = window_metrics(model, diffusion, metric_batches, mean, std, device, temperature=temperature)["mpjpe"]
    final = build_denoiser(model.cfg)
    final.load_state_dict(ema.shadow)
    final.to(device)
    smooth = window_metrics(final, diffusion, metric_batches, mean, std, device, temperature=temperature)["mpjpe"]
    if raw < smooth:
        final.load_state_dict(model.state_dict())
    choice = {"weights": "raw" if raw < smooth else "ema", "val_mpjpe_raw": round(raw, 3),
              "val_mpjpe_ema": round(smooth, 3), "val_temperature": temperature}
    return final.cpu(), choice


@dataclass
class Run:
    """A run folder's latest checkpoint, loaded: what export_checkpoint and model.train.fit start from."""

    model: torch.nn.Module
    ema: EMA
    config: ModelConfig
    args: dict
    datasets: list[str]
    step: int
    mean: Tensor
    std: Tensor
    history: list


def load_run(run_dir: str | Path) -> Run:
    run_dir = Path(run_dir).expanduser()
    info = json.loads((run_dir / "config.json").read_text())  # the last segment's args
    cfg = checkpoint_config(run_dir / "checkpoint.safetensors")  # the network itself: the checkpoint's own
    model = build_denoiser(cfg)
    ema = EMA(model, 0.0)
    step, mean, std, history = load_checkpoint(run_dir / "checkpoint.safetensors", model, ema,
                                               torch.optim.AdamW(model.parameters()))
    args = dict(info.get("args", {}))
    datasets = [d for d in args.get("datasets", "bandai2").split(",") if d]
    return Run(model, ema, cfg, args, datasets, step, mean, std, history)


def export_checkpoint(run_dir: str | Path, target: str | Path, dtype: torch.dtype = torch.float32,
                      settings: dict | None = None) -> Path:
    """Export a run's latest checkpoint (e.g. while it is still training): raw or EMA, by validation MPJPE;
    ``settings`` overrides SAMPLING_SETTINGS of the stored config (e.g. a temperature chosen on validation)."""
    from ..corpus.dataset import read_splits
    r = load_run(run_dir)
    cfg = dataclasses.replace(r.config, **(settings or {}))
    config_from_info({"config": cfg.to_dict()}, target)  # a setting out of range fails here, not when loaded
    batches = metric_windows(r.args["data"], read_splits("val", r.datasets), r.config.window,
                             r.args.get("val_windows", 128))
    model, choice = pick_final_weights(r.model, r.ema, Diffusion(), batches, r.mean, r.std, "cpu",
                                       r.args.get("val_temperature", 1.0))
    minutes = round(trained_seconds(r.history) / 60, 1)
    meta = {**run_meta(r.args, r.datasets, r.step, minutes, choice, r.history),
            "stored_dtype": str(dtype).replace("torch.", "")}
    return save_weights(target, model, cfg, r.mean, r.std, meta, dtype=dtype)


def metric_windows(data, stems, window: int, n: int) -> list[tuple[Tensor, Tensor]]:
    """The fixed validation windows of validation MPJPE (seed 7, batches of 32)."""
    from ..corpus.dataset import WindowSampler
    mval = WindowSampler(data, stems, window=window, batch=32, seed=7, augment=False)
    return [mval.sample() for _ in range(max(1, n // 32))]


def dataset_windows(data, split: str, datasets, window: int, n: int,
                    note=None) -> dict[str, list[tuple[Tensor, Tensor]]]:
    """metric_windows of each dataset's own `split`; a dataset with no such take in the cache is left out
    (and passed to note(name, error) when given)."""
    from ..corpus.dataset import read_splits
    out = {}
    for d in datasets:
        try:
            out[d] = metric_windows(data, read_splits(split, [d]), window, n)
        except ValueError as e:
            if note:
                note(d, e)
    return out


RECIPE_KEYS = ("batch", "lr", "schedule", "warmup", "timesteps", "t_spread", "chain", "fk_pos", "fk_vel", "fk_hand", "fk_head",
               "weight_decay", "ema", "config", "set", "init", "bf16", "mirror", "share", "lr_scale",
               "take_balance", "pad_short", "speed", "speed_p")


def recipe(args: dict, datasets) -> dict:
    """What one training process ran with (a segment of a run: each resume may change the rate or the data)."""
    return {"datasets": list(datasets), "minutes": args.get("minutes"), **{k: args.get(k) for k in RECIPE_KEYS}}


def inherited_marks(meta: dict) -> list[dict]:
    """The history marks of the segments a weights file carries: a run started from it (``--init``) begins
    its own history with them, so its export's segments start with the file's."""
    return [{"segment": s.get("recipe"), "step": s["from_step"]} for s in meta.get("segments", []) if "from_step" in s]


def segments(history: list, final_step: int) -> list[dict]:
    """The run's segments from its history, oldest first: steps from..to and each one's recipe. Steps
    trained before segments were recorded (older checkpoints) come first with recipe None."""
    marks = [(h["step"], h["segment"]) for h in history if "segment" in h]
    if not marks or marks[0][0] > 0:
        marks.insert(0, (0, None))
    out = []
    for i, (start, rec) in enumerate(marks):
        end = marks[i + 1][0] if i + 1 < len(marks) else final_step
        if end > start or i + 1 == len(marks):
            out.append({"from_step": start, "to_step": end, "recipe": rec})
    return out


def run_meta(args: dict, datasets, step: int, minutes: float, choice: dict, history: list | None = None) -> dict:
    """Provenance stored in exported weights: data, licence, recipe (the last segment's, and every
    segment's under "segments"), steps, wall-clock minutes and CPU-hours (cpu_seconds)."""
    threads = args.get("threads") or torch.get_num_threads()
    cpu = cpu_seconds(history, threads) if history else minutes * 60 * threads
    return {"data": data_note(datasets), "licence": "CC BY-NC 4.0 (non-commercial)", "licence_note": LICENCE_NOTE,
            "steps": step, "train_minutes": minutes, "cpu_hours": round(cpu / 3600, 2),
            "threads": threads, **{k: args.get(k) for k in RECIPE_KEYS}, **choice,
            "segments": segments(history or [], step)}


if __name__ == "__main__":
    raise SystemExit(main())
