"""A training step at a git revision beside today's, in alternating processes.

    OMP_NUM_THREADS=1 python -m model.bench.train_ab --rev 765cf15 [--configs mmd_small,mmd_mid] [--rounds 3]

Why: a training-speed change is judged side by side (this machine's timings swing with any other process),
and a whole step at another revision needs that revision's package, so each round runs one process per tree,
one after the other: `git archive REV` unpacked into a temporary folder (plus the untracked SMPL rest-joint
table) and the working tree. Each process times `train.loop.train_step` (batch 32, the config's window, bf16 autocast,
FK losses, the shipped recipe's step) for every config: the median of the steps after two warm-up steps,
and a hash of the parameters afterwards (equal hashes: the revisions train bit-identically).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

STEP = r"""
import hashlib, json, statistics, sys, time
import torch
torch.set_num_threads(1)
from model.nn.network import named_config, build_denoiser
from model.nn.diffusion import Diffusion
from model.train.loop import make_optimizer, train_step, fk_loss
out = {}
for name in sys.argv[1].split(","):
    torch.manual_seed(0)
    cfg = named_config(name, canonical=True)
    m = build_denoiser(cfg)
    opt = make_optimizer(m, 1e-4)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(32, cfg.window, 132, generator=torch.Generator().manual_seed(5))
    sp = torch.randn(32, cfg.window, 54, generator=torch.Generator().manual_seed(6))
    aux = fk_loss(torch.zeros(132), torch.ones(132), 1.0, 0.1)
    ts = []
    for i in range(int(sys.argv[2]) + 2):
        t0 = time.perf_counter()
        train_step(m, opt, Diffusion(), x0, sp, g, timesteps="sampler", sampler_steps=5, aux=aux, bf16=True)
        if i >= 2:
            ts.append(time.perf_counter() - t0)
    h = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in m.parameters())).hexdigest()[:12]
    out[name] = {"s": statistics.median(ts), "hash": h}
print(json.dumps(out))
"""


def unpack(rev: str, folder: Path) -> Path:
    data = subprocess.run(["git", "archive", rev], check=True, capture_output=True, cwd=ROOT).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(folder, filter="data")
    rest = ROOT / "model" / "data" / "smpl_rest_joints.json"
    if rest.is_file():
        (folder / "model" / "data").mkdir(parents=True, exist_ok=True)
        (folder / "model" / "data" / rest.name).write_bytes(rest.read_bytes())
    return folder


def time_tree(tree: Path, configs: str, steps: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", STEP, configs, str(steps)], cwd=tree, capture_output=True,
                         text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"the training step in {tree} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rev", required=True, help="git revision to compare with the working tree")
    ap.add_argument("--configs", default="mmd_small,mmd_mid")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=6, help="timed steps per process (after 2 warm-up steps)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        old = unpack(args.rev, Path(tmp))
        for _ in range(args.rounds):
            runs["old"].append(time_tree(old, args.configs, args.steps))
            runs["new"].append(time_tree(ROOT, args.configs, args.steps))
    summary = {}
    for name in args.configs.split(","):
        o = statistics.median(r[name]["s"] for r in runs["old"])
        n = statistics.median(r[name]["s"] for r in runs["new"])
        same = runs["old"][0][name]["hash"] == runs["new"][0][name]["hash"]
        summary[name] = {"old_s": round(o, 4), "new_s": round(n, 4), "speedup": round(o / n, 3), "same_bits": same}
        print(f"{name}: {args.rev} {o:.3f} s/step, working tree {n:.3f} s/step: {o / n:.2f}x"
              f"{' (bit-identical parameters)' if same else ''}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rev": args.rev, "summary": summary, "runs": runs}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
