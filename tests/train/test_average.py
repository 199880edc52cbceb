"""model.train.average: the mean of continued arms' weights, with the training behind it counted once."""
import json

import pytest
import torch

from model.errors import WeightsError
from model.nn.network import build_denoiser, named_config
from model.nn.weights import load_weights, read_info, save_weights
from model.train import average, loop

PARENT_SEGMENTS = [{"from_step": 0, "to_step": 100, "recipe": {"lr": 1e-4}}]
DATA = "Bandai Namco Research Motion Dataset 2 (splits/bandai_train.txt)"


def _weights(path, seed, meta, cfg=None, mean=None):
    torch.manual_seed(seed)
    cfg = cfg or named_config("mmd_tiny")
    model = build_denoiser(cfg)
    mean = torch.zeros(132) if mean is None else mean
    return save_weights(path, model, cfg, mean, torch.ones(132), meta)


def _arm(steps, minutes, lr):
    segs = PARENT_SEGMENTS + [{"from_step": 100, "to_step": steps, "recipe": {"lr": lr}}]
    return {"data": DATA, "licence": "CC BY-NC 4.0", "threads": 1, "steps": steps, "train_minutes": minutes,
            "cpu_hours": round(minutes / 60, 2), "lr": lr, "batch": 32, "weights": "raw", "segments": segs}


@pytest.fixture
def arms(tmp_path):
    parent = _weights(tmp_path / "parent.safetensors", 0, {"data": DATA, "steps": 100, "train_minutes": 60.0,
                                                            "cpu_hours": 1.0, "segments": PARENT_SEGMENTS})
    a = _weights(tmp_path / "a.safetensors", 1, _arm(160, 90.0, 1e-4))
    b = _weights(tmp_path / "b.safetensors", 2, {**_arm(150, 84.0, 2e-4), "batch": 64})
    return parent, a, b


def test_the_average_is_the_mean_of_the_weights_and_counts_the_parent_once(arms, tmp_path):
    parent, a, b = arms
    out = tmp_path / "soup.safetensors"
    assert average.main([str(a), str(b), "--parent", str(parent), "--out", str(out), "--dtype", "float32"]) == 0
    soup, wa, wb = load_weights(out), load_weights(a), load_weights(b)
    for k, v in soup.model.state_dict().items():
        want = (wa.model.state_dict()[k] + wb.model.state_dict()[k]) / 2
        assert torch.allclose(v, want, atol=1e-6), k
    meta = read_info(out)["meta"]
    # the parent's 100 steps / 60 min once, the arms' own 60 + 50 steps and 30 + 24 min on top
    assert (meta["steps"], meta["train_minutes"], meta["cpu_hours"]) == (210, 114.0, 1.9)
    # shared recipe keys kept once, the differing ones (the A/B's levers) only per ingredient
    assert meta["threads"] == 1 and meta["licence"] == "CC BY-NC 4.0" and "lr" not in meta and "batch" not in meta
    assert [(i["lr"], i["batch"]) for i in meta["ingredients"]] == [(1e-4, 32), (2e-4, 64)]
    assert meta["parent"]["steps"] == 100
    assert meta["data"] == DATA and meta["weights"] == "uniform average of 2"
    assert json.loads((tmp_path / "soup.json").read_text())["meta"] == meta


def test_the_average_carries_the_parents_segments_so_it_can_be_a_parent_in_turn(arms, tmp_path):
    parent, a, b = arms
    soup = tmp_path / "soup.safetensors"
    assert average.main([str(a), str(b), "--parent", str(parent), "--out", str(soup)]) == 0
    meta = read_info(soup)["meta"]
    assert meta["segments"][:-1] == PARENT_SEGMENTS
    last = meta["segments"][-1]
    assert (last["from_step"], last["to_step"]) == (100, 210)
    assert [(i["file"], i["batch"]) for i in last["recipe"]["average"]] == [("a.safetensors", 32), ("b.safetensors", 64)]
    assert "lr" not in last["recipe"] and "batch" not in last["recipe"]  # the arms differ in both
    # next session's arms start from the soup (model.train --init): their exports' segments start with its own
    children = []
    for i, lr in enumerate((1e-4, 3e-4)):
        history = [*loop.inherited_marks(meta), {"segment": {"lr": lr}, "step": 210}]
        child = {**_arm(260 + i, 30.0, lr), "segments": loop.segments(history, 260 + i)}
        children.append(_weights(tmp_path / f"child{i}.safetensors", 5 + i, child))
    out = tmp_path / "soup2.safetensors"
    assert average.main([*map(str, children), "--parent", str(soup), "--out", str(out)]) == 0
    assert read_info(out)["meta"]["segments"][:-1] == meta["segments"]
    # without --parent the shared part is the ingredients' common prefix
    _, meta3 = average.average([a, b])
    assert meta3["segments"][:-1] == PARENT_SEGMENTS


def test_an_ingredient_that_is_an_average_keeps_its_own_provenance(arms, tmp_path):
    parent, a, b = arms
    soup = tmp_path / "soup.safetensors"
    assert average.main([str(a), str(b), "--parent", str(parent), "--out", str(soup)]) == 0
    # two averages of the same arms, averaged without --parent: the result claims no parent of its own,
    # each ingredient carries the average it is (its ingredients, its parent)
    twin = tmp_path / "twin.safetensors"
    assert average.main([str(a), str(b), "--parent", str(parent), "--out", str(twin)]) == 0
    _, meta = average.average([soup, twin])
    assert "parent" not in meta
    assert [i["file"] for i in meta["ingredients"]] == ["soup.safetensors", "twin.safetensors"]
    for ing in meta["ingredients"]:
        assert [x["file"] for x in ing["ingredients"]] == ["a.safetensors", "b.safetensors"]
        assert ing["parent"]["steps"] == 100
    # an average beside a plain arm, both continuing the parent: the arm has no nested provenance
    _, meta = average.average([soup, a], parent)
    assert meta["parent"]["steps"] == 100
    assert meta["ingredients"][0]["parent"]["steps"] == 100 and meta["ingredients"][1]["parent"] is None


def test_files_that_cannot_be_averaged_are_named(arms, tmp_path, capsys):
    parent, a, b = arms
    other_cfg = _weights(tmp_path / "wide.safetensors", 3, _arm(150, 84.0, 2e-4),
                         cfg=named_config("mmd_tiny", latent=32))
    with pytest.raises(WeightsError, match=r"wide.safetensors: config: a different config .*latent"):
        average.average([a, other_cfg])
    other_norm = _weights(tmp_path / "norm.safetensors", 3, _arm(150, 84.0, 2e-4), mean=torch.ones(132))
    with pytest.raises(WeightsError, match="norm.safetensors: a different pose normalisation"):
        average.average([a, other_norm])
    stranger = _weights(tmp_path / "stranger.safetensors", 4, {**_arm(150, 84.0, 2e-4), "segments": []})
    with pytest.raises(WeightsError, match="stranger.safetensors: meta.segments: not a continuation"):
        average.average([a, stranger], parent)
    with pytest.raises(ValueError, match="two weights files or more"):
        average.average([a])
    # the CLI: one error line, nothing written; an --out that is an input is refused
    out = tmp_path / "soup.safetensors"
    assert average.main([str(a), str(stranger), "--parent", str(parent), "--out", str(out)]) == 1
    assert "error: " in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit):
        average.main([str(a), str(b), "--out", str(a)])
    with pytest.raises(SystemExit):  # the same file by another spelling
        average.main([str(a), str(b), "--out", str(tmp_path / "x" / ".." / "b.safetensors")])
