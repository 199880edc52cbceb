"""Train a denoiser on cached mocap windows.

    python -m model.train --config mmd --data ~/.cache/mmd-data/cache --out runs/mmd [--minutes 60]

AdamW (lr 3e-4, weight decay 1e-4, as the authors), x0-prediction MSE, EMA of the weights, periodic
validation loss, checkpoint + resume (safetensors, no pickle), a loss curve PNG in the run folder and
a final export of the EMA weights with normalisation stats, provenance and the licence note.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from .diffusion import Diffusion
from .network import ModelConfig, build_denoiser, count_parameters, named_config
from .weights import LICENCE_NOTE, save_weights

Tensor = torch.Tensor


def estimate_normalisation(sampler, batches: int = 64) -> tuple[Tensor, Tensor]:
    """Mean/std of the 132-D pose over random training windows (std floored: some 6D entries barely move)."""
    poses = torch.cat([sampler.sample()[1].reshape(-1, 132) for _ in range(batches)])
    return poses.mean(0), poses.std(0).clamp_min(1e-2)


class EMA:
    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(self.decay).add_(v.detach(), alpha=1 - self.decay)
            else:
                self.shadow[k].copy_(v)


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


def load_checkpoint(path: Path, model, ema: EMA, opt: torch.optim.Optimizer):
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    t = load_file(str(path))
    model.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
    ema.shadow = {k[4:]: v for k, v in t.items() if k.startswith("ema.")}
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
        x0 = ((pose - mean) / std).to(device)
        tot += diffusion.training_loss(model, x0, sparse.to(device), generator=g).item()
    model.train()
    return tot / max(1, len(batches))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="mmd", help="a name from model.network.CONFIGS")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, JSON values")
    ap.add_argument("--data", default=None, help="dataset cache folder (python -m model.dataset)")
    ap.add_argument("--out", required=True, help="run folder")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--ema", type=float, default=0.999)
    ap.add_argument("--steps", type=int, default=200000, help="stop after this many optimiser steps")
    ap.add_argument("--minutes", type=float, default=None, help="stop after this much wall-clock time")
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--ckpt-every", type=int, default=250)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--export", metavar="WEIGHTS", help="only export the EMA weights of --out's checkpoint to WEIGHTS")
    args = ap.parse_args(argv)
    if args.export:
        print(f"exported {export_checkpoint(args.out, args.export)}")
        return 0

    if not args.data:
        ap.error("--data is required for training")
    from .dataset import WindowSampler
    from .inference import resolve_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    overrides = {}
    for kv in args.set:
        k, _, v = kv.partition("=")
        overrides[k] = json.loads(v)
    cfg = named_config(args.config, **overrides)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "args": vars(args)}, indent=2))

    torch.manual_seed(args.seed)
    sampler = WindowSampler(args.data, "train", window=cfg.window, batch=args.batch, seed=args.seed, augment=True)
    val_sampler = WindowSampler(args.data, "val", window=cfg.window, batch=args.batch, seed=99, augment=False)
    val_batches = [val_sampler.sample() for _ in range(8)]

    model = build_denoiser(cfg).to(device)
    print(f"{args.config}: {count_parameters(model) / 1e6:.2f} M parameters on {device}")
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    ema = EMA(model, args.ema)
    diffusion = Diffusion()
    ckpt_path = out / "checkpoint.safetensors"
    history: list = []
    if ckpt_path.exists():
        step, mean, std, history = load_checkpoint(ckpt_path, model, ema, opt)
        print(f"resumed from {ckpt_path} at step {step}")
    else:
        step = 0
        mean, std = estimate_normalisation(sampler)
    mean_d, std_d = mean.to(device), std.to(device)
    g = torch.Generator().manual_seed(args.seed + step)

    t0 = time.time()
    running = None
    bar = tqdm(total=args.steps, initial=step, desc="train", unit="step", dynamic_ncols=True)
    try:
        while step < args.steps:
            if args.minutes is not None and time.time() - t0 > args.minutes * 60:
                print(f"time budget of {args.minutes} min reached")
                break
            sparse, pose = sampler.sample()
            x0 = ((pose.to(device) - mean_d) / std_d)
            loss = diffusion.training_loss(model, x0, sparse.to(device), generator=g)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            ema.update(model)
            step += 1
            lv = loss.item()
            if not math.isfinite(lv):
                raise RuntimeError(f"loss became {lv} at step {step}")
            running = lv if running is None else 0.98 * running + 0.02 * lv
            bar.update(1)
            bar.set_postfix(loss=f"{running:.4f}")
            if step % 50 == 0:
                history.append({"step": step, "loss": running, "time": time.time() - t0})
            if step % args.val_every == 0:
                history.append({"step": step, "val": validation_loss(model, diffusion, val_batches, mean, std, device)})
                tqdm.write(f"step {step}: train {running:.4f} val {history[-1]['val']:.4f}")
            if step % args.ckpt_every == 0:
                save_checkpoint(ckpt_path, model, ema, opt, step, mean, std, cfg, history)
                plot_history(history, out / "loss.png")
    finally:
        bar.close()
    save_checkpoint(ckpt_path, model, ema, opt, step, mean, std, cfg, history)
    plot_history(history, out / "loss.png")
    final, choice = pick_final_weights(model, ema, diffusion, val_batches, mean, std, device)
    meta = {
        "data": "Bandai Namco Research Motion Dataset 2 (train split, splits/bandai_train.txt), retargeted to SMPL, 60 fps",
        "licence": "CC BY-NC 4.0 (non-commercial)",
        "licence_note": LICENCE_NOTE,
        "steps": step, "batch": args.batch, "lr": args.lr, "weight_decay": args.weight_decay, "ema": args.ema,
        "train_minutes": round((time.time() - t0) / 60, 1), "device": device, "config_name": args.config,
        **choice,
    }
    path = save_weights(out / "final.safetensors", final, cfg, mean, std, meta)
    print(f"exported {path}")
    return 0


def pick_final_weights(model, ema: EMA, diffusion: Diffusion, val_batches, mean, std, device) -> tuple[torch.nn.Module, dict]:
    """The raw or the EMA weights, whichever has the lower validation loss.

    EMA helps long runs; in a short CPU run (a few thousand steps) a 0.999 EMA still averages in
    early, worse weights (measured: validation 0.145 EMA vs 0.104 raw after 2,478 steps).
    """
    raw = validation_loss(model, diffusion, val_batches, mean, std, device)
    final = build_denoiser(model.cfg)
    final.load_state_dict(ema.shadow)
    final.to(device)
    smooth = validation_loss(final, diffusion, val_batches, mean, std, device)
    if raw < smooth:
        final.load_state_dict(model.state_dict())
    choice = {"weights": "raw" if raw < smooth else "ema", "val_loss_raw": round(raw, 5), "val_loss_ema": round(smooth, 5)}
    return final.cpu(), choice


def export_checkpoint(run_dir: str | Path, target: str | Path, data_note: str | None = None) -> Path:
    """Export a run's latest checkpoint (e.g. while it is still training): raw or EMA weights, by validation loss."""
    run_dir = Path(run_dir)
    info = json.loads((run_dir / "config.json").read_text())
    cfg = ModelConfig.from_dict(info["config"])
    model = build_denoiser(cfg)
    ema = EMA(model, 0.0)
    opt = torch.optim.AdamW(model.parameters())
    step, mean, std, history = load_checkpoint(run_dir / "checkpoint.safetensors", model, ema, opt)
    from .dataset import WindowSampler
    args = info.get("args", {})
    val = WindowSampler(args["data"], "val", window=cfg.window, batch=args.get("batch", 32), seed=99, augment=False)
    model, choice = pick_final_weights(model, ema, Diffusion(), [val.sample() for _ in range(8)], mean, std, "cpu")
    meta = {
        "data": data_note or "Bandai Namco Research Motion Dataset 2 (train split, splits/bandai_train.txt), "
                             "retargeted to SMPL, 60 fps",
        "licence": "CC BY-NC 4.0 (non-commercial)", "licence_note": LICENCE_NOTE, "steps": step,
        "batch": args.get("batch"), "lr": args.get("lr"), "weight_decay": args.get("weight_decay"),
        "ema": args.get("ema"), "config_name": args.get("config"),
        "train_minutes": round(history[-1].get("time", 0) / 60, 1) if history else None, **choice,
    }
    return save_weights(target, model, cfg, mean, std, meta)


if __name__ == "__main__":
    raise SystemExit(main())
