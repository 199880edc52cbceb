"""Per-group means of an evaluation: by action (content), style, (action, style) pair, or by whether a
take's pair was seen in training.

Bandai-1's test takes each pair an action with a style that no training take pairs, while every Bandai-2
test take's pair is among the training takes; grouping shows which of the two a number measures. Groups
come from the take name (``dataset-<1|2>_<content>_<style>_<nnn>``, an optional ``bandai1:`` prefix);
takes named otherwise fall in :data:`UNGROUPED`. Each group is an equal-weight mean over its takes, as the
whole result is (``metrics.average_metrics``).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence

from . import metrics

GROUP_KEYS = ("content", "style", "pair", "seen")
UNGROUPED = "(other)"


def _stem(name: str) -> str:
    """'bandai1:dataset-1_bow_tired_001' -> 'dataset-1_bow_tired_001'."""
    return name.rpartition(":")[2]


def _pair(stem: str) -> tuple[str, str] | None:
    from ..corpus.dataset import parse_take_name

    try:
        content, style, _ = parse_take_name(stem)
    except ValueError:
        return None
    return content, style


def training_pairs(datasets: Iterable[str] = ("bandai2", "bandai1"),
                   read: Callable[[str, str], Sequence[str]] | None = None) -> dict[str, set[tuple[str, str]]]:
    """{dataset: the (content, style) pairs of its training split}; `read(split, dataset)` -> stems
    (default: the shipped split files)."""
    from ..corpus import dataset

    read = read or (lambda split, d: dataset.read_split(split, dataset=d))
    out: dict[str, set[tuple[str, str]]] = {}
    for d in datasets:
        out[d] = {p for p in map(_pair, read("train", d)) if p is not None}
    return out


def group_of(name: str, key: str, seen: Mapping[str, set[tuple[str, str]]] | None = None) -> str:
    """The group of one take name under `key` (one of GROUP_KEYS); `seen` is ``training_pairs()``'s
    answer, needed for ``key="seen"``."""
    if key not in GROUP_KEYS:
        raise ValueError(f"group key {key!r}: expected one of {', '.join(GROUP_KEYS)}")
    stem = _stem(name)
    pair = _pair(stem)
    if pair is None:
        return UNGROUPED
    if key == "content":
        return pair[0]
    if key == "style":
        return pair[1]
    if key == "pair":
        return f"{pair[0]} / {pair[1]}"
    if seen is None:
        raise ValueError('group key "seen" needs the training pairs (groups.training_pairs())')
    from ..corpus.dataset import dataset_of

    return "pair seen in training" if pair in seen.get(dataset_of(stem), set()) else "pair unseen in training"


def group_metrics(per_sequence: Sequence[tuple[str, Mapping[str, float]]], key: str,
                  seen: Mapping[str, set[tuple[str, str]]] | None = None) -> dict[str, dict[str, float]]:
    """{group: averaged metrics of its takes} for (take name, metrics) pairs, groups sorted by name."""
    members: dict[str, list[Mapping[str, float]]] = {}
    for name, m in per_sequence:
        members.setdefault(group_of(name, key, seen), []).append(m)
    return {g: metrics.average_metrics(members[g]) for g in sorted(members)}


def format_groups(groups: Mapping[str, Mapping[str, float]], key: str, method: str = "") -> str:
    """One line per group: MPJPE, MPJRE, jitter and the number of takes, worst MPJPE first."""
    def worst_first(g: str) -> tuple[bool, float]:
        v = float(groups[g].get("mpjpe", float("nan")))
        return (True, 0.0) if math.isnan(v) else (False, -v)

    order = sorted(groups, key=worst_first)
    width = max([len(key)] + [len(g) for g in order])
    head = f"{method}  " if method else ""
    lines = [f"{head}{key.ljust(width)}  MPJPE cm  MPJRE deg  jitter  takes"]
    for g in order:
        m = groups[g]
        lines.append(f"{head}{g.ljust(width)}  {m['mpjpe']:8.2f}  {m['mpjre']:9.2f}  {m['jitter']:6.2f}  "
                     f"{int(m['n_sequences']):5d}")
    return "\n".join(lines)
