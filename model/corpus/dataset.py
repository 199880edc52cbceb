"""Bandai Namco training data: BVH -> SMPL cache, deterministic splits, window sampler.

    python -m model.corpus.dataset --src ~/.cache/mmd-data/Bandai-Namco-Research-Motiondataset-2 \\
                            --cache ~/.cache/mmd-data/cache

converts every take (BVH -> `retarget` -> 60 fps by time) into ``<cache>/takes/<stem>.npz``
(float32, no pickle) holding
    pose6d (N, 132)  local rotations in 6D (joint 0 = root orientation), the model's output
    sparse (N, 54)   tracking input exactly as `model.features.sparse_from_motion` computes it over the
                     whole take (a window cut at frame s > 0 keeps the true velocity s-1 -> s)
    trans  (N, 3)    root translation (SMPL semantics), fps, content, style
and ``<cache>/index.json`` (frames per take, failures with their message, timing). Takes that fail
are reported and skipped; existing files are kept unless --force.

Splits: 80/10/10 by take, stratified by the content label in the file name
(``dataset-2_<content>_<style>_<nnn>``), ordered inside each content by a SHA-256 of the stem, so
the split depends only on the names. Written to splits/bandai_{train,val,test}.txt.

The data is CC BY-NC 4.0 (Bandai Namco Research Inc.): the cache and anything trained on it are
non-commercial; never commit the cache.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np
import torch

from ..body import features
from ..body import skeleton
from ..body.motion import Motion
from ..body.canonical import turn_windows
from ..body.mirror import mirror_window
from ..body.tempo import retime_windows, window_positions
from ..geom.rotations import yaw_matrix
from ..mocap.io import iter_motion_files, load_motion
from ..paths import SPLITS_DIR

Tensor = torch.Tensor
SPLIT_NAMES = ("train", "val", "test")
SPLIT_FRACTIONS = (0.8, 0.1, 0.1)
SPLIT_SALT = "bandai-namco-2/v1"
# dataset name -> (split file prefix, split salt). Bandai-2 keeps its original files and salt so its test
# numbers stay comparable; Bandai-1 has its own stratified split.
DATASETS = {"bandai2": ("bandai", SPLIT_SALT), "bandai1": ("bandai1", "bandai-namco-1/v1")}
DEFAULT_DATASETS = ("bandai2", "bandai1")
_NAME = re.compile(r"^dataset-(?P<dataset>[12])_(?P<content>[a-z]+(?:-[a-z]+)*)_(?P<style>[a-z]+(?:-[a-z]+)*)"
                   r"_(?P<number>\d+)$")
CACHE_VERSION = 1


# ----------------------------------------------------------------------------------------------
# names and splits

def parse_take_name(stem: str) -> tuple[str, str, int]:
    """'dataset-2_walk-turn-left_normal_001' -> ('walk-turn-left', 'normal', 1)."""
    m = _NAME.match(stem)
    if not m:
        raise ValueError(f"{stem}: take name is not dataset-<1|2>_<content>_<style>_<nnn>")
    return m["content"], m["style"], int(m["number"])


def dataset_of(stem: str) -> str:
    """'dataset-1_bow_angry_001' -> 'bandai1'; names of neither dataset raise ValueError."""
    m = _NAME.match(stem)
    if not m:
        raise ValueError(f"{stem}: take name is not dataset-<1|2>_<content>_<style>_<nnn>")
    return f"bandai{m['dataset']}"


def make_splits(stems: Sequence[str], fractions: tuple[float, float, float] = SPLIT_FRACTIONS,
                salt: str = SPLIT_SALT) -> dict[str, list[str]]:
    """Deterministic split by take, stratified by content: per content, takes ordered by
    sha256(salt + stem); the first round(n * val) go to val, the next round(n * test) to test."""
    groups: dict[str, list[str]] = {}
    for s in sorted(set(stems)):
        groups.setdefault(parse_take_name(s)[0], []).append(s)
    out: dict[str, list[str]] = {k: [] for k in SPLIT_NAMES}
    for content in sorted(groups):
        items = sorted(groups[content], key=lambda s: hashlib.sha256(f"{salt}/{s}".encode()).hexdigest())
        n = len(items)
        n_val = int(round(n * fractions[1]))
        n_test = int(round(n * fractions[2]))
        out["val"] += items[:n_val]
        out["test"] += items[n_val:n_val + n_test]
        out["train"] += items[n_val + n_test:]
    return {k: sorted(v) for k, v in out.items()}


def _dataset(name: str) -> tuple[str, str]:
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
    return DATASETS[name]


def split_path(split: str, splits_dir: str | Path | None = None, dataset: str = "bandai2") -> Path:
    """<splits_dir or splits/>/<prefix>_<split>.txt (prefix 'bandai' for Bandai-2, 'bandai1' for Bandai-1)."""
    return Path(splits_dir or SPLITS_DIR) / f"{_dataset(dataset)[0]}_{split}.txt"


def write_splits(splits: dict[str, list[str]], splits_dir: str | Path | None = None,
                 dataset: str = "bandai2") -> list[Path]:
    """Write one stem per line to <splits_dir>/<prefix>_<split>.txt."""
    paths = []
    for name, stems in splits.items():
        p = split_path(name, splits_dir, dataset)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("".join(f"{s}\n" for s in stems))
        paths.append(p)
    return paths


def read_split(split: str | Path | Sequence[str], splits_dir: str | Path | None = None,
               dataset: str = "bandai2") -> list[str]:
    """Stems of a split: 'train' / 'val' / 'test' (of `dataset`), a split file path, or a list of stems."""
    if isinstance(split, (list, tuple)):
        return list(split)
    p = Path(split)
    if not p.is_file():
        p = split_path(str(split), splits_dir, dataset)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: split file not found (run python -m model.corpus.dataset --write-splits)")
    return [ln.strip() for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def read_splits(split: str, datasets: Sequence[str] = DEFAULT_DATASETS,
                splits_dir: str | Path | None = None) -> list[str]:
    """The union of one split ('train' / 'val' / 'test') over several datasets, in dataset order."""
    return [s for d in datasets for s in read_split(split, splits_dir, d)]


# ----------------------------------------------------------------------------------------------
# cache

def take_arrays(motion: Motion) -> dict[str, np.ndarray]:
    """The cached arrays of one take (float32 pose6d / sparse / trans)."""
    rest = skeleton.rest_joints(motion.gender if motion.gender in skeleton.GENDERS else "male", dtype=torch.float64)
    local = motion.local_rot.float()
    sparse = features.sparse_from_motion(local.double(), motion.trans.double(), rest)
    return {
        "pose6d": features.pose_to_6d(local).numpy().astype(np.float32),
        "sparse": sparse.numpy().astype(np.float32),
        "trans": motion.trans.numpy().astype(np.float32),
        "fps": np.array(float(motion.fps)),
    }


def _source_files(src: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(src, (str, Path)) and (Path(src).expanduser() / "data").is_dir():
        src = Path(src).expanduser() / "data"
    return [f for f in iter_motion_files(src) if f.suffix.lower() == ".bvh"]


def build_cache(src: str | Path | Sequence[str | Path], cache_dir: str | Path, fps: float = 60.0,
                force: bool = False, progress: bool = True, joint_map=None) -> dict:
    """Convert every BVH under `src` (a dataset root with data/, a folder, or files) into the cache.

    Returns the index (also written to <cache_dir>/index.json): takes {stem: {frames, content,
    style}}, failed {stem: message}, seconds.
    """
    from tqdm import tqdm

    cache_dir = Path(cache_dir).expanduser()
    takes_dir = cache_dir / "takes"
    takes_dir.mkdir(parents=True, exist_ok=True)
    files = _source_files(src)
    t0 = time.time()
    index = {"version": CACHE_VERSION, "fps": fps, "source": str(src) if isinstance(src, (str, Path)) else "files",
             "takes": {}, "failed": {}}
    bar = tqdm(files, desc="converting", unit="take", disable=not progress, dynamic_ncols=True)
    for f in bar:
        stem = f.stem
        out = takes_dir / f"{stem}.npz"
        try:
            try:
                content, style, _ = parse_take_name(stem)
            except ValueError:
                content, style = "", ""
            if out.is_file() and not force:
                with np.load(out, allow_pickle=False) as z:
                    frames = int(z["pose6d"].shape[0])
            else:
                frames = write_take(takes_dir, stem, take_arrays(load_motion(f, joint_map=joint_map, fps=fps)),
                                    content, style)
            index["takes"][stem] = {"frames": frames, "content": content, "style": style}
        except Exception as e:  # noqa: BLE001 - a bad take is reported and skipped, never fatal
            index["failed"][stem] = f"{type(e).__name__}: {e}"
            bar.write(f"FAILED {f}: {e}")
    index["seconds"] = round(time.time() - t0, 1)
    return write_index(cache_dir, index)


def write_take(takes_dir: Path, stem: str, arrays: dict[str, np.ndarray], content: str, style: str) -> int:
    """Write one take's cache file (through a temporary name, so a crash leaves no half file); its frames."""
    out = takes_dir / f"{stem}.npz"
    tmp = out.with_name(out.stem + ".tmp.npz")
    np.savez(tmp, content=np.array(content), style=np.array(style), **arrays)
    tmp.replace(out)
    return int(arrays["pose6d"].shape[0])


