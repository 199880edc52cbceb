import json

import pytest
import torch

from model.body import skeleton

from helpers import SHARED, random_rot


@pytest.mark.parametrize("gender", skeleton.GENDERS)
def test_rest_pose_fk_matches_json(gender):
    data = json.loads((SHARED / "data" / "smpl_rest_joints.json").read_text())
    assert list(skeleton.JOINT_NAMES) == data["joint_names"]
    assert list(skeleton.PARENTS) == data["parents"]
    rest = skeleton.rest_joints(gender, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 22, 3, 3)
    pos, rot = skeleton.forward_kinematics(eye, torch.zeros(2, 3, dtype=torch.float64), rest)
    assert torch.allclose(pos[0], torch.tensor(data[gender]["joints"], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rot, eye)


def test_fk_root_rotation_and_inverse():
    rest = skeleton.rest_joints(dtype=torch.float64)
    local = random_rot(22 * 4, 6).reshape(4, 22, 3, 3)
    trans = torch.randn(4, 3, dtype=torch.float64)
    pos, glob = skeleton.forward_kinematics(local, trans, rest)
    assert torch.allclose(pos[:, 0], rest[0] + trans)
    # bone lengths are preserved
    for j in range(1, 22):
        p = skeleton.PARENTS[j]
        assert torch.allclose((pos[:, j] - pos[:, p]).norm(dim=-1), (rest[j] - rest[p]).norm().expand(4))
    assert torch.allclose(skeleton.global_to_local(glob), local, atol=1e-10)
