"""The compact take file round-trips the cache: pack -> unpack gives the same training arrays."""
import json

import numpy as np
import pytest
import torch

from model.corpus import compact
from model.corpus import dataset as D
from model.errors import InputError

TAKES = ("dataset-2_walk_normal_001", "dataset-2_run_active_001")


@pytest.fixture(scope="module")
def cache(samples_dir, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("cache")
    D.build_cache([samples_dir / f"{t}.bvh" for t in TAKES], out, progress=False)
    return out


@pytest.mark.parametrize("step, workers", [(2, 1), (1, 2)])
def test_pack_unpack_gives_back_the_cache(cache, tmp_path, step, workers):
    f = tmp_path / "kit.npz"
    res = compact.pack(cache, list(TAKES), f, step=step)
    cached = sum((cache / "takes" / f"{t}.npz").stat().st_size for t in TAKES)
    assert res["takes"] == 2 and res["bytes"] < cached / 8  # measured ~15x (step 2) on these takes
    index = compact.unpack(f, tmp_path / "again", workers=workers, progress=False)
    assert json.loads((tmp_path / "again" / "index.json").read_text())["frames"] == index["frames"]
    for t in TAKES:
        a, b = D.load_take(cache, t), D.load_take(tmp_path / "again", t)
        assert str(b["content"]) == str(a["content"]) and float(b["fps"]) == float(a["fps"])
        n = a["pose6d"].shape[0]
        # the BVH files are 30 fps: the cache's odd frames are interpolated, so step 2 keeps all there is
        # (the last cache frame of an even count is not a source frame: one frame shorter)
        assert n - (step - 1) <= b["pose6d"].shape[0] <= n
        m = b["pose6d"].shape[0]
        assert np.abs(b["pose6d"] - a["pose6d"][:m]).max() < 2e-3
        assert np.abs(b["sparse"] - a["sparse"][:m]).max() < 2e-3
        assert np.abs(b["trans"] - a["trans"][:m]).max() <= 1e-4
    # what the trainer reads: the sampler sees the same takes
    s = D.WindowSampler(tmp_path / "again", list(TAKES), window=16, batch=2, augment=False)
    assert s.stems == list(TAKES)


def test_round_trip_error_is_tiny_on_real_takes(cache, tmp_path):
    f = tmp_path / "kit.npz"
    compact.pack(cache, list(TAKES), f)
    header, motions = compact.read(f)
    assert header["fps"] == 30.0 and set(motions) == set(TAKES)
    from model.body import features
    from model.body.motion import Motion
    from model.mocap.resample import resample_motion
    for t in TAKES:
        a = D.load_take(cache, t)
        orig = Motion(features.pose_from_6d(torch.from_numpy(a["pose6d"])), torch.from_numpy(a["trans"]), 60.0)
        err = compact.round_trip_error(orig, resample_motion(motions[t], 60.0))
        assert err["mpjpe_cm"] < 0.05 and err["mpjre_deg"] < 0.05


def test_bad_files_get_one_clear_error(tmp_path, cache):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(InputError, match="not a compact take file"):
        compact.read(tmp_path / "other.npz")
    np.savez(tmp_path / "future.npz", header=np.array(json.dumps({"format": "mmd-compact/9", "takes": {}})))
    with pytest.raises(InputError, match="format"):
        compact.unpack(tmp_path / "future.npz", tmp_path / "c", progress=False)
    assert compact.main(["unpack", str(tmp_path / "other.npz"), "--cache", str(tmp_path / "c")]) == 2
    with pytest.raises(InputError, match="no take"):
        compact.pack(cache, [], tmp_path / "empty.npz")


def test_cli_packs_the_named_splits_that_are_in_the_cache(cache, tmp_path, capsys):
    out = tmp_path / "kit.npz"
    assert compact.main(["pack", "--cache", str(cache), "--out", str(out), "--splits", "train,val,test"]) == 0
    assert "packed 2 takes" in capsys.readouterr().out
    assert compact.main(["unpack", str(out), "--cache", str(tmp_path / "c"), "--no-progress"]) == 0
    assert sorted(p.stem for p in (tmp_path / "c" / "takes").glob("*.npz")) == sorted(TAKES)
