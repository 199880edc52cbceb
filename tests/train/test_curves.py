"""model.train.curves: time-to-accuracy from training logs."""
import json

import pytest

from model.train import curves


def test_minutes_to_each_threshold_from_a_log(tmp_path):
    log = tmp_path / "run.log"
    log.write_text("train: 1%\rstep 100 (4.0 min): val MPJPE 7.10 cm, MPJRE 5.00 deg, jitter 9.1\n"
                   "noise\nstep 200 (8.5 min): val MPJPE 5.60 cm, MPJRE 4.00 deg, jitter 6.0; bandai2 5.1 cm\n"
                   "step 300 (12.0 min): val MPJPE 4.90 cm, MPJRE 3.50 deg, jitter 5.0\n")
    c = curves.read_curve(log)
    assert [x["step"] for x in c] == [100, 200, 300] and c[1]["minutes"] == 8.5
    assert {x["temperature"] for x in c} == {1.0}
    cold = tmp_path / "cold.log"  # a --val-temperature 0 run's line says so
    cold.write_text("step 400 (16.0 min): val MPJPE 3.90 cm, MPJRE 3.00 deg, jitter 5.0 (temperature 0); bandai2 3 cm\n")
    assert curves.read_curve(cold)[0]["temperature"] == 0.0 and curves.read_curve(cold)[0]["mpjpe"] == 3.9
    assert (curves.minutes_to(c, 6.0), curves.minutes_to(c, 5.0), curves.minutes_to(c, 4.0)) == (8.5, 12.0, None)
    out = tmp_path / "tta.png"
    assert curves.main([f"A run={log}", "-o", str(out), "--json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())["A run"]
    assert s["source"] == "run.log" and s["minutes_to_5cm"] == 12.0 and s["best_mpjpe"] == 4.9
    assert out.read_bytes()[:4] == b"\x89PNG"
    # the summary keeps the points: the figure can be redrawn from it alone, the source still named
    again = tmp_path / "again.json"
    assert curves.main([f"A run={tmp_path / 's.json'}", "-o", str(tmp_path / "b.png"), "--json", str(again)]) == 0
    a = json.loads(again.read_text())["A run"]
    assert a["points"] == c and a["source"] == "run.log" and a["minutes_to_6cm"] == 8.5
    with pytest.raises(SystemExit):  # a label the summary does not have: one usage error
        curves.main([f"Other={tmp_path / 's.json'}", "-o", str(tmp_path / "c.png")])
