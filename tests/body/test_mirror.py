"""body.mirror: the mirrored tracking is the tracking of the mirrored motion."""
from __future__ import annotations

import torch

from model.body import features, mirror, skeleton
from model.body.canonical import head_heading, to_canonical

from helpers import random_rot


def _motion(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    local = random_rot(n * 22, seed).reshape(n, 22, 3, 3) @ torch.eye(3, dtype=torch.float64)
    local = torch.eye(3, dtype=torch.float64) + 0.3 * (local - torch.eye(3, dtype=torch.float64))
    local = features.pose_from_6d(features.pose_to_6d(local))  # orthonormal again
    trans = torch.cumsum(torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.01, 0)
    return local, trans


def test_joint_swap_pairs_left_and_right():
    names = skeleton.JOINT_NAMES
    for j, k in enumerate(mirror.JOINT_SWAP):
        assert names[k] == names[j].replace("left_", "#").replace("right_", "left_").replace("#", "right_")
    assert mirror.JOINT_SWAP[mirror.JOINT_SWAP[5]] == 5


def test_mirrored_tracking_is_the_tracking_of_the_mirrored_motion():
    local, trans = _motion()
    rest = skeleton.rest_joints("male", torch.float64)
    sym = 0.5 * (rest + rest[list(mirror.JOINT_SWAP)] * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    pose = features.pose_to_6d(local).reshape(len(local), -1)
    local_m = features.pose_from_6d(mirror.mirror_pose(pose))
    trans_m = torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64) * (sym[0] + trans) - sym[0]
    want = features.sparse_from_motion(local_m, trans_m, sym)  # on a symmetric skeleton: exact
    got = mirror.mirror_sparse(features.sparse_from_motion(local, trans, sym))
    torch.testing.assert_close(got, want, atol=1e-9, rtol=0)
    assert torch.equal(mirror.mirror_pose(mirror.mirror_pose(pose)), pose)
    assert torch.equal(mirror.mirror_sparse(mirror.mirror_sparse(got)), got)


def test_mirror_keeps_the_window_frame():
    local, trans = _motion(96, seed=3)
    sp = features.sparse_from_motion(local, trans).float()[None]
    canon, _, _ = to_canonical(sp)
    m = mirror.mirror_sparse(canon)
    mid = m[0, 48]
    assert abs(float(head_heading(mid))) < 1e-5 and mid[36:38].abs().max() < 1e-5  # still faces +X over the origin
    # the canonical velocity channels (6D - identity) * fps map the same way as plain 6D
    again, _, _ = to_canonical(mirror.mirror_sparse(sp))
    torch.testing.assert_close(again, m, atol=1e-4, rtol=0)


def _take_and_its_mirror(n, seed):
    """A random take on the male rest joints: (rest, pose (n, 132), sparse, the mirrored performer's sparse)."""
    local, trans = _motion(n, seed)
    rest = skeleton.rest_joints("male", torch.float64)
    pose = features.pose_to_6d(local).reshape(len(local), -1)
    local_m = features.pose_from_6d(mirror.mirror_pose(pose))
    trans_m = torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64) * (rest[0] + trans) - rest[0]  # the pelvis's path
    return rest, pose, features.sparse_from_motion(local, trans, rest), features.sparse_from_motion(local_m, trans_m, rest)


def test_mirror_window_is_exact_on_the_asymmetric_skeleton():
    rest, pose, sparse, want = _take_and_its_mirror(50, seed=5)
    got_sparse, got_pose = mirror.mirror_window(sparse[None], pose[None], rest)
    torch.testing.assert_close(got_sparse[0], want, atol=1e-9, rtol=0)  # a whole take: frame 0 included
    torch.testing.assert_close(got_pose[0], mirror.mirror_pose(pose), atol=0, rtol=0)
    # what it corrects: mirror_sparse alone misplaces the head and wrists by the skeleton's asymmetry (cm)
    naive = mirror.mirror_sparse(sparse)
    miss = (naive[:, 36:45] - want[:, 36:45]).reshape(-1, 3, 3).norm(dim=-1)
    assert 0.003 < float(miss.mean()) < 0.03


def test_mirror_window_inside_a_take_and_in_float32():
    _, pose, sparse, want = _take_and_its_mirror(60, seed=6)
    windows = torch.stack([sparse[10:42], sparse[20:52]]).float(), torch.stack([pose[10:42], pose[20:52]]).float()
    got, _ = mirror.mirror_window(*windows)  # default rest: male, float32
    for w, start in enumerate((10, 20)):
        ref = want[start:start + 32].float()
        torch.testing.assert_close(got[w, 1:], ref[1:], atol=2e-5, rtol=0)  # frame 0's velocity is frame 1's
        torch.testing.assert_close(got[w, 0, :45], ref[0, :45], atol=2e-5, rtol=0)