def write_index(cache_dir: Path, index: dict) -> dict:
    """Total the frames and write <cache>/index.json."""
    index["frames"] = sum(t["frames"] for t in index["takes"].values())
    (cache_dir / "index.json").write_text(json.dumps(index, indent=1, sort_keys=True))
    return index


def load_take(cache_dir: str | Path, stem: str) -> dict[str, np.ndarray]:
    """The cached arrays of one take."""
    p = Path(cache_dir).expanduser() / "takes" / f"{stem}.npz"
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_split_motions(cache_dir: str | Path, split: str | Path | Sequence[str] = "test",
                       splits_dir: str | Path | None = None) -> list[Motion]:
    """Every cached take of a split as a `Motion` (for evaluation); takes missing from the cache are skipped."""
    out = []
    for stem in read_split(split, splits_dir):
        p = Path(cache_dir).expanduser() / "takes" / f"{stem}.npz"
        if not p.is_file():
            continue
        t = load_take(cache_dir, stem)
        local = features.pose_from_6d(torch.from_numpy(t["pose6d"]))
        out.append(Motion(local_rot=local, trans=torch.from_numpy(t["trans"]), fps=float(t["fps"]),
                          gender="male", source=stem,
                          meta={"content": str(t["content"]), "style": str(t["style"])}))
    return out


