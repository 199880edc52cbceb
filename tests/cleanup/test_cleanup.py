"""model/cleanup: performer scale, head/hand pins, planted feet, smoothing, key reduction, the game-ready rig.

Everything runs on ground truth (the bundled Bandai take retargeted to SMPL) with synthetic damage
(foot sliding, jitter), never on the bundled weights: the checks do not depend on the model's quality.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from model.body import skeleton
from model.body.motion import Motion
from model.cleanup import keys as K
from model.cleanup.calibrate import calibrate_performer
from model.cleanup.clean import CleanupOptions, clean_motion, cleanup_metrics, fk_np, sole_height
from model.cleanup.smooth import DEFAULT_SIGMA_S, smooth_motion, smooth_transforms
from model.convert import key_fraction, reduce_rig_keys, rig_groups, rig_heads, rig_layout, rig_pose
from model.eval.evaluate import evaluate_motion
from model.geom import rotations as R
from helpers import ROOT


@pytest.fixture(scope="module")
def take() -> Motion:
    from model.mocap.io import load_motion

    return load_motion(ROOT / "assets" / "sample_take.bvh", fps=60.0)


def scaled(m: Motion, s: float) -> Motion:
    """The same take by a performer s times as tall (the floor stays at z = 0)."""
    return Motion(m.local_rot.double(), m.trans.double() * s, m.fps, scale=s)


def targets_of(m: Motion) -> np.ndarray:
    pos, rot = m.global_joints()
    idx = list(skeleton.SPARSE_JOINTS)
    t = np.tile(np.eye(4), (m.num_frames, 3, 1, 1))
    t[:, :, :3, :3] = rot[:, idx].double().numpy()
    t[:, :, :3, 3] = pos[:, idx].double().numpy()
    return t


def sliding(m: Motion, amp_deg: float = 4.0, seed: int = 0) -> Motion:
    """Damage like the weak model's: legs and arms wobble (feet wander ~6 cm at up to ~0.5 m/s), the body
    sinks 4 cm, the hands miss their targets."""
    g = torch.Generator().manual_seed(seed)
    n = m.num_frames
    t = torch.arange(n, dtype=torch.float64) / m.fps
    aa = torch.zeros(n, 22, 3, dtype=torch.float64)
    for j in (1, 2, 4, 5, 16, 17, 18, 19):
        f = 0.3 + 0.9 * torch.rand(3, generator=g, dtype=torch.float64)
        ph = 6.28 * torch.rand(3, generator=g, dtype=torch.float64)
        aa[:, j] = torch.deg2rad(torch.tensor(amp_deg, dtype=torch.float64)) * torch.sin(6.28 * f * t[:, None] + ph)
    local = m.local_rot.double() @ R.axis_angle_to_matrix(aa)
    return Motion(local, m.trans.double() - torch.tensor([0.0, 0.0, 0.04], dtype=torch.float64), m.fps, scale=m.scale)


def jittery(m: Motion, deg: float = 1.5, seed: int = 1) -> Motion:
    g = torch.Generator().manual_seed(seed)
    aa = torch.randn(m.num_frames, 22, 3, generator=g, dtype=torch.float64) * np.radians(deg)
    return Motion(m.local_rot.double() @ R.axis_angle_to_matrix(aa), m.trans.double(), m.fps, scale=m.scale)


def test_calibration_from_head_height_and_typed_height(take):
    for s in (1.0, 0.88, 1.1):
        head = scaled(take, s).global_joints()[0][:, skeleton.HEAD, 2].numpy()
        cal = calibrate_performer(head)
        assert abs(cal.scale - s) < 0.015 * s, cal.how
        assert cal.floor == 0.0 and not cal.warnings
    assert abs(calibrate_performer(head, height=1.54).scale - 0.88) < 1e-9
    # an eye-level origin: the head is never near 1.6 m above z = 0
    eye = calibrate_performer(head - 1.6)
    assert eye.scale == 1.0 and eye.warnings and abs(eye.floor - (np.percentile(head - 1.6, 95) - 1.64)) < 1e-9
    with pytest.raises(ValueError, match="height"):
        calibrate_performer(head, height=3.0)


@pytest.mark.parametrize("s", [1.0, 0.88])
def test_feet_planted_on_the_floor_head_and_wrists_on_target(take, s):
    gt = scaled(take, s)
    bad = sliding(gt)
    targets = targets_of(gt)
    fixed, report = clean_motion(bad, targets)
    before = cleanup_metrics(bad, report.contacts, targets)
    after = cleanup_metrics(fixed, report.contacts, targets)
    assert before["below_cm"] > 3.0 and before["contact_speed_mean_cm_s"] > 10.0  # the damage is real
    assert report.contacts.mean() > 0.7  # the take stands still: both feet are down most of the time
    assert abs(after["lowest_cm"]) <= 3.0 and abs(after["median_lowest_cm"]) <= 3.0
    assert after["below_cm"] <= 1.0
    assert after["contact_speed_mean_cm_s"] < 2.0
    assert after["head_cm"] < 1.0 and after["wrist_cm"] < 1.0
    gt_pos = gt.global_joints()[0]
    e_bad = evaluate_motion(bad, gt)["mpjpe"]
    e_fixed = evaluate_motion(fixed, gt)["mpjpe"]
    assert e_fixed <= e_bad + 0.5, (e_bad, e_fixed)
    assert fixed.scale == s and torch.equal(fixed.trans.new_tensor(0), torch.tensor(0.0, dtype=fixed.trans.dtype))
    assert bad.local_rot.data_ptr() != fixed.local_rot.data_ptr()  # the raw result is kept as it was
    # the planted toe does not move while pinned
    pos = fk_np(fixed.local_rot.numpy(), fixed.trans.numpy(), fixed.rest_joints(torch.float64).numpy())[0]
    for k, toe in enumerate((10, 11)):
        on = report.contacts[k][1:] & report.contacts[k][:-1]
        v = np.linalg.norm(np.diff(pos[:, toe], axis=0), axis=-1)[on] * gt.fps
        assert v.max() < 0.01
    assert gt_pos.shape[0] == pos.shape[0]


@pytest.mark.parametrize("bob", [0.0, 0.05])
def test_a_heel_lifted_for_reach_rises_slowly(take, bob):
    """Where the pelvis is a little too high for a planted foot (in the ground truth itself at a few
    frames; a 5 cm bob over 0.1 s), the heel lifts and the toe stays: both feet stay under the
    animator's 2 cm/s during their contacts (2.33 cm/s here with the earlier 0.05 s ease, 1.36 with 0.1 s)."""
    trans = take.trans.double().clone()
    trans[200:206, 2] += bob
    m = Motion(take.local_rot.double(), trans, take.fps, scale=1.0)
    fixed, report = clean_motion(m, targets_of(take))
    assert report.contacts[:, 195:215].all()  # the bob happens with both feet down
    after = cleanup_metrics(fixed, report.contacts, None)
    assert after["contact_speed_cm_s"] < 2.0 and after["contact_toe_speed_cm_s"] < 0.01, after


