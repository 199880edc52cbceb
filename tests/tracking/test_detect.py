"""Auto-detection of the coordinate convention and the device offsets (model/tracking/detect.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from model.body import skeleton
from model.geom.frames import Y_UP_TO_Z_UP
from model.tracking import detect
from model.tracking import recording as T
from helpers import DATA, ROOT

SAMPLE_TAKE = ROOT / "assets" / "sample_take.bvh"
SAMPLE_RECORDING = ROOT / "assets" / "sample_vr_recording.csv"


def fk_transforms(local_rot: torch.Tensor, trans: torch.Tensor) -> np.ndarray:
    """(N, 3, 4, 4) head / left wrist / right wrist world transforms by SMPL male FK."""
    pos, rot = skeleton.forward_kinematics(local_rot.double(), trans.double(),
                                           skeleton.rest_joints(dtype=torch.float64))
    idx = list(skeleton.SPARSE_JOINTS)
    m = np.tile(np.eye(4), (pos.shape[0], 3, 1, 1))
    m[:, :, :3, :3] = rot[:, idx].numpy()
    m[:, :, :3, 3] = pos[:, idx].numpy()
    return m


@pytest.fixture(scope="module")
def take_joints() -> np.ndarray:
    from model.tracking.synth import joint_transforms

    return joint_transforms(SAMPLE_TAKE)


def test_rest_constants_match_the_smpl_skeleton():
    rest = skeleton.rest_joints("male", dtype=torch.float64).numpy()
    assert np.allclose(detect.REST_SPARSE, rest[list(skeleton.SPARSE_JOINTS)], atol=1e-3)
    assert abs(detect.UPPER_ARM - np.linalg.norm(rest[18] - rest[16])) < 0.01
    assert abs(detect.FOREARM - np.linalg.norm(rest[20] - rest[18])) < 0.01


@pytest.mark.parametrize("conv", ["unity", "openxr", "blender"])
@pytest.mark.parametrize("preset", ["quest", "index", "none"])
def test_convention_and_offsets_detected_on_the_sample_take(tmp_path, take_joints, conv, preset):
    m = take_joints
    path = tmp_path / "rec.csv"
    T.write_device_recording(m[:, 0], m[:, 1], m[:, 2], path, "csv", convention=conv, rate_hz=72.0, offsets=preset,
                             metadata=False)
    tr = T.load_tracking(path, offsets="auto")
    assert tr.info["convention"] == conv, tr.info["convention_how"]
    assert tr.info["offsets"] == preset, tr.info["offsets_how"]
    assert 0.5 <= tr.info["offsets_confidence"] <= 1.0 and 0.5 <= tr.info["convention_confidence"] <= 1.0
    line = detect.detection_summary(tr.info, "rec.csv")
    assert line.startswith("rec.csv: convention " + conv) and f"offsets {preset}" in line


def test_bundled_sample_auto_is_unity_quest_and_equals_the_preset():
    auto = T.load_tracking(SAMPLE_RECORDING, offsets="auto")
    assert auto.info["convention"] == "unity" and auto.info["offsets"] == "quest"
    assert auto.info["convention_confidence"] >= 0.85  # the HMD turns in front of the neck
    assert not any("low confidence" in w for w in auto.warnings), auto.warnings
    quest = T.load_tracking(SAMPLE_RECORDING, offsets="quest", convention="unity")
    for d in ("head", "left", "right"):
        assert np.array_equal(auto.device(d), quest.device(d))
    # device poses back from the joints (what the add-on keeps for a later T-pose calibration)
    raw = T.remove_offsets(auto)
    none = T.load_tracking(SAMPLE_RECORDING, offsets="none", convention="unity")
    assert raw.info["offsets"] == "none"
    assert max(float(np.abs(raw.device(d) - none.device(d)).max()) for d in ("head", "left", "right")) < 2e-3


def test_header_and_device_names_win(tmp_path, take_joints):
    m = take_joints[:240]
    path = tmp_path / "meta.csv"
    T.write_device_recording(m[:, 0], m[:, 1], m[:, 2], path, "csv", convention="unity", offsets="index")
    tr = T.load_tracking(path, offsets="auto")
    assert tr.info["offsets"] == "index" and tr.info["offsets_how"] == "file header"
    assert not any("the file says" in w for w in tr.warnings)
    # a SteamVR logger's raw OpenVR matrices: the index preset, by name
    steam = T.load_tracking(DATA / "tracking" / "steamvr_openvr.jsonl", fps=30.0, offsets="auto")
    assert steam.info["offsets"] == "index" and "mdevicetoabsolutetracking" in steam.info["offsets_how"]
    assert detect.name_hint(None, "jsonl_openvr")[0] == "index"
    # Oculus Touch column names: the quest preset
    lines = (tmp_path / "meta.csv").read_text().splitlines()
    renamed = tmp_path / "touch.csv"
    header = lines[1].replace("left_", "LTouch_").replace("right_", "RTouch_").replace("head_", "CenterEye_")
    renamed.write_text("\n".join([header] + lines[2:]) + "\n")
    hint = detect.name_hint(renamed)
    assert hint[0] == "quest" and "ltouch" in hint[1]


def test_tpose_at_the_start_calibrates_the_offsets(tmp_path, take_joints):
    """A 0.8 s T-pose before the take: auto measures the offsets from it (exact for an SMPL-sized body)."""
    n_t = 48
    local = torch.eye(3, dtype=torch.float64).repeat(n_t, 22, 1, 1)
    local[:, 0] = torch.as_tensor(Y_UP_TO_Z_UP) @ local[:, 0]
    rest = skeleton.rest_joints(dtype=torch.float64)
    trans = torch.tensor([0.2, -0.1, 0.0], dtype=torch.float64) + torch.zeros(n_t, 3, dtype=torch.float64)
    trans[:, 2] = 0.95 - rest[0, 2]  # the pelvis 0.95 m above the floor
    tpose = fk_transforms(local, trans)
    tpose[..., :3, 3] += np.random.default_rng(0).normal(scale=2e-4, size=tpose[..., :3, 3].shape)  # sensor noise
    m = np.concatenate([tpose, take_joints])
    path = tmp_path / "tpose.csv"
    T.write_device_recording(m[:, 0], m[:, 1], m[:, 2], path, "csv", convention="unity", rate_hz=72.0,
                             offsets="quest", metadata=False)
    tr = T.load_tracking(path, offsets="auto")
    assert tr.info["offsets"].startswith("tpose@"), tr.info["offsets_how"]
    assert "T-pose at frame" in tr.info["offsets_how"]
    truth = T.tracking_from_matrices(np.arange(len(m)) / 60.0, m[:, 0], m[:, 1], m[:, 2])
    k = min(truth.num_frames, tr.num_frames)
    keep = np.r_[0:n_t - 2, n_t + 2:k]  # not the jump from the T-pose into the take
    err = max(float(np.linalg.norm(tr.device(d)[keep, :3, 3] - truth.device(d)[keep, :3, 3], axis=-1).max())
              for d in ("head", "left", "right"))
    assert err < 0.02  # the head joint is placed the nominal 7 cm behind / 5 cm below the HMD, as the preset does


def test_no_tpose_in_the_sample_takes(take_joints, samples_dir):
    from model.tracking.synth import joint_transforms

    for path in [SAMPLE_TAKE, *sorted(samples_dir.glob("*.bvh"))]:
        m = take_joints if path == SAMPLE_TAKE else joint_transforms(path)
        joints = T.Tracking(np.arange(len(m)) / 60.0, m[:, 0], m[:, 1], m[:, 2], fps=60.0)
        dev = T.remove_offsets(joints, "quest")  # what the devices saw
        frame, _ = detect.find_tpose(dev.head, dev.left, dev.right, 60.0)
        assert frame is None, path.name


@pytest.mark.parametrize("conv", ["unity", "openxr"])
def test_a_headset_pitched_down_is_not_read_as_mirrored_joint_poses(tmp_path, take_joints, conv):
    """A performer who looks down the whole take (the Bandai "exhausted" and "sad" styles: ~45 deg): in
    the wrong handedness the headset's forward axis points up, like a joint pose's +Y, and the old
    shortcut for joint poses took that reading (convention and offsets both wrong, confidence 0.8-0.9).
    Each reading is now weighed with the positions' evidence."""
    m = take_joints.copy()
    pitch = np.radians(45.0)  # about the head joint's +X (SMPL: the body's left), +Z forward turning down
    down = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    m[:, 0, :3, :3] = m[:, 0, :3, :3] @ down
    path = tmp_path / "rec.csv"
    T.write_device_recording(m[:, 0], m[:, 1], m[:, 2], path, "csv", convention=conv, rate_hz=72.0, offsets="quest",
                             metadata=False)
    tr = T.load_tracking(path, offsets="auto")
    assert tr.info["convention"] == conv, tr.info["convention_how"]
    assert tr.info["offsets"] == "quest", tr.info["offsets_how"]

