import json
import math
import shutil

import numpy as np
import pytest
import torch

from model.corpus import dataset as D
from model.body.canonical import turn_windows
from model.geom.rotations import yaw_matrix
from model.body import features
from model.body import skeleton
from model.body.mirror import mirror_window
from model.mocap.io import load_motion

TAKES = ("dataset-2_walk_normal_001", "dataset-2_run_active_001")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small tensor ops on a busy 2-core machine are far faster single-threaded."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_parse_take_name():
    assert D.parse_take_name("dataset-2_walk-turn-left_normal_001") == ("walk-turn-left", "normal", 1)
    assert D.parse_take_name("dataset-2_raise-up-both-hands_elderly_120") == ("raise-up-both-hands", "elderly", 120)
    with pytest.raises(ValueError, match="take name"):
        D.parse_take_name("walk_001")


def test_make_splits_deterministic_stratified():
    contents = ["walk", "run", "wave-left-hand"]
    stems = [f"dataset-2_{c}_{s}_{i:03d}" for c in contents for s in ("normal", "active") for i in range(1, 1 + 17 + 4 * len(c))]
    a = D.make_splits(stems)
    assert a == D.make_splits(list(reversed(stems)))
    assert set(a["train"]) | set(a["val"]) | set(a["test"]) == set(stems)
    assert sum(len(v) for v in a.values()) == len(stems)
    for c in contents:
        n = sum(s.split("_")[1] == c for s in stems)
        for name, frac in zip(D.SPLIT_NAMES[1:], D.SPLIT_FRACTIONS[1:]):
            assert sum(s.split("_")[1] == c for s in a[name]) == round(n * frac)
    assert D.make_splits(stems, salt="other") != a


def test_committed_splits():
    splits = {k: D.read_split(k) for k in D.SPLIT_NAMES}
    assert [len(splits[k]) for k in D.SPLIT_NAMES] == [2320, 291, 291]
    assert not set(splits["train"]) & set(splits["val"]) and not set(splits["train"]) & set(splits["test"])
    assert not set(splits["val"]) & set(splits["test"])
    for k in ("val", "test"):
        assert len({D.parse_take_name(s)[0] for s in splits[k]}) == 10
    # the split only depends on the names
    assert D.make_splits(sum(splits.values(), [])) == splits