def test_limb_ik_flexes_the_middle_joint_about_its_own_hinge(take):
    """Where the limb is clearly bent in the model's pose, the elbow / knee only flexes about the axis it
    bends about (the limb's plane keeps its place on the upper bone); everywhere the end reaches the
    target and the other joints do not move."""
    from model.cleanup import clean as C
    bad = sliding(take, amp_deg=12.0)
    local = bad.local_rot.double().numpy().copy()
    trans = bad.trans.double().numpy()
    rest = bad.rest_joints(torch.float64).numpy()
    pos, glob = fk_np(local, trans, rest)
    gt_pos = fk_np(take.local_rot.double().numpy(), trans, rest)[0]  # the same pelvis: every target in reach
    for chain in C.ARMS + C.LEGS:
        j0, j1, j2 = chain
        before = local.copy()
        res = C._solve_chain(local, glob, pos, chain, gt_pos[:, j2], rest)
        new_pos, _ = fk_np(local, trans, rest)
        assert res.max() < 2e-6 and np.abs(new_pos[:, j2] - gt_pos[:, j2]).max() < 2e-6  # (the 1e-6 reach margin)
        assert np.array_equal(np.delete(local, [j0, j1], axis=1), np.delete(before, [j0, j1], axis=1))
        # the middle joint's change is a turn about the hinge axis seen from the upper bone
        change = np.swapaxes(before[:, j1], -1, -2) @ local[:, j1]
        hinge_world = np.cross(pos[:, j0] - pos[:, j1], pos[:, j2] - pos[:, j1])
        hinge = (np.swapaxes(glob[:, j1], -1, -2) @ hinge_world[..., None])[..., 0]
        bent = np.linalg.norm(hinge, axis=-1) / np.linalg.norm(pos[:, j0] - pos[:, j1], axis=-1) \
            / np.linalg.norm(pos[:, j2] - pos[:, j1], axis=-1) >= C.BEND_SURE
        assert bent.mean() > 0.1, bent.mean()  # (the test take is mostly near-straight limbs)
        hinge /= np.linalg.norm(hinge, axis=-1, keepdims=True)
        turned = np.abs(np.einsum("nij,nj->ni", change, hinge) - hinge).max(axis=1)
        assert turned[bent].max() < 1e-6  # the hinge axis is the turn's fixed direction
        assert np.abs(np.arccos(np.clip((np.trace(change, axis1=1, axis2=2) - 1) / 2, -1, 1))).max() > 0.01
        pos, glob = fk_np(local, trans, rest)