# ----------------------------------------------------------------------------------------------
# window sampler

class WindowSampler:
    """Random training windows from the cached takes of a split.

    Each batch is (sparse (B, window, 54), pose6d (B, window, 132)) float32. Window starts are drawn
    uniformly (with replacement) over every start that fits inside a take, so every frame of the
    split is equally likely to be sampled except within `window` frames of a take's ends; takes
    shorter than `window` are skipped (listed in `skipped_short`), or with `pad_short` held at their first frame
    to one window, as inference pads a short recording (listed in `padded_short`). With `augment`, each window gets
    a random yaw about world Z in [0, 2 pi) and a random horizontal shift in [-shift_range,
    shift_range]^2 metres (see `body.canonical.turn_windows`), and with probability `mirror` it is first
    mirrored left-right (`body.mirror.mirror_window`: the same motion performed by the mirrored body, its
    tracking exact on the male skeleton that retargeted takes use and training's FK assumes, so a model
    cannot learn one handedness only). `shares` (e.g. {"bandai1": 0.33}) draws that fraction of the windows from
    each named dataset, uniformly over its starts; datasets it does not name share the rest in proportion to
    their starts (a small dataset is otherwise seen as rarely as it is small: Bandai-1 is 7 % of the frames).
    `take_balance` B in [0, 1] spreads a dataset's windows over its takes in proportion to starts ** (1 - B):
    0 every start equally likely (long takes dominate), 1 every take equally likely, as the evaluation's
    MPJPE weighs them (a mean over takes: a 50-start dash counts as much as a 3,700-start dance).
    `speed` (low, high) replays a window, with probability `speed_p`, at a speed log-uniform in that range,
    about its centre and inside its take (`body.tempo`): the same action at tempi it was not performed at.
    Iterating yields one epoch (len(self) batches).
    """

    def __init__(self, cache_dir: str | Path, split: str | Path | Sequence[str] = "train", window: int = 96,
                 batch: int = 64, seed: int = 0, augment: bool = True, splits_dir: str | Path | None = None,
                 shift_range: float = 1.0, mirror: float = 0.0, shares: Mapping[str, float] | None = None,
                 take_balance: float = 0.0, pad_short: bool = False,
                 speed: tuple[float, float] | None = None, speed_p: float = 0.5) -> None:
        if window < 1 or batch < 1:
            raise ValueError(f"window and batch must be positive, got window={window}, batch={batch}")
        if not 0.0 <= mirror <= 1.0:
            raise ValueError(f"mirror must be a probability in 0..1, got {mirror}")
        if not 0.0 <= take_balance <= 1.0:
            raise ValueError(f"take_balance must be in 0..1, got {take_balance}")
        if speed is not None and not (0.0 < speed[0] <= speed[1] and 0.0 <= speed_p <= 1.0):
            raise ValueError(f"speed needs 0 < low <= high and a probability speed_p in 0..1, got {speed}, {speed_p}")
        self.speed = (float(speed[0]), float(speed[1])) if speed is not None else None
        self.speed_p = float(speed_p)
        self.window, self.batch, self.augment, self.shift_range = window, batch, augment, float(shift_range)
        self.mirror = float(mirror)
        stems = read_split(split, splits_dir)
        sparse, pose, starts = [], [], []
        self.missing: list[str] = []
        self.skipped_short: list[str] = []
        self.padded_short: list[str] = []
        self.stems: list[str] = []
        offset = 0
        for stem in stems:
            p = Path(cache_dir).expanduser() / "takes" / f"{stem}.npz"
            if not p.is_file():
                self.missing.append(stem)
                continue
            with np.load(p, allow_pickle=False) as z:
                s, q = z["sparse"], z["pose6d"]
            n = s.shape[0]
            if n < window and pad_short:  # as Reconstructor.run pads a short recording: its first frame held
                s, q = (np.concatenate([a[:1].repeat(window - n, axis=0), a]) for a in (s, q))
                self.padded_short.append(stem)
                n = window
            elif n < window:
                self.skipped_short.append(stem)
                continue
            sparse.append(s)
            pose.append(q)
            starts.append(np.arange(offset, offset + n - window + 1))
            self.stems.append(stem)
            offset += n
        if not sparse:
            raise ValueError(f"{cache_dir}: no cached take of split {split!r} has {window} frames "
                             f"({len(self.missing)} missing, {len(self.skipped_short)} too short)")
        self.sparse = torch.from_numpy(np.concatenate(sparse))
        self.pose6d = torch.from_numpy(np.concatenate(pose))
        self.starts = torch.from_numpy(np.concatenate(starts))
        self.generator = torch.Generator().manual_seed(seed)
        self._steps = torch.arange(window)
        # each take's first frame (= its first start, ascending) and number of starts (its frames - window + 1)
        self._take_first = torch.from_numpy(np.array([st[0] for st in starts]))
        self._take_count = torch.from_numpy(np.array([len(st) for st in starts]))
        self.shares: dict[str, float] | None = None
        if shares:
            self._set_shares(dict(shares), [np.full(len(st), i) for i, st in enumerate(starts)])
        self.take_balance = float(take_balance)
        self._take_prob: Tensor | None = None
        if take_balance > 0:
            self._set_take_balance()

    def _set_shares(self, shares: dict[str, float], take_of_start: list[np.ndarray]) -> None:
        """Group the starts by dataset (sorted, with offsets) and fix each group's probability."""
        names = [dataset_of(stem) for stem in self.stems]
        found = sorted(set(names))
        unknown = sorted(set(shares) - set(found))
        if unknown:
            raise ValueError(f"shares name {', '.join(unknown)}, which has no take here (datasets: {', '.join(found)})")
        if any(not 0.0 < v <= 1.0 for v in shares.values()) or sum(shares.values()) > 1.0 + 1e-9:
            raise ValueError(f"shares must be fractions in (0, 1] summing to at most 1, got {shares}")
        group = np.array([found.index(n) for n in names])[np.concatenate(take_of_start)]
        order = np.argsort(group, kind="stable")
        counts = np.bincount(group, minlength=len(found))
        rest = [d for d in found if d not in shares]
        left = 1.0 - sum(shares.values())
        if rest and left <= 1e-9:
            raise ValueError(f"shares {shares} leave nothing for {', '.join(rest)}")
        rest_starts = sum(int(counts[found.index(d)]) for d in rest)
        prob = [shares[d] if d in shares else left * counts[i] / rest_starts for i, d in enumerate(found)]
        self.starts = self.starts[torch.from_numpy(order)]
        self._group_count = torch.from_numpy(counts)
        self._group_offset = torch.from_numpy(np.concatenate([[0], np.cumsum(counts)[:-1]]))
        self._group_prob = torch.tensor(prob, dtype=torch.float64)
        self.shares = {d: float(p) for d, p in zip(found, prob)}

    def _set_take_balance(self) -> None:
        """Each take's probability: its dataset's share (--share, else the dataset's fraction of the starts)
        split over the dataset's takes in proportion to count ** (1 - take_balance)."""
        names = np.array([dataset_of(stem) for stem in self.stems])
        count = self._take_count.numpy()
        share = self.shares or {d: float(count[names == d].sum() / count.sum()) for d in sorted(set(names))}
        w = count.astype(np.float64) ** (1.0 - self.take_balance)
        prob = np.array([share[d] * w[i] / w[names == d].sum() for i, d in enumerate(names)])
        self._take_prob = torch.from_numpy(prob)

    @property
    def num_frames(self) -> int:
        return int(self.sparse.shape[0])

    def __len__(self) -> int:
        return max(1, int(self.starts.numel()) // self.batch)

    def sample(self) -> tuple[Tensor, Tensor]:
        """One batch (sparse (B, W, 54), pose6d (B, W, 132))."""
        if self._take_prob is not None:  # a take by its probability, then a start of it uniformly
            t = torch.multinomial(self._take_prob, self.batch, replacement=True, generator=self.generator)
            u = torch.rand(self.batch, generator=self.generator, dtype=torch.float64)
            first = self._take_first[t] + (u * self._take_count[t]).long().clamp_max(self._take_count[t] - 1)
        elif self.shares is None:
            first = self.starts[torch.randint(0, self.starts.numel(), (self.batch,), generator=self.generator)]
        else:  # a dataset by its share, then a start of it uniformly
            g = torch.multinomial(self._group_prob, self.batch, replacement=True, generator=self.generator)
            u = torch.rand(self.batch, generator=self.generator, dtype=torch.float64)
            pick = self._group_offset[g] + (u * self._group_count[g]).long().clamp_max(self._group_count[g] - 1)
            first = self.starts[pick]
        idx = first[:, None] + self._steps[None, :]
        sparse, pose = self.sparse[idx], self.pose6d[idx]
        if self.augment and self.speed is not None:  # (no draw when off: the stream of earlier runs is kept)
            sparse, pose = self._retime(first, sparse, pose)
        if self.augment and self.mirror > 0:  # (no draw when off: the stream of earlier runs is kept)
            flip = torch.rand(self.batch, generator=self.generator) < self.mirror
            sparse[flip], pose[flip] = mirror_window(sparse[flip], pose[flip])  # male rest joints, as train.loop's FK
        if self.augment:
            yaw = yaw_matrix(torch.rand(self.batch, generator=self.generator) * (2 * math.pi))
            shift = torch.zeros(self.batch, 3)
            shift[:, :2] = (torch.rand(self.batch, 2, generator=self.generator) * 2 - 1) * self.shift_range
            sparse, pose = turn_windows(sparse, pose, yaw, shift)
        return sparse, pose

    def _retime(self, first: Tensor, sparse: Tensor, pose: Tensor) -> tuple[Tensor, Tensor]:
        """With probability speed_p a window is replayed at a speed log-uniform in `speed` (body.tempo)."""
        pick = torch.rand(self.batch, generator=self.generator) < self.speed_p
        log_lo, log_hi = math.log(self.speed[0]), math.log(self.speed[1])
        speed = torch.exp(log_lo + (log_hi - log_lo) * torch.rand(self.batch, generator=self.generator,
                                                                  dtype=torch.float64))
        if pick.any():
            f = first[pick]
            take = torch.searchsorted(self._take_first, f, right=True) - 1  # the take each window starts in
            lo = self._take_first[take]
            hi = lo + self._take_count[take] + self.window - 2  # its last frame
            pos, _ = window_positions(f, speed[pick], self.window, lo, hi)
            sparse[pick], pose[pick] = retime_windows(self.sparse, self.pose6d, pos)
        return sparse, pose

    def __iter__(self) -> Iterator[tuple[Tensor, Tensor]]:
        for _ in range(len(self)):
            yield self.sample()


# ----------------------------------------------------------------------------------------------
# CLI

def main(argv: list[str] | None = None) -> int:
    """CLI: write the splits if needed, then build the cache."""
    ap = argparse.ArgumentParser(prog="python -m model.corpus.dataset", description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", type=Path, nargs="+", default=[Path("~/.cache/mmd-data/Bandai-Namco-Research-Motiondataset-2"),
                                                       Path("~/.cache/mmd-data/Bandai-Namco-Research-Motiondataset-1")],
                    help="dataset roots (or folders of BVH files); default: Bandai-2 and Bandai-1")
    ap.add_argument("--cache", type=Path, default=Path("~/.cache/mmd-data/cache"))
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--force", action="store_true", help="re-convert takes already in the cache")
    ap.add_argument("--write-splits", action="store_true", help="(re)write splits/bandai_*.txt from the source names")
    ap.add_argument("--splits-only", action="store_true", help="only write the splits")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    srcs = [s.expanduser() for s in args.src]
    files = [f for s in srcs for f in _source_files(s)]
    by_dataset: dict[str, list[str]] = {}
    for f in files:
        try:
            by_dataset.setdefault(dataset_of(f.stem), []).append(f.stem)
        except ValueError:
            pass
    for name, stems in by_dataset.items():
        if args.write_splits or args.splits_only or not split_path("train", dataset=name).is_file():
            salt = _dataset(name)[1]
            paths = write_splits(make_splits(stems, salt=salt), dataset=name)
            print("wrote " + ", ".join(f"{p} ({len(read_split(p))})" for p in paths))
    if args.splits_only:
        return 0
    index = build_cache(files, args.cache, fps=args.fps, force=args.force, progress=not args.no_progress)
    print(f"{len(index['takes'])} takes, {index['frames']} frames at {args.fps:g} fps in {index['seconds']} s "
          f"-> {args.cache.expanduser()}; {len(index['failed'])} failed")
    for stem, msg in index["failed"].items():
        print(f"  FAILED {stem}: {msg}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
