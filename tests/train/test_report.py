"""model.train.report: a selected candidate scored on the test splits, and the bundled table rows rewritten."""
import json

import pytest
import torch

from model.nn.network import build_denoiser, named_config
from model.nn.weights import save_weights
from model.train import report

NOTE = {"name": "w1", "prefix": "final_s9", "test_desc": "MMD, new recipe", "clean_desc": "session-9 weights",
        "tta_desc": "MMD continued", "steps": "1,234", "minutes": "99", "best": "1.50", "jitter": "5.0",
        "prev": 8, "session": 9}

TABLES = """# Results
| method | MPJRE | MPJPE |
|---|---|---|
| AGRoL-style peer | 1.00 | 2.00 |
| MMD, old recipe (**bundled**) | 9.00 | 9.00 |

| Bandai-1 method | MPJRE | MPJPE |
|---|---|---|
| MMD, old recipe (**bundled**) | 8.00 | 8.00 |

| cleanup | MPJRE | MPJPE |
|---|---|---|
| Bandai-2, MMD, session-8 weights (**bundled**) | 7.00 | **7.00** |
| Bandai-1, MMD, session-8 weights (**bundled**) | 6.00 | **6.00** |

| run | steps |
|---|---|
| MMD old — **shipped** (session 8, its end) | 1,000 in 90 min |
"""


def _result(base):
    keys = set(report.RAW_KEYS) | set(report.CLEAN_KEYS)
    return {k: base + i / 100 for i, k in enumerate(sorted(keys))}


def _results():
    return {("bandai", False): _result(1.0), ("bandai1", False): _result(5.0),
            ("bandai", True): _result(0.5), ("bandai1", True): _result(4.0)}


def _write_results(folder, results):
    for (ds, cleanup), res in results.items():
        path = folder / report.result_file("final_s9", "w1", f"{ds}:test", cleanup)
        path.write_text(json.dumps(res))


def test_result_files_are_named_as_the_committed_ones():
    assert report.result_file("final_s44", "i06", "bandai1:test", True) == "final_s44_i06_bandai1_test_cleanup.json"
    assert report.result_file("final_s44", "i06", "bandai:test", False) == "final_s44_i06_bandai_test.json"


def test_rewrite_replaces_each_bundled_row_with_its_own_split_and_marks_the_shipped_run():
    note, res = report.ShipNote(**NOTE), _results()
    text = report.rewrite(TABLES, note, res, keep_old=False)
    lines = text.split("\n")
    bundled = [ln for ln in lines if "(**bundled**)" in ln]
    assert len(bundled) == 4 and not any("old recipe" in ln or "session-8" in ln for ln in lines)
    raw2, raw1, clean2, clean1 = bundled
    assert raw2.startswith("| MMD, new recipe (**bundled**) | ") and raw1.startswith("| MMD, new recipe")
    assert raw2.split(" | ")[2] == f"{res[('bandai', False)]['mpjpe']:.2f}"  # Bandai-2's table gets Bandai-2
    assert raw1.split(" | ")[2] == f"{res[('bandai1', False)]['mpjpe']:.2f}"
    assert len(raw2.split(" | ")) == len(report.RAW_KEYS) + 1
    assert clean2.startswith("| Bandai-2, MMD, session-9 weights (**bundled**)")
    assert f"**{res[('bandai', True)]['mpjpe']:.2f}**" in clean2 and f"**{res[('bandai1', True)]['mpjpe']:.2f}**" in clean1
    assert "| MMD continued — **shipped** (session 9, its end) | 1,234 in 99 min |" in text
    assert "| AGRoL-style peer | 1.00 | 2.00 |" in text and text.endswith("\n")


def test_the_log_keeps_each_old_row_below_its_successor_unmarked():
    text = report.rewrite(TABLES, report.ShipNote(**NOTE), _results(), keep_old=True)
    lines = text.split("\n")
    i = next(k for k, ln in enumerate(lines) if "(session 9, its end)" in ln)
    assert lines[i + 1] == "| MMD old — shipped at the end of session 8 | 1,000 in 90 min |"
    j = next(k for k, ln in enumerate(lines) if ln.startswith("| Bandai-1, MMD, session-9"))
    assert lines[j + 1] == "| Bandai-1, MMD, session-8 weights | 6.00 | **6.00** |"
    assert sum("(**bundled**)" in ln for ln in lines) == 4 and len(lines) == len(TABLES.split("\n")) + 5