def test_wrist_out_of_reach_to_the_side_is_reached_by_a_lean(take):
    """A tracked wrist a little beyond the straight arm, where a twist of the chest cannot bring it nearer
    (straight out from the collar): the chest leans towards it about the head, eased in and out; the
    wrist and head are on their targets, frames well away from it are untouched."""
    from model.cleanup import clean as C
    gt = Motion(take.local_rot[:180].double(), take.trans[:180].double(), take.fps)
    targets = targets_of(gt)
    rest = gt.rest_joints(torch.float64).numpy()
    pos = fk_np(gt.local_rot.numpy(), gt.trans.numpy(), rest)[0]
    off = C._offsets(rest)
    shoulder, elbow, wrist = C.ARMS[0]
    collar = skeleton.PARENTS[shoulder]
    span = np.linalg.norm(off[[shoulder, elbow, wrist]], axis=-1).sum()
    far = targets.copy()
    side = np.cross(gt.global_joints()[1][:, C._CHEST].numpy() @ np.array([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side, axis=-1, keepdims=True)  # level, across the chest
    f = slice(80, 100)
    out = np.sign(np.sum(side[f] * (pos[f, collar] - pos[f, C._CHEST]), axis=-1))[:, None] * side[f]  # the arm's side
    far[f, 1, :3, 3] = pos[f, collar] + (span + 0.02) * out
    assert (np.linalg.norm(far[f, 1, :3, 3] - pos[f, collar], axis=-1) > span + 0.015).all()  # out of reach
    ref, _ = clean_motion(gt, targets, CleanupOptions(feet=False))
    fixed, rep = clean_motion(gt, far, CleanupOptions(feet=False))
    m = cleanup_metrics(fixed, targets=far)
    assert m["wrist_cm"] < 0.01 and m["head_cm"] < 0.01 and rep.hand_residual.max() < 1e-4
    change = np.swapaxes(ref.global_joints()[1][:, C._CHEST].numpy(), -1, -2) @ fixed.global_joints()[1][:, C._CHEST].numpy()
    turn = np.degrees(np.arccos(np.clip((np.trace(change, axis1=1, axis2=2) - 1) / 2, -1, 1)))  # the chest's turn
    assert turn.max() > 5.0 and np.abs(np.diff(turn)).max() < 0.15 * turn.max()  # eased in and out, no snap
    away = np.r_[0:50, 150:180]  # (rounding in the re-pinned root shifts a straight arm's IK by < 1e-9)
    assert torch.allclose(fixed.local_rot[away], ref.local_rot[away], rtol=0, atol=1e-8)
    assert torch.allclose(fixed.trans[away], ref.trans[away], rtol=0, atol=1e-12)
    assert (fixed.trans - ref.trans).norm(dim=-1).max() < 0.05  # a lean, not a walk


def test_switches_and_floor(take):
    gt = scaled(take, 1.0)
    bad = sliding(gt)
    only_pins, rep = clean_motion(bad, targets_of(gt), CleanupOptions(feet=False))
    assert not rep.contacts.any()
    assert torch.allclose(only_pins.local_rot[:, 4], bad.local_rot[:, 4].double())  # legs untouched
    nothing, _ = clean_motion(bad, None, CleanupOptions(pin_head=False, pin_hands=False, feet=False))
    assert torch.allclose(nothing.local_rot, bad.local_rot.double()) and torch.allclose(nothing.trans, bad.trans)
    raised, _ = clean_motion(bad, None, CleanupOptions(pin_head=False, pin_hands=False, floor=0.05))
    pos = raised.global_joints()[0].double().numpy()
    assert sole_height(pos, 1.0, 0.05).min() > -0.01


def test_smoothing_cuts_jitter_and_keeps_the_pose(take):
    gt = scaled(take, 1.0)
    noisy = jittery(gt)
    smooth = smooth_motion(noisy, DEFAULT_SIGMA_S)
    a, b = evaluate_motion(noisy, gt), evaluate_motion(smooth, gt)
    assert b["jitter"] <= 0.4 * a["jitter"], (a["jitter"], b["jitter"])
    assert b["mpjpe"] < a["mpjpe"] + 0.5
    assert torch.equal(smooth_motion(noisy, 0.0).local_rot, noisy.local_rot)
    assert smooth.num_frames == noisy.num_frames and smooth.meta["smoothed_sigma_s"] == DEFAULT_SIGMA_S


def test_smooth_transforms_keep_rigid_transforms_and_cut_noise(take):
    clean = targets_of(scaled(take, 1.0))
    g = np.random.default_rng(3)
    noisy = clean.copy()
    noisy[..., :3, 3] += g.normal(0, 0.004, noisy[..., :3, 3].shape)          # 4 mm tracker noise
    noisy[..., :3, :3] = (R.axis_angle_to_matrix(torch.from_numpy(g.normal(0, np.radians(1.0), noisy.shape[:2] + (3,))))
                          .numpy() @ noisy[..., :3, :3])
    out = smooth_transforms(noisy, take.fps, DEFAULT_SIGMA_S)
    assert out.shape == noisy.shape and np.array_equal(out[..., 3, :], noisy[..., 3, :])
    rot = out[..., :3, :3]
    assert np.abs(rot @ np.swapaxes(rot, -1, -2) - np.eye(3)).max() < 1e-9 and np.linalg.det(rot).min() > 0.999
    def accel(t):  # mean frame-to-frame acceleration of the positions
        return np.linalg.norm(np.diff(t[..., :3, 3], 2, axis=0), axis=-1).mean()

    assert accel(out) < 0.4 * accel(noisy), (accel(noisy), accel(out))
    err_in = np.linalg.norm(noisy[..., :3, 3] - clean[..., :3, 3], axis=-1).mean()
    err_out = np.linalg.norm(out[..., :3, 3] - clean[..., :3, 3], axis=-1).mean()
    assert err_out < err_in, (err_in, err_out)
    assert np.array_equal(smooth_transforms(noisy, take.fps, 0.0), noisy)
    with pytest.raises(ValueError, match="sigma"):
        smooth_transforms(noisy, take.fps, -1.0)


def test_smoothing_with_pins_keeps_the_result_smooth(take):
    """What pipeline.postprocess runs with smoothing on: smooth the body and the pin targets, then pin.
    Pinning to the raw (jittery) trackers would bring their jitter back into head and hands."""
    gt = scaled(take, 1.0)
    tracked = targets_of(jittery(gt, deg=1.0, seed=5))
    body = jittery(gt)
    opts = CleanupOptions(feet=False)
    raw, _ = clean_motion(body, tracked, opts)
    smoothed, _ = clean_motion(smooth_motion(body), smooth_transforms(tracked, gt.fps), opts)
    a, b = evaluate_motion(raw, gt), evaluate_motion(smoothed, gt)
    assert b["jitter"] <= 0.4 * a["jitter"], (a["jitter"], b["jitter"])
    assert b["mpjpe"] < a["mpjpe"] + 0.5
    on_smoothed = cleanup_metrics(smoothed, None, smooth_transforms(tracked, gt.fps))
    assert on_smoothed["head_cm"] < 0.1 and on_smoothed["wrist_cm"] < 1.0, on_smoothed
    truth = targets_of(gt)[:, :, :3, 3]
    pos = smoothed.global_joints()[0].double().numpy()[:, list(skeleton.SPARSE_JOINTS)]
    assert np.linalg.norm(pos - truth, axis=-1).mean() < np.linalg.norm(tracked[:, :, :3, 3] - truth, axis=-1).mean()


def test_key_reduction_within_tolerance(take):
    gt = scaled(take, 1.0)
    lay = rig_layout(gt.rest_joints(torch.float64), naming="blender", root=True, lift=True)
    pose = rig_pose(gt.local_rot, gt.trans, lay, fps=gt.fps)
    keys, slope = reduce_rig_keys(pose, lay, tol=0.005)
    assert key_fraction(pose, keys) <= 0.25
    dense = pose.flat()
    approx = dense.copy()
    for (_, _, cols), kk in zip(rig_groups(pose), keys):
        approx[:, cols] = K.hermite(kk, dense[kk][:, cols], slope[kk][:, cols], len(dense))
    err = np.linalg.norm(rig_heads(pose.with_flat(approx), lay) - rig_heads(pose, lay), axis=-1)
    assert err.max() <= 0.005
    # the handles reproduce the Hermite curve (what Blender evaluates for FREE handles a third of the way)
    kk = keys[0]
    left, right = K.key_handles(kk, dense[kk][:, :4], slope[kk][:, :4], 1.0 + kk)
    assert np.allclose(right[:-1, :, 0], (1.0 + kk[:-1] + np.diff(kk) / 3)[:, None])
    assert np.allclose(left[1:, :, 0], (1.0 + kk[1:] - np.diff(kk) / 3)[:, None])


@pytest.mark.parametrize("kw", [{}, {"naming": "blender", "root": True, "lift": True}])
def test_rig_pose_is_the_smpl_motion(take, kw):
    gt = scaled(take, 0.88)
    rest = gt.rest_joints(torch.float64)
    lay = rig_layout(rest, **kw)
    heads = rig_heads(rig_pose(gt.local_rot, gt.trans, lay, fps=gt.fps), lay)
    assert np.abs(heads[:, :22] - gt.global_joints()[0].numpy()).max() < 1e-6
    if kw:
        assert lay.names[22] == "root" and lay.parents[0] == 22 and np.allclose(lay.heads[22], 0)
        assert abs(min(lay.heads[10, 2], lay.heads[11, 2]) - 0.025 * 0.88) < 1e-9  # rest feet on the floor
        inplace = rig_heads(rig_pose(gt.local_rot, gt.trans, lay, fps=gt.fps, in_place=True), lay)
        assert np.abs(inplace[:, 0, :2]).max() < 0.01
        assert all(n.endswith((".L", ".R")) == (n[:-2] + (".R" if n.endswith(".L") else ".L") in lay.names)
                   for n in lay.names)


def test_hinge_axes_are_the_bend_of_real_limbs(take):
    """HINGE_AXES (each hinge's flexion axis in its chain's first joint's rest frame) is the side real
    elbows and knees bend to: the bend's normal on the take's clearly bent frames, seen from the upper bone."""
    from model.cleanup import clean as C
    rest = take.rest_joints(torch.float64).numpy()
    pos, glob = fk_np(take.local_rot.double().numpy(), take.trans.double().numpy(), rest)
    for j0, j1, j2 in C.ARMS + C.LEGS:
        a, b, c = pos[:, j0], pos[:, j1], pos[:, j2]
        n = np.cross(a - b, c - b)
        sin_bend = np.linalg.norm(n, axis=-1) / np.linalg.norm(a - b, axis=-1) / np.linalg.norm(c - b, axis=-1)
        local_n = np.einsum("nji,nj->ni", glob[:, j0], n)
        local_n /= np.linalg.norm(local_n, axis=-1, keepdims=True)
        bent = sin_bend > 0.15
        assert bent.sum() >= 10, (j1, bent.sum())
        side = local_n[bent] @ np.asarray(C.HINGE_AXES[j1])
        assert (side > 0.8).mean() > 0.95, (j1, np.percentile(side, [5, 50]))


def test_nearly_straight_elbow_bends_forwards_without_flipping(take):
    """A model elbow that wavers about straight (bent a little backwards, then a little forwards, frame
    by frame) and a still wrist target well inside the reach: the IK bends the elbow the anatomical way in
    every frame and the elbow stays put (with the bend's plane the model's alone it jumped 7.8 cm from
    frame to frame here); the wrist is on its target."""
    from model.cleanup import clean as C
    n = 40
    local = np.tile(np.eye(3), (n, 22, 1, 1))
    local[:, 0] = take.local_rot[0, 0].double().numpy()  # the take's upright root
    trans = np.zeros((n, 3))
    rest = take.rest_joints(torch.float64).numpy()
    shoulder, elbow, wrist = C.ARMS[1]
    hinge = np.asarray(C.HINGE_AXES[elbow])
    wobble = np.radians(3.0) * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # +-3 deg about straight
    local[:, elbow] = R.axis_angle_to_matrix(torch.from_numpy(hinge[None] * wobble[:, None])).numpy()
    pos, glob = fk_np(local, trans, rest)
    off = C._offsets(rest)
    reach = np.linalg.norm(off[elbow]) + np.linalg.norm(off[wrist])
    target = pos[:, shoulder] + 0.85 * reach * C._unit(pos[:, wrist] - pos[:, shoulder])
    target[:] = target[0]  # a still target
    res = C._solve_chain(local, glob, pos, C.ARMS[1], target, rest)
    new_pos, new_glob = fk_np(local, trans, rest)
    assert res.max() < 1e-6 and np.abs(new_pos[:, wrist] - target).max() < 1e-6
    a, b, c = new_pos[:, shoulder], new_pos[:, elbow], new_pos[:, wrist]
    side = np.einsum("ni,ni->n", np.cross(a - b, c - b), new_glob[:, shoulder] @ hinge)
    assert (side > 0).all()  # bent forwards everywhere
    step = np.linalg.norm(np.diff(new_pos[:, elbow], axis=0), axis=-1)
    assert step.max() < 0.005, step.max()
