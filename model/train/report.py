"""Ship a selected candidate: score it on the test splits, then rewrite the bundled rows of the results tables.

    python -m model.train.report test ~/.cache/mmd-runs/s44/select_end/i06.safetensors --name i06 \
        --prefix final_s44 --out docs/results
    python -m model.train.report rows ship.json --results docs/results README.md docs/training_log.md

``test`` runs what the README's tables report (5 steps, seed 0, each split raw and after the add-on's default
cleanup) and writes ``PREFIX_NAME_SPLIT[_cleanup].json``, the files ``model.eval --json`` writes. Run it only on
the one candidate the validation rule (``model.train.select``) picked: the test splits never choose.

``rows`` reads those files and a JSON of the describing texts (``ShipNote``'s fields) and replaces, in each
markdown file, the rows marked ``(**bundled**)`` (two raw rows, Bandai-2 then Bandai-1, and one cleanup row per
dataset) and the time-to-accuracy row ``— **shipped** (session P, its end)``. A file named ``training_log.md``
keeps every replaced row below its successor, unmarked, so the log stays a history.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, fields
from pathlib import Path

TEST_DATA = ("bandai:test", "bandai1:test")
RAW_KEYS = ("mpjre", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe", "jitter", "upper_jitter",
            "lower_jitter")
CLEAN_KEYS = ("mpjre", "mpjpe", "mpjve", "hand_pe", "upper_pe", "lower_pe", "root_pe", "jitter")
BUNDLED = " (**bundled**)"
DATASETS = (("bandai", "Bandai-2"), ("bandai1", "Bandai-1"))  # (split label prefix, the tables' name)


def result_file(prefix: str, name: str, spec: str, cleanup: bool) -> str:
    """'final_s44', 'i06', 'bandai1:test', True -> 'final_s44_i06_bandai1_test_cleanup.json'."""
    from .select import split_label

    return f"{prefix}_{name}_{split_label(spec)}{'_cleanup' if cleanup else ''}.json"


def test_candidate(weights: str | Path, *, prefix: str, name: str, out: str | Path, data: tuple[str, ...] = TEST_DATA,
                   cache: str | None = None, steps: int = 5, seed: int = 0, progress: bool = True) -> list[Path]:
    """Score one weights file on each split, raw and cleaned; one JSON per (split, cleanup) in ``out``."""
    from ..cleanup.clean import CleanupOptions
    from ..eval import evaluate

    method = evaluate.load_reconstructor(weights)
    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for spec in data:
        takes = evaluate.resolve_data([spec], fps=method.fps, cache=cache)
        if not takes:
            raise ValueError(f"{spec}: no takes")
        for cleanup in (False, True):
            r = evaluate.evaluate_takes(method, takes, steps=steps, seed=seed, progress=progress,
                                        desc=f"{name} {spec}{' cleanup' if cleanup else ''}",
                                        cleanup=CleanupOptions() if cleanup else None)
            if r.failures:
                raise ValueError(f"{spec}: {len(r.failures)} take(s) failed, first {r.failures[0][0]}: "
                                 f"{r.failures[0][1]}")
            path = out / result_file(prefix, name, spec, cleanup)
            path.write_text(json.dumps(evaluate.result_json(r.metrics), indent=2) + "\n")
            written.append(path)
    return written


@dataclass(frozen=True)
class ShipNote:
    """What the rows say about the shipped weights (the figures come from the test JSONs)."""

    name: str        # the candidate's name in the result files
    prefix: str      # their prefix, e.g. final_s44
    test_desc: str   # the raw rows' first cell
    clean_desc: str  # the cleanup rows' text after "Bandai-N, MMD, "
    tta_desc: str    # the time-to-accuracy row's first cell
    steps: str       # e.g. "108,579"
    minutes: str     # training minutes in all, e.g. "4,764"
    best: str        # the log's best fixed-window MPJPE, cm
    jitter: str      # its jitter
    prev: int        # the session whose row is marked shipped now
    session: int     # this session

    @classmethod
    def from_json(cls, path: str | Path) -> "ShipNote":
        raw = json.loads(Path(path).read_text())
        names = {f.name for f in fields(cls)}
        missing, extra = sorted(names - set(raw)), sorted(set(raw) - names)
        if missing or extra:
            raise ValueError(f"{path}: missing {', '.join(missing) or 'nothing'}; unknown {', '.join(extra) or 'nothing'}")
        return cls(**{k: (int(v) if k in ("prev", "session") else str(v)) for k, v in raw.items()})


def _f2(x: float) -> str:
    return f"{x:.2f}"


def raw_row(res: dict, note: ShipNote) -> str:
    return f"| {note.test_desc}{BUNDLED} | " + " | ".join(_f2(res[k]) for k in RAW_KEYS) + " |"


def clean_row(res: dict, label: str, note: ShipNote) -> str:
    cells = [f"**{_f2(res[k])}**" if k == "mpjpe" else _f2(res[k]) for k in CLEAN_KEYS]
    return f"| {label}, MMD, {note.clean_desc}{BUNDLED} | " + " | ".join(cells) + " |"


def tta_row(note: ShipNote) -> str:
    return (f"| {note.tta_desc} — **shipped** (session {note.session}, its end) | {note.steps} in {note.minutes} min"
            f" | 6.57 cm | {note.best} | **33 / 96 / 373** | {note.jitter} |")


def rewrite(text: str, note: ShipNote, results: dict[tuple[str, bool], dict], *, keep_old: bool,
            where: str = "text") -> str:
    """``text`` with its bundled and shipped rows replaced; ``results[(dataset, cleanup)]`` the test JSONs.

    A ValueError names ``where`` when the rows are not there as expected (two raw, one cleanup row per dataset,
    one shipped row), so a table whose layout changed is never half rewritten."""
    old_mark = f"— **shipped** (session {note.prev}, its end)"
    out, raw_seen, clean_seen, tta_seen = [], 0, set(), 0
    for line in text.split("\n"):
        new = None
        if old_mark in line:
            new, old, tta_seen = tta_row(note), line.replace(old_mark, f"— shipped at the end of session {note.prev}"), tta_seen + 1
        elif line.startswith("|") and BUNDLED in line:
            old = line.replace(BUNDLED, "")
            found = next(((d, lab) for d, lab in DATASETS if line.startswith(f"| {lab}, MMD")), None)
            if found is not None:
                ds, label = found
                new = clean_row(results[(ds, True)], label, note)
                clean_seen.add(ds)
            else:
                if raw_seen >= len(DATASETS):
                    raise ValueError(f"{where}: more than {len(DATASETS)} raw bundled rows")
                new = raw_row(results[(DATASETS[raw_seen][0], False)], note)
                raw_seen += 1
        if new is None:
            out.append(line)
            continue
        out.append(new)
        if keep_old:
            out.append(old)
    want = {d for d, _ in DATASETS}
    if raw_seen != len(DATASETS) or clean_seen != want or tta_seen != 1:
        raise ValueError(f"{where}: found {raw_seen} raw bundled rows, cleanup rows for {sorted(clean_seen)} and "
                         f"{tta_seen} row(s) marked '{old_mark}'; expected {len(DATASETS)}, {sorted(want)} and 1")
    return "\n".join(out)


def load_results(note: ShipNote, folder: str | Path) -> dict[tuple[str, bool], dict]:
    folder = Path(folder)
    out = {}
    for ds, _ in DATASETS:
        for cleanup in (False, True):
            path = folder / result_file(note.prefix, note.name, f"{ds}:test", cleanup)
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no test result (python -m model.train.report test …)")
            out[(ds, cleanup)] = json.loads(path.read_text())
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m model.train.report", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("test", help="score a weights file on the test splits, raw and cleaned")
    t.add_argument("weights")
    t.add_argument("--name", required=True, help="the candidate's name in the result files")
    t.add_argument("--prefix", required=True, help="the result files' prefix, e.g. final_s44")
    t.add_argument("--out", required=True, metavar="DIR")
    t.add_argument("--data", nargs="+", default=list(TEST_DATA), metavar="SPEC")
    t.add_argument("--cache", default=None, metavar="DIR")
    t.add_argument("--no-progress", action="store_true")
    r = sub.add_parser("rows", help="rewrite the bundled rows of markdown files from the test results")
    r.add_argument("note", help="JSON with ShipNote's fields")
    r.add_argument("files", nargs="+", metavar="MARKDOWN")
    r.add_argument("--results", default="docs/results", metavar="DIR")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.cmd == "test":
            for path in test_candidate(args.weights, prefix=args.prefix, name=args.name, out=args.out,
                                       data=tuple(args.data), cache=args.cache, progress=not args.no_progress):
                res = json.loads(path.read_text())
                print(f"{path.name}: MPJPE {res['mpjpe']:.2f} cm, MPJRE {res['mpjre']:.2f}°, jitter {res['jitter']:.2f}")
            return 0
        note = ShipNote.from_json(args.note)
        results = load_results(note, args.results)
        texts = {}
        for f in args.files:  # all checked before any is written
            path = Path(f)
            texts[path] = rewrite(path.read_text(), note, results, keep_old=path.name == "training_log.md",
                                  where=str(path))
        for path, text in texts.items():
            path.write_text(text)
            print(f"{path}: rows rewritten")
        return 0
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
