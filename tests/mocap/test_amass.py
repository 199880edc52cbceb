import numpy as np
import pytest
import torch

from model.mocap import amass as A
from model.body.motion import Motion
from model.mocap.io import MotionFormatError, iter_motion_files, load_motion
from model.geom.rotations import axis_angle_to_matrix


def poses(n, width, seed=0):
    return np.random.default_rng(seed).normal(scale=0.6, size=(n, width))


def write(path, **fields):
    np.savez(path, **fields)
    return path


def test_smplh(tmp_path):
    p = poses(20, 156)
    f = write(tmp_path / "a_poses.npz", poses=p, trans=np.arange(60.0).reshape(20, 3), betas=np.ones(16),
              gender=np.array("female"), mocap_framerate=np.array(120.0), dmpls=np.zeros((20, 8)))
    m = A.read_amass(f)
    assert m.num_frames == 20 and m.fps == 120.0 and m.gender == "female" and m.meta["model"] == "smplh"
    assert m.local_rot.dtype == torch.float32 and m.betas.shape == (16,)
    want = axis_angle_to_matrix(torch.from_numpy(p[:, :66]).reshape(20, 22, 3))
    assert torch.allclose(m.local_rot.double(), want, atol=1e-6)
    assert torch.allclose(m.trans.double(), torch.arange(60.0, dtype=torch.float64).reshape(20, 3))


def test_smplx_bytes_gender_and_frame_rate_key(tmp_path):
    f = write(tmp_path / "x_stageii.npz", poses=poses(7, 165), trans=np.zeros((7, 3), np.float32), betas=np.zeros(10),
              gender=np.array(b"male"), mocap_frame_rate=np.array(60.0), surface_model_type=np.array("smplx"))
    m = A.read_amass(f)
    assert m.meta["model"] == "smplx" and m.meta["fps_key"] == "mocap_frame_rate" and m.gender == "male"
    assert m.fps == 60.0 and m.betas.shape == (10,)


def test_plain_smpl_and_missing_optional_fields(tmp_path):
    f = write(tmp_path / "s.npz", poses=poses(3, 72), trans=np.zeros((3, 3)), mocap_framerate=30)
    m = A.read_amass(f)
    assert m.gender == "neutral" and m.betas is None and m.meta["model"] == "smpl"


def test_write_round_trip(tmp_path):
    aa = torch.from_numpy(poses(11, 66, seed=2)).reshape(11, 22, 3)
    m = Motion(local_rot=axis_angle_to_matrix(aa).float(), trans=torch.randn(11, 3), fps=59.94, gender="male",
               betas=torch.arange(10.0))
    A.write_amass(tmp_path / "out.npz", m)
    with np.load(tmp_path / "out.npz", allow_pickle=False) as z:
        assert set(z.files) == {"poses", "trans", "betas", "gender", "mocap_framerate"}
        assert z["poses"].shape == (11, 156) and not z["poses"][:, 66:].any()
        assert z["betas"].shape == (16,) and z["betas"][9] == 9 and z["betas"][10:].sum() == 0
        assert str(z["gender"]) == "male" and float(z["mocap_framerate"]) == pytest.approx(59.94)
    r = A.read_amass(tmp_path / "out.npz")
    assert torch.allclose(r.local_rot, m.local_rot, atol=1e-5)
    assert torch.allclose(r.trans, m.trans, atol=1e-6) and r.fps == pytest.approx(59.94)


@pytest.mark.parametrize("fields,match", [
    (dict(trans=np.zeros((4, 3)), mocap_framerate=30.0), "missing field.*poses"),
    (dict(poses=poses(4, 156), trans=np.zeros((4, 3))), "missing field.*mocap_framerate or mocap_frame_rate"),
    (dict(poses=poses(4, 100), trans=np.zeros((4, 3)), mocap_framerate=30.0), "'poses' must be N x 72, 156 or 165"),
    (dict(poses=poses(4, 156), trans=np.zeros((5, 3)), mocap_framerate=30.0), "'trans' must be 4 x 3"),
    (dict(poses=np.where(np.eye(4, 156) > 0, np.nan, 0.0), trans=np.zeros((4, 3)), mocap_framerate=30.0),
     r"'poses' has a NaN/inf value at index \(0, 0\)"),
    (dict(poses=poses(4, 156), trans=np.zeros((4, 3)), mocap_framerate=-1.0), "positive"),
    (dict(poses=poses(4, 156), trans=np.zeros((4, 3)), mocap_framerate=30.0, gender=np.array("robot")), "'gender' must be one of"),
    (dict(poses=poses(4, 156), trans=np.zeros((4, 3)), mocap_framerate=30.0, gender=np.array(["male", "female"])), "one string"),
    (dict(poses=poses(0, 156), trans=np.zeros((0, 3)), mocap_framerate=30.0), "no frames"),
])
def test_malformed(tmp_path, fields, match):
    f = write(tmp_path / "bad.npz", **fields)
    with pytest.raises(MotionFormatError, match=match) as e:
        A.read_amass(f)
    assert str(f) in str(e.value) and isinstance(e.value, ValueError)


def test_pickled_and_garbage_files_are_refused(tmp_path):
    f = write(tmp_path / "obj.npz", poses=poses(2, 156), trans=np.zeros((2, 3)), mocap_framerate=30.0,
              gender=np.array({"x": 1}, dtype=object))
    with pytest.raises(A.AmassFormatError, match="pickle"):
        A.read_amass(f)
    g = tmp_path / "text.npz"
    g.write_text("not a zip")
    with pytest.raises(A.AmassFormatError, match="text.npz"):
        A.read_amass(g)


def test_load_motion_and_iter_motion_files(tmp_path, samples_dir):
    (tmp_path / "sub" / "deeper").mkdir(parents=True)
    write(tmp_path / "sub" / "deeper" / "a.npz", poses=poses(13, 156), trans=np.zeros((13, 3)), mocap_framerate=120.0)
    write(tmp_path / "sub" / "shape.npz", betas=np.zeros(16), gender=np.array("male"))
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "b.BVH").write_text((samples_dir / "dataset-2_run_active_001.bvh").read_text())
    files = iter_motion_files([tmp_path, tmp_path / "b.BVH"])
    assert [f.relative_to(tmp_path).as_posix() for f in files] == ["b.BVH", "sub/deeper/a.npz"]
    m = load_motion(tmp_path / "sub" / "deeper" / "a.npz", fps=60.0)
    assert m.fps == 60.0 and m.num_frames == 7
    assert load_motion(tmp_path / "sub" / "deeper" / "a.npz", fps=None).num_frames == 13
    assert load_motion(tmp_path / "b.BVH", fps=30.0).num_frames == 68
    with pytest.raises(MotionFormatError, match="unsupported file type"):
        iter_motion_files(tmp_path / "notes.txt")
    with pytest.raises(MotionFormatError, match="unsupported file type"):
        load_motion(tmp_path / "notes.txt")
    with pytest.raises(FileNotFoundError):
        iter_motion_files(tmp_path / "nope")
