"""model.train.select: an A/B's arms exported and scored on whole splits, the winner by the mean rule."""
import json
import shutil

import pytest

from model.corpus import dataset
from model.nn.inference import Reconstructor
from model.nn.weights import read_info
from model.train import loop as train
from model.train import select


def test_winner_is_the_lowest_mean_and_the_first_on_a_tie():
    table = {"a": {"mean_mpjpe": 4.82}, "b": {"mean_mpjpe": 4.80}, "c": {"mean_mpjpe": 4.80}}
    assert select.winner(table) == "b"


def test_candidates_are_named_by_folder_or_stem_and_bad_paths_are_named(tmp_path):
    run = tmp_path / "control"
    run.mkdir()
    with pytest.raises(ValueError, match="control: a run folder without checkpoint"):
        select.candidates([str(run)])
    (run / "checkpoint.safetensors").write_bytes(b"x")
    w = tmp_path / "other" / "control.safetensors"
    w.parent.mkdir()
    w.write_bytes(b"x")
    assert [c.name for c in select.candidates([str(run), str(w)])] == ["control", "control_2"]
    with pytest.raises(ValueError, match="notes.txt: neither a run folder nor"):
        select.candidates([str(tmp_path / "notes.txt")])
    assert select.split_label("bandai1:val") == "bandai1_val" and select.split_label("bandai:val") == "bandai_val"


@pytest.mark.slow
def test_select_exports_each_run_scores_every_split_and_names_the_winner(tmp_path, samples_dir, capsys):
    cache = tmp_path / "cache"
    dataset.build_cache(sorted(samples_dir.glob("*.bvh")), cache, progress=False)
    runs = [tmp_path / "low", tmp_path / "high"]
    assert train.main(["--config", "mmd_tiny", "--data", str(cache), "--out", str(runs[0]), "--batch", "4",
                       "--steps", "2", "--val-every", "2", "--val-windows", "4", "--threads", "1"]) == 0
    shutil.copytree(runs[0], runs[1])  # a second arm (training another costs ~10 s more)
    takes = sorted(samples_dir.glob("*.bvh"), key=lambda p: p.stat().st_size)[:2]  # the two shortest
    out = tmp_path / "select"
    data = [str(takes[0]), str(takes[1])]
    bundle = runs[0] / "final.safetensors"  # a weights file is scored as it is, beside the exports
    capsys.readouterr()
    assert select.main([str(runs[0]), str(runs[1]), str(bundle), "--out", str(out), "--data", *data,
                        "--set", "temperature=0.0", "overlap=5", "--steps", "2", "--no-progress", "--jobs", "2"]) == 0
    report = json.loads((out / "select.json").read_text())
    table = report["candidates"]
    assert list(table) == ["low", "high", "final"]
    for name, row in table.items():
        assert set(row["mpjpe"]) == set(data)
        assert row["mean_mpjpe"] == pytest.approx(sum(row["mpjpe"].values()) / 2)
        for spec in data:  # each split's own file, with the groups a shipped eval JSON has
            res = json.loads((out / f"{name}_{select.split_label(spec)}.json").read_text())
            assert res["mpjpe"] == pytest.approx(row["mpjpe"][spec]) and set(res["groups"]) == {"seen", "style"}
    assert report["winner"] == min(table, key=lambda n: table[n]["mean_mpjpe"])
    # the exports carry the sampling settings and the run's provenance; the weights file was not re-exported
    cfg = Reconstructor(out / "low.safetensors", device="cpu").cfg
    assert (cfg.temperature, cfg.default_overlap()) == (0.0, 5)
    assert read_info(out / "low.safetensors")["meta"]["steps"] == 2 and (out / "low.json").is_file()
    assert table["final"]["weights"] == str(bundle) and not (out / "final.safetensors").exists()
    printed = capsys.readouterr().out
    assert f"{report['winner']} *" in printed and "the rule: lowest mean MPJPE" in printed
    with pytest.raises(SystemExit):  # only sampling settings may be stored in an export
        select.main([str(runs[0]), "--out", str(out), "--data", *data, "--set", "latent=32"])
