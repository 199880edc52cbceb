"""Speed of each style relative to its action (model.corpus.tempo_stats)."""
import numpy as np
import pytest

from model.corpus import tempo_stats


def test_wrist_speed_reads_both_wrists_position_velocities():
    sparse = np.zeros((10, 54), np.float32)
    sparse[:, 45:48] = 1.0              # the head's velocity is not the wrists'
    sparse[:, 48] = 0.01                # left wrist 1 cm a frame along x
    sparse[:, 51:54] = [0.0, 0.03, 0.04]  # right wrist 5 cm a frame
    assert tempo_stats.wrist_speed(sparse, fps=60.0) == pytest.approx((0.6 + 3.0) / 2)


def test_style_ratios_are_relative_to_each_takes_action():
    takes = [("dataset-1_bow_sad_001", 1.0), ("dataset-1_bow_angry_001", 3.0),
             ("dataset-1_walk_sad_001", 2.0), ("dataset-1_walk_angry_001", 2.0)]
    r = tempo_stats.style_ratios(takes)
    assert r["sad"] == pytest.approx([0.5, 1.0]) and r["angry"] == pytest.approx([1.5, 1.0])


def test_cli_says_when_the_cache_has_no_take(tmp_path, capsys):
    assert tempo_stats.main(["--cache", str(tmp_path)]) == 1
    assert "no cached take of bandai1" in capsys.readouterr().err