@pytest.mark.parametrize("broken, why", [
    (TABLES.replace("(session 8, its end)", "(session 7, its end)"), "0 row\\(s\\) marked"),
    (TABLES.replace("| Bandai-1, MMD, session-8 weights (**bundled**)", "| Bandai-1, MMD, session-8 weights"),
     "cleanup rows for \\['bandai'\\]"),
    (TABLES + "| MMD, a third (**bundled**) | 1 | 1 |\n", "more than 2 raw bundled rows"),
])
def test_a_table_laid_out_otherwise_is_refused_naming_the_file(broken, why):
    with pytest.raises(ValueError, match=f"README.md: .*{why}"):
        report.rewrite(broken, report.ShipNote(**NOTE), _results(), keep_old=False, where="README.md")


def test_rows_cli_checks_every_file_before_writing_any(tmp_path, capsys):
    results = tmp_path / "results"
    results.mkdir()
    _write_results(results, _results())
    note = tmp_path / "ship.json"
    note.write_text(json.dumps(NOTE))
    good, bad = tmp_path / "README.md", tmp_path / "training_log.md"
    good.write_text(TABLES)
    bad.write_text(TABLES.replace("(**bundled**)", ""))
    assert report.main(["rows", str(note), str(good), str(bad), "--results", str(results)]) == 1
    assert "training_log.md: found 0 raw bundled rows" in capsys.readouterr().err
    assert good.read_text() == TABLES  # untouched: the other file was bad
    bad.write_text(TABLES)
    assert report.main(["rows", str(note), str(good), str(bad), "--results", str(results)]) == 0
    assert "session-9 weights (**bundled**)" in good.read_text()
    assert "| Bandai-1, MMD, session-8 weights | 6.00" in bad.read_text()  # the log keeps history
    assert "| Bandai-1, MMD, session-8 weights | 6.00" not in good.read_text()


def test_a_note_with_missing_or_unknown_fields_and_missing_results_are_named(tmp_path, capsys):
    note = tmp_path / "ship.json"
    note.write_text(json.dumps({**{k: v for k, v in NOTE.items() if k != "jitter"}, "colour": "red"}))
    with pytest.raises(ValueError, match="ship.json: missing jitter; unknown colour"):
        report.ShipNote.from_json(note)
    note.write_text(json.dumps(NOTE))
    md = tmp_path / "README.md"
    md.write_text(TABLES)
    assert report.main(["rows", str(note), str(md), "--results", str(tmp_path)]) == 1
    assert "final_s9_w1_bandai_test.json: no test result" in capsys.readouterr().err


@pytest.mark.slow
def test_test_scores_each_split_raw_and_cleaned(tmp_path, samples_dir):
    torch.manual_seed(0)
    cfg = named_config("mmd_tiny")
    weights = save_weights(tmp_path / "w.safetensors", build_denoiser(cfg), cfg, torch.zeros(132), torch.ones(132),
                           {"steps": 0})
    takes = sorted(samples_dir.glob("*.bvh"), key=lambda p: p.stat().st_size)[:2]
    written = report.test_candidate(weights, prefix="final_sX", name="w", out=tmp_path / "out",
                                    data=(str(takes[0]), str(takes[1])), steps=2, progress=False)
    assert len(written) == 4 and all(p.is_file() for p in written)
    raw, clean = json.loads(written[0].read_text()), json.loads(written[1].read_text())
    assert written[1].name == report.result_file("final_sX", "w", str(takes[0]), True)
    assert raw["n_sequences"] == clean["n_sequences"] == 1 and raw["mpjpe"] > 0 and clean["mpjpe"] > 0
    assert clean["mpjpe"] != raw["mpjpe"]  # the cleanup pins head and hands to the tracking
