"""Per-group means of an evaluation (model.eval.groups) and the CLI's --group."""
from __future__ import annotations

import json
import math

import pytest

from model.eval import evaluate, groups, metrics
from tests.eval.test_evaluate import make_motion


def m(mpjpe: float, jitter: float = 1.0) -> dict[str, float]:
    return {**{k: 0.0 for k in metrics.METRIC_KEYS}, "mpjpe": mpjpe, "jitter": jitter, "n_sequences": 1,
            "n_frames": 10}


PER_SEQ = [("bandai1:dataset-1_bow_tired_001", m(9.0)), ("bandai1:dataset-1_bow_angry_001", m(3.0)),
           ("bandai1:dataset-1_dash_tired_002", m(6.0)), ("bandai:dataset-2_walk_normal_003", m(2.0)),
           ("recording.bvh", m(4.0))]
SEEN = {"bandai1": {("bow", "angry")}, "bandai2": {("walk", "normal")}}


def test_groups_by_content_style_and_pair_are_equal_weight_means_over_takes():
    by_content = groups.group_metrics(PER_SEQ, "content")
    assert list(by_content) == sorted(by_content)
    assert by_content["bow"]["mpjpe"] == 6.0 and by_content["bow"]["n_sequences"] == 2
    assert by_content["dash"]["mpjpe"] == 6.0 and by_content[groups.UNGROUPED]["mpjpe"] == 4.0
    by_style = groups.group_metrics(PER_SEQ, "style")
    assert by_style["tired"]["mpjpe"] == 7.5 and by_style["tired"]["n_sequences"] == 2
    assert groups.group_metrics(PER_SEQ, "pair")["bow / tired"]["mpjpe"] == 9.0
    # every take counts once in each grouping, as in the whole result
    assert sum(g["n_sequences"] for g in by_style.values()) == len(PER_SEQ)


def test_seen_groups_use_each_datasets_own_training_pairs():
    seen = groups.group_metrics(PER_SEQ, "seen", SEEN)
    assert seen["pair seen in training"]["mpjpe"] == 2.5       # the angry bow and Bandai-2's normal walk
    assert seen["pair unseen in training"]["mpjpe"] == 7.5
    # a Bandai-2 take is not "seen" through a Bandai-1 training pair
    assert groups.group_of("bandai:dataset-2_bow_angry_001", "seen", SEEN) == "pair unseen in training"
    with pytest.raises(ValueError, match="training pairs"):
        groups.group_of("bandai1:dataset-1_bow_angry_001", "seen")
    with pytest.raises(ValueError, match="expected one of"):
        groups.group_of("x", "gender")


def test_training_pairs_reads_the_train_split_of_each_dataset():
    splits = {("train", "bandai1"): ["dataset-1_bow_angry_001", "dataset-1_bow_angry_002", "not-a-take"],
              ("train", "bandai2"): ["dataset-2_walk_normal_001"]}
    pairs = groups.training_pairs(read=lambda split, d: splits[(split, d)])
    assert pairs == {"bandai2": {("walk", "normal")}, "bandai1": {("bow", "angry")}}
    # the shipped split files: every Bandai-2 test pair is in training, no Bandai-1 test pair is
    from model.corpus import dataset
    shipped = groups.training_pairs()
    b2 = [groups.group_of(s, "seen", shipped) for s in dataset.read_split("test", dataset="bandai2")]
    b1 = [groups.group_of(s, "seen", shipped) for s in dataset.read_split("test", dataset="bandai1")]
    assert set(b2) == {"pair seen in training"} and set(b1) == {"pair unseen in training"}


def test_format_groups_lists_the_worst_group_first_and_nan_last():
    g = groups.group_metrics(PER_SEQ, "content")
    g["empty"] = {**g["bow"], "mpjpe": math.nan}
    lines = groups.format_groups(g, "content", "mmd").splitlines()
    assert lines[0].startswith("mmd  content") and "takes" in lines[0]
    assert [ln.split()[1] for ln in lines[1:]] == ["bow", "dash", groups.UNGROUPED, "walk", "empty"]


def test_cli_group_prints_and_writes_the_groups(tmp_path, monkeypatch, capsys):
    takes = [make_motion(120, seed=s) for s in (1, 2, 3)]
    names = ["bandai1:dataset-1_bow_tired_001", "bandai1:dataset-1_bow_angry_001", "bandai1:dataset-1_dash_tired_001"]

    def fake_resolve(specs, *, split="test", joint_map=None, fps=60.0, cache=None):
        return [evaluate.TakeRef(n, (lambda t=t: t)) for n, t in zip(names, takes)]

    monkeypatch.setattr(evaluate, "resolve_data", fake_resolve)
    out = tmp_path / "r.json"
    assert evaluate.main(["--baseline", "mean_pose", "--data", "bandai1:test", "--group", "content",
                          "--group", "style", "--json", str(out), "--no-progress",
                          "--baseline-cache", str(tmp_path / "cache")]) == 0
    printed = capsys.readouterr().out
    assert "content" in printed and "tired" in printed
    res = json.loads(out.read_text())
    assert set(res["groups"]) == {"content", "style"}
    assert res["groups"]["content"]["bow"]["n_sequences"] == 2
    assert list(res["groups"]["style"]["tired"]) == list(metrics.RESULT_KEYS)
    whole = res["mpjpe"]
    parts = res["groups"]["content"]
    assert whole == pytest.approx((2 * parts["bow"]["mpjpe"] + parts["dash"]["mpjpe"]) / 3)