@pytest.fixture(scope="module")
def cache(samples_dir, tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    for t in TAKES:
        shutil.copy(samples_dir / f"{t}.bvh", src / f"{t}.bvh")
    (src / "sub").mkdir()
    (src / "sub" / "dataset-2_walk_broken_001.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    out = tmp_path_factory.mktemp("cache")
    index = D.build_cache(src, out, progress=False)
    return src, out, index


def test_build_cache(cache):
    src, out, index = cache
    assert sorted(index["takes"]) == sorted(TAKES)
    assert list(index["failed"]) == ["dataset-2_walk_broken_001"]
    assert "line" in index["failed"]["dataset-2_walk_broken_001"]
    assert json.loads((out / "index.json").read_text())["frames"] == index["frames"]
    t = D.load_take(out, TAKES[0])
    assert t["pose6d"].dtype == np.float32 and t["sparse"].dtype == np.float32
    assert t["pose6d"].shape == (2 * 273 - 1, 132) and t["sparse"].shape == (545, 54) and t["trans"].shape == (545, 3)
    assert float(t["fps"]) == 60.0 and str(t["content"]) == "walk" and str(t["style"]) == "normal"
    m = load_motion(src / f"{TAKES[0]}.bvh", fps=60.0)
    want = features.sparse_from_motion(m.local_rot.double(), m.trans.double(),
                                       skeleton.rest_joints("male", torch.float64))
    np.testing.assert_allclose(t["sparse"], want.numpy(), atol=2e-5)
    np.testing.assert_allclose(t["pose6d"], features.pose_to_6d(m.local_rot).numpy(), atol=1e-6)
    # a second run keeps the files
    again = D.build_cache(src, out, progress=False)
    assert again["takes"] == index["takes"]


def test_sampler_windows_and_determinism(cache):
    _, out, _ = cache
    s = D.WindowSampler(out, list(TAKES), window=96, batch=5, seed=3, augment=False)
    assert s.num_frames == 545 + 135 and len(s) == (545 - 95 + 135 - 95) // 5
    sp, po = s.sample()
    assert sp.shape == (5, 96, 54) and po.shape == (5, 96, 132) and sp.dtype == torch.float32
    starts = s.starts.tolist()
    for b in range(5):
        hits = [i for i in starts if torch.equal(s.sparse[i:i + 96], sp[b])]
        assert hits and torch.equal(s.pose6d[hits[0]:hits[0] + 96], po[b])
    s2 = D.WindowSampler(out, list(TAKES), window=96, batch=5, seed=3, augment=True)
    s3 = D.WindowSampler(out, list(TAKES), window=96, batch=5, seed=3, augment=True)
    for (a1, b1), (a2, b2) in zip(s2, s3):
        assert torch.equal(a1, a2) and torch.equal(b1, b2)
    assert sum(1 for _ in s2) == len(s2)
    short = D.WindowSampler(out, list(TAKES) + ["dataset-2_walk_missing_001"], window=200, batch=2)
    assert short.skipped_short == ["dataset-2_run_active_001"] and short.missing == ["dataset-2_walk_missing_001"]
    with pytest.raises(ValueError, match="no cached take"):
        D.WindowSampler(out, list(TAKES), window=10_000)


def test_augmentation_equals_features_of_the_turned_motion(cache):
    _, out, _ = cache
    t = D.load_take(out, TAKES[0])
    local = features.pose_from_6d(torch.from_numpy(t["pose6d"]).double())
    trans = torch.from_numpy(t["trans"]).double()
    rest = skeleton.rest_joints("male", torch.float64)
    yaw = yaw_matrix(torch.tensor([1.234], dtype=torch.float64))
    shift = torch.tensor([[0.4, -0.7, 0.0]], dtype=torch.float64)
    sp, po = turn_windows(torch.from_numpy(t["sparse"]).double()[None], torch.from_numpy(t["pose6d"]).double()[None],
                             yaw, shift)
    turned = local.clone()
    turned[:, 0] = yaw[0] @ local[:, 0]
    trans2 = (yaw[0] @ (rest[0] + trans).T).T + shift[0] - rest[0]
    want = features.sparse_from_motion(turned, trans2, rest)
    assert torch.allclose(sp[0], want, atol=1e-4)
    assert torch.allclose(po[0], features.pose_to_6d(turned), atol=1e-5)
    assert math.isclose(float(torch.det(yaw[0])), 1.0)


def test_mirror_augmentation_swaps_the_hands_of_the_chosen_windows(cache):
    _, out, _ = cache

    def hand_distances(x):  # head -> left and right wrist, per frame: blind to the yaw and shift augmentation
        pos = x[..., 36:45].reshape(*x.shape[:-1], 3, 3)
        return (pos[..., 1, :] - pos[..., 0, :]).norm(dim=-1), (pos[..., 2, :] - pos[..., 0, :]).norm(dim=-1)

    plain = D.WindowSampler(out, list(TAKES), window=96, batch=16, seed=3, augment=True)
    off = D.WindowSampler(out, list(TAKES), window=96, batch=16, seed=3, augment=True, mirror=0.0)
    assert all(torch.equal(a, b) for a, b in zip(plain.sample(), off.sample()))  # off draws nothing extra
    windows = torch.stack([plain.sparse[i:i + 96] for i in plain.starts.tolist()])
    poses = torch.stack([plain.pose6d[i:i + 96] for i in plain.starts.tolist()])
    left, right = hand_distances(windows)
    mirrored = hand_distances(mirror_window(windows, poses)[0])  # the mirrored body's left hand: the right one
    assert (mirrored[0] - right).abs().amax() < 0.05 and (mirrored[0] - right).abs().amax() > 1e-3
    for p, swapped in ((0.0, False), (1.0, True)):
        sp, _ = D.WindowSampler(out, list(TAKES), window=96, batch=16, seed=3, augment=True, mirror=p).sample()
        dl, dr = hand_distances(sp)
        for b in range(16):
            want_l, want_r = mirrored if swapped else (left, right)
            hit = ((want_l - dl[b]).abs().amax(1) < 1e-4) & ((want_r - dr[b]).abs().amax(1) < 1e-4)
            assert hit.any(), (p, b)
    with pytest.raises(ValueError, match="mirror"):
        D.WindowSampler(out, list(TAKES), window=96, mirror=1.5)


def test_speed_replays_windows_faster_inside_their_take(cache):
    _, out, _ = cache
    plain = D.WindowSampler(out, list(TAKES), window=96, batch=16, seed=3, augment=True)
    off = D.WindowSampler(out, list(TAKES), window=96, batch=16, seed=3, augment=True, speed=None)
    assert all(torch.equal(a, b) for a, b in zip(plain.sample(), off.sample()))  # off draws nothing extra
    # 3x over the 545-frame walk: a window spans 288 source frames, all whole (the centre of 96 frames re-timed
    # about it lands on one); the head height and its velocity are blind to the yaw and shift augmentation
    s = D.WindowSampler(out, [TAKES[0]], window=96, batch=16, seed=3, augment=True, speed=(3.0, 3.0), speed_p=1.0)
    z = s.sparse[:, 38]
    sp, po = s.sample()
    for b in range(16):
        hits = [a for a in range(0, 545 - 288) if torch.allclose(sp[b, :, 38], z[a + 3:a + 289:3], atol=1e-5)]
        assert len(hits) == 1, b
        a = hits[0]
        assert torch.allclose(sp[b, :, 47], z[a + 3:a + 289:3] - z[a:a + 286:3], atol=1e-5)  # velocity over 3 frames
        assert torch.allclose(po[b, :, 6:], s.pose6d[a + 3:a + 289:3, 6:], atol=1e-5)  # joints below the root: unturned
    half = D.WindowSampler(out, [TAKES[0]], window=96, batch=64, seed=3, augment=True, speed=(0.5, 2.0), speed_p=0.5)
    sp, _ = half.sample()
    assert torch.isfinite(sp).all() and sp.shape == (64, 96, 54)
    for bad in ((0.0, 1.0), (2.0, 1.0)):
        with pytest.raises(ValueError, match="speed"):
            D.WindowSampler(out, list(TAKES), window=96, speed=bad)


def test_dataset_shares_draw_that_fraction_of_the_windows(cache, tmp_path):
    _, out, _ = cache
    mixed = tmp_path / "cache"
    shutil.copytree(out, mixed)
    shutil.copy(mixed / "takes" / f"{TAKES[1]}.npz", mixed / "takes" / "dataset-1_run_active_001.npz")
    stems = [TAKES[0], "dataset-1_run_active_001"]  # 450 starts of Bandai-2, 40 of Bandai-1
    plain = D.WindowSampler(mixed, stems, window=96, batch=2000, seed=3, augment=False)
    assert plain.shares is None
    for shares, want in (({"bandai1": 0.75}, 0.75), ({"bandai1": 0.2, "bandai2": 0.8}, 0.2), (None, 40 / 490)):
        s = D.WindowSampler(mixed, stems, window=96, batch=2000, seed=3, augment=False, shares=shares)
        sp, po = s.sample()
        row = torch.cdist(sp[:, 0], s.sparse).argmin(1)  # the first frame of each window in the stacked takes
        assert torch.equal(s.sparse[row], sp[:, 0])
        assert row.max() <= 545 + 135 - 96 and not ((row > 545 - 96) & (row < 545)).any()  # whole windows only
        assert abs(float((row >= 545).double().mean()) - want) < 0.04, shares
    assert D.WindowSampler(mixed, stems, window=96, shares={"bandai1": 0.75}).shares == {"bandai1": 0.75, "bandai2": 0.25}
    for bad, msg in (({"bandai3": 0.5}, "bandai3"), ({"bandai1": 0.7, "bandai2": 0.6}, "at most 1"),
                     ({"bandai1": 1.0}, "nothing for bandai2"), ({"bandai1": 0.0}, "fractions")):
        with pytest.raises(ValueError, match=msg):
            D.WindowSampler(mixed, stems, window=96, shares=bad)


def test_take_balance_spreads_a_dataset_over_its_takes(cache, tmp_path):
    _, out, _ = cache
    mixed = tmp_path / "cache"
    shutil.copytree(out, mixed)
    with np.load(mixed / "takes" / f"{TAKES[1]}.npz", allow_pickle=False) as z:  # a copy told apart by its values
        arrays = {k: z[k] for k in z.files}
    arrays["sparse"] = arrays["sparse"] + 5.0
    np.savez(mixed / "takes" / "dataset-1_run_active_001.npz", **arrays)
    stems = [*TAKES, "dataset-1_run_active_001"]  # Bandai-2: 450 + 40 starts; Bandai-1: 40

    def take_fractions(s):
        sp, _ = s.sample()
        row = torch.cdist(sp[:, 0], s.sparse).argmin(1)
        assert torch.equal(s.sparse[row], sp[:, 0])
        assert row.max() <= 545 + 135 + 135 - 96 and not ((row > 545 - 96) & (row < 545)).any()  # whole windows
        return [float(m.double().mean()) for m in (row < 545, (row >= 545) & (row < 680), row >= 680)]

    plain = D.WindowSampler(mixed, stems, window=96, batch=3000, seed=3, augment=False)
    off = D.WindowSampler(mixed, stems, window=96, batch=3000, seed=3, augment=False, take_balance=0.0)
    assert all(torch.equal(a, b) for a, b in zip(plain.sample(), off.sample()))  # 0: today's stream
    for balance, shares, want in ((1.0, None, (0.5 * 490 / 530, 0.5 * 490 / 530, 40 / 530)),
                                  (1.0, {"bandai1": 0.4}, (0.3, 0.3, 0.4)),
                                  (0.5, {"bandai1": 0.4}, (0.6 * 450 ** 0.5 / (450 ** 0.5 + 40 ** 0.5),
                                                           0.6 * 40 ** 0.5 / (450 ** 0.5 + 40 ** 0.5), 0.4))):
        s = D.WindowSampler(mixed, stems, window=96, batch=3000, seed=3, augment=False, shares=shares,
                            take_balance=balance)
        got = take_fractions(s)
        assert all(abs(g - w) < 0.035 for g, w in zip(got, want)), (balance, shares, got, want)
    with pytest.raises(ValueError, match="take_balance"):
        D.WindowSampler(mixed, stems, window=96, take_balance=1.5)


def test_pad_short_holds_a_short_take_at_its_first_frame_as_inference_does(cache, tmp_path):
    _, out, _ = cache
    short = tmp_path / "cache"
    shutil.copytree(out, short)
    with np.load(short / "takes" / f"{TAKES[1]}.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays = {k: (v[:60] if k in ("sparse", "pose6d", "trans") else v) for k, v in arrays.items()}
    np.savez(short / "takes" / "dataset-2_run_short_001.npz", **arrays)
    stems = [TAKES[0], "dataset-2_run_short_001"]
    skip = D.WindowSampler(short, stems, window=96, batch=8, seed=3, augment=False)
    assert skip.skipped_short == ["dataset-2_run_short_001"] and skip.padded_short == []
    pad = D.WindowSampler(short, stems, window=96, batch=8, seed=3, augment=False, pad_short=True)
    assert pad.padded_short == ["dataset-2_run_short_001"] and pad.skipped_short == []
    assert pad.num_frames == skip.num_frames + 96 and int(pad.starts.numel()) == int(skip.starts.numel()) + 1
    tail_sparse, tail_pose = pad.sparse[-96:], pad.pose6d[-96:]  # the short take: 36 held frames, then its 60
    assert torch.equal(tail_sparse[36:], torch.from_numpy(arrays["sparse"]))
    assert torch.equal(tail_sparse[:36], tail_sparse[36:37].expand(36, -1))
    assert torch.equal(tail_pose[:36], tail_pose[36:37].expand(36, -1))


def test_load_split_motions(cache, tmp_path):
    _, out, _ = cache
    split = tmp_path / "mine.txt"
    split.write_text("\n".join(TAKES + ("dataset-2_walk_missing_001",)) + "\n")
    ms = D.load_split_motions(out, split)
    assert [m.source for m in ms] == list(TAKES)
    assert ms[0].fps == 60.0 and ms[0].meta["content"] == "walk" and ms[1].num_frames == 135
    t = D.load_take(out, TAKES[1])
    assert torch.allclose(features.pose_to_6d(ms[1].local_rot), torch.from_numpy(t["pose6d"]), atol=1e-5)


def test_bandai1_names_and_committed_split():
    assert D.parse_take_name("dataset-1_walk-back_not-confident_002") == ("walk-back", "not-confident", 2)
    assert D.dataset_of("dataset-1_bow_angry_001") == "bandai1" and D.dataset_of("dataset-2_run_active_001") == "bandai2"
    with pytest.raises(ValueError, match="take name"):
        D.dataset_of("dataset-3_walk_normal_001")
    splits = {k: D.read_split(k, dataset="bandai1") for k in D.SPLIT_NAMES}
    assert [len(splits[k]) for k in D.SPLIT_NAMES] == [122, 11, 11]
    assert all(D.dataset_of(s) == "bandai1" for v in splits.values() for s in v)
    assert not set(splits["train"]) & (set(splits["val"]) | set(splits["test"]))
    assert not set(splits["val"]) & set(splits["test"])
    # its own salt: the split depends only on the names, and Bandai-2's files are untouched
    assert D.make_splits(sum(splits.values(), []), salt=D.DATASETS["bandai1"][1]) == splits
    assert D.split_path("test", dataset="bandai1").name == "bandai1_test.txt"
    assert D.split_path("test").name == "bandai_test.txt"
    both = D.read_splits("test", ("bandai2", "bandai1"))
    assert both == D.read_split("test") + splits["test"]
    with pytest.raises(ValueError, match="unknown dataset"):
        D.read_splits("test", ("bandai3",))
