"""Ground truth, heatmaps and metrics in headless Blender (bpy 5.0): benchmark operator, colours against
independently computed errors, save/reload, the panel's numbers, mmd_convert --gt vs model.eval.evaluate,
exports, and the SMPL-mesh path with a synthetic model file."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import model.tracking.recording  # noqa: F401
from blender_support import ROOT, TINY, synthetic_motion
from helpers import synthetic_smpl_model

bpy = pytest.importorskip("bpy")


@pytest.fixture
def gt_file(tmp_path):
    """A short ground-truth take as an AMASS npz (SMPL-H layout, betas)."""
    from model.mocap import amass
    motion = synthetic_motion(n=72, seed=5)
    motion.betas = torch.linspace(-1.0, 1.0, 16)
    path = tmp_path / "walk.npz"
    amass.write_amass(path, motion)
    return path


def independent_errors(rec, gt_path, seed: int = 0) -> np.ndarray:
    """(N, 22) cm computed here from scratch: the protocol input, the model, FK, distances."""
    from model.mocap import amass
    from model.body import features
    from model.body import skeleton
    gt = amass.read_amass(gt_path)
    rest = skeleton.rest_joints("male")
    out = rec.run(features.sparse_from_motion(gt.local_rot.float(), gt.trans.float(), rest), seed=seed)
    r64 = rest.double()
    p, _ = skeleton.forward_kinematics(out.local_rot.double(), out.trans.double(), r64)
    g, _ = skeleton.forward_kinematics(gt.local_rot.double(), gt.trans.double(), r64)
    return ((p - g).norm(dim=-1) * 100.0).numpy()


def vertex_group_weights(body) -> np.ndarray:
    from model.body.skeleton import JOINT_NAMES

    w = np.zeros((len(body.data.vertices), 22))
    names = {vg.index: vg.name for vg in body.vertex_groups}
    for v in body.data.vertices:
        for g in v.groups:
            w[v.index, JOINT_NAMES.index(names[g.group])] = g.weight
    return w


def attribute_colours(body, name: str = "mmd_error") -> np.ndarray:
    attr = body.data.color_attributes[name]
    out = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color", out)
    return out.reshape(-1, 4)


def benchmark(gt_file):
    from mmd_blender import ghost

    assert bpy.ops.vrmocap.benchmark(filepath=str(gt_file)) == {"FINISHED"}
    recon = bpy.context.view_layer.objects.active
    return recon, ghost.ghost_of(recon)


def test_benchmark_colours_equal_the_colour_map_of_independent_errors(scene, tiny_model, gt_file):
    from mmd_blender import heatmap, rig
    from model.eval import colormap
    recon, gt = benchmark(gt_file)
    assert recon.get("mmd_role") == "reconstruction" and gt.get("mmd_role") == "ground_truth"
    assert recon.animation_data.action is not gt.animation_data.action
    body, gt_body = rig.body_of(recon), rig.body_of(gt)
    assert body["mmd_body"] == "anny" and len(body.data.vertices) > 10_000
    assert gt.data.display_type in ("OCTAHEDRAL", "WIRE") and gt_body.data.materials[0].name == "MMD ghost"
    assert body.data.materials[0].name == heatmap.MATERIAL
    assert body.data.color_attributes.active_color.name == heatmap.ATTR
    node = next(n for n in body.data.materials[0].node_tree.nodes if n.type == "VERTEX_COLOR")
    assert node.layer_name == heatmap.ATTR

    errors = independent_errors(tiny_model, gt_file)
    weights = vertex_group_weights(body)
    lo, hi = 10.0, float(np.ceil(errors.max()))  # an untrained model: errors of a metre, spread over the map
    scene.vr_mocap.heatmap_min, scene.vr_mocap.heatmap_max = lo, hi
    for k in (0, 17, 71):
        scene.frame_set(1 + k)  # the take starts at frame 1 at 60 fps: scene frame 1 + k is model frame k
        e = errors[k]
        v = weights @ e / weights.sum(1)
        want = colormap.srgb_to_linear(colormap.apply(v, lo, hi, "viridis"))
        got = attribute_colours(body)
        assert np.abs(got[:, :3] - want).max() < 1e-5, k
        assert np.ptp(got[:, 1]) > 0.2  # the colours do vary over the body
        bones = np.array([recon.pose.bones[n].color.custom.normal[:] for n in heatmap.model.skeleton.JOINT_NAMES])
        assert np.abs(bones - np.round(colormap.apply(e, lo, hi) * 255) / 255).max() < 1e-6  # theme colours are 8 bit
        props = np.array([recon.pose.bones[n]["mmd_error_cm"] for n in heatmap.model.skeleton.JOINT_NAMES])
        assert np.allclose(props, e, atol=1e-3)  # animated custom properties (float32 keys)
    scene.vr_mocap.heatmap_colormap = "INFERNO"  # settings recolour at once
    want = colormap.srgb_to_linear(colormap.apply(weights @ errors[71] / weights.sum(1), lo, hi, "inferno"))
    assert np.abs(attribute_colours(body)[:, :3] - want).max() < 1e-5
    scene.vr_mocap.heatmap_bones = False
    assert recon.pose.bones["head"].color.palette == "DEFAULT"
    scene.vr_mocap.ghost_wire = True  # wire ghost: wire in the viewport, a Wireframe modifier in renders
    assert gt_body.display_type == "WIRE" and gt_body.modifiers["MMD ghost wire"].show_render
    assert gt.data.display_type == "WIRE"


def test_errors_survive_save_and_reload(scene, tiny_model, gt_file, tmp_path):
    from mmd_blender import anim, heatmap, rig

    recon, _gt = benchmark(gt_file)
    errors, fps, start = heatmap.errors_of(recon)
    name = recon.name
    path = tmp_path / "bench.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    recon = bpy.data.objects[name]
    back, fps2, start2 = heatmap.errors_of(recon)
    assert np.array_equal(back, errors) and (fps2, start2) == (fps, start)
    curves = [c for c in anim.action_fcurves(recon) if c.data_path.endswith('["mmd_error_cm"]')]
    assert len(curves) == 22 and all(len(c.keyframe_points) == errors.shape[0] for c in curves)
    wrist = next(c for c in curves if '"left_wrist"' in c.data_path)
    assert np.allclose([wrist.evaluate(1 + k) for k in range(errors.shape[0])], errors[:, 20], atol=1e-3)
    body = rig.body_of(recon)
    bpy.context.scene.frame_set(1 + 40)  # the persistent handler still recolours after loading
    w = heatmap.skin_weights(body)
    want = heatmap.model.heatmap.vertex_colours(w, errors[40], *heatmap.settings(bpy.context.scene)[:3])
    assert np.abs(attribute_colours(body) - want).max() < 1e-6
    assert heatmap.metrics_of(recon)["n_frames"] == errors.shape[0]


class _Layout:
    """Records what a panel draws (labels' texts, properties and operators)."""

    def __init__(self, log: list) -> None:
        self.log = log

    def __getattr__(self, name):
        if name in ("row", "column", "box", "split", "grid_flow", "column_flow"):
            return lambda *a, **k: _Layout(self.log)
        if name == "label":
            return lambda text="", **k: self.log.append(("label", text))
        if name == "prop":
            return lambda data, prop, **k: self.log.append(("prop", prop))
        if name == "operator":
            return lambda idname, **k: (self.log.append(("operator", idname)), SimpleNamespace())[1]
        return lambda *a, **k: None

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)


def test_panel_metrics_equal_model_evaluate(scene, tiny_model, gt_file):
    from mmd_blender import heatmap, panels
    from model.eval import evaluate
    recon, _gt = benchmark(gt_file)
    expected = evaluate.evaluate_takes(tiny_model, evaluate.file_takes([gt_file]), seed=0, progress=False).metrics
    stored = heatmap.metrics_of(recon)
    assert stored == evaluate.result_json(expected)  # the very numbers model.eval.evaluate computes
    log: list = []
    panels.VRMOCAP_PT_heatmap.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    labels = [t for kind, t in log if kind == "label"]
    for label, value in panels.metric_rows(expected):
        i = labels.index(label)
        assert labels[i + 1] == value  # e.g. "MPJPE [cm]" then "12.34", formatted as model.eval.evaluate's table
    assert {"MPJRE [deg]", "MPJPE [cm]", "MPJVE [cm/s]", "Hand PE [cm]", "Upper PE [cm]", "Lower PE [cm]",
            "Root PE [cm]", "Jitter [1e2 m/s^3]"} <= set(labels)
    summary = heatmap.summary_of(recon)
    assert f"{summary['worst_joints'][0]['joint']}: {summary['worst_joints'][0]['mean_cm']:.2f} cm" in labels
    assert any(t.startswith("Worst frame: ") for t in labels)
    ops = [t for kind, t in log if kind == "operator"]
    assert {"vrmocap.jump_worst_frame", "vrmocap.export_errors", "vrmocap.export_summary"} <= set(ops)
    props = [t for kind, t in log if kind == "prop"]
    assert [f"legend_{k}" for k in range(8)] == [p for p in props if p.startswith("legend_")]


def test_jump_to_worst_frame_and_exports(scene, tiny_model, gt_file, tmp_path):
    from mmd_blender import heatmap
    from model.eval import heatmap as hm
    recon, _gt = benchmark(gt_file)
    errors, fps, _start = heatmap.errors_of(recon)
    worst = int(np.argmax(errors.mean(axis=1)))
    assert bpy.ops.vrmocap.jump_worst_frame() == {"FINISHED"}
    assert scene.frame_current == 1 + worst
    csv_path, json_path = tmp_path / "e.csv", tmp_path / "s.json"
    assert bpy.ops.vrmocap.export_errors(filepath=str(csv_path)) == {"FINISHED"}
    assert bpy.ops.vrmocap.export_summary(filepath=str(json_path)) == {"FINISHED"}
    assert np.allclose(hm.read_errors_csv(csv_path), errors, atol=1e-6)
    d = json.loads(json_path.read_text())
    assert d["metrics"] == heatmap.metrics_of(recon) and d["summary"]["worst_frame"] == worst
    assert d["ground_truth"].endswith("walk.npz")


def test_import_ground_truth_scores_an_existing_result(scene, tiny_model, gt_file):
    """Run MMD on a take, then bring its ground truth in: the ghost lines up and the result is scored."""
    from mmd_blender import ghost, heatmap, pipeline, rig, takes
    from model.eval import evaluate
    take = pipeline.load_motion_take(gt_file)
    take.ground_truth = None  # as if the take came from elsewhere
    scene.frame_current = 11
    scene.vr_mocap.take = takes.add_take(scene, take)
    assert bpy.ops.vrmocap.run() == {"FINISHED"}
    recon = bpy.context.view_layer.objects.active
    assert bpy.ops.vrmocap.import_ground_truth(filepath=str(gt_file)) == {"FINISHED"}
    gt = ghost.ghost_of(recon)
    assert gt is not None and rig.stored_motion(gt)[1] == 11.0 == heatmap.errors_of(recon)[2]
    stored, _start = rig.stored_motion(recon)
    expected = evaluate.evaluate_motion(stored, pipeline.load_ground_truth(gt_file))
    assert heatmap.metrics_of(recon) == evaluate.result_json(expected)
    assert bpy.ops.vrmocap.compare() == {"FINISHED"}  # scoring again gives the same


@pytest.mark.slow
def test_mmd_convert_benchmark_matches_model_evaluate(addon, gt_file, tmp_path):
    from mmd_blender import cli, heatmap
    from model.nn.inference import Reconstructor
    from model.nn.weights import save_weights

    rec = Reconstructor.random(TINY, seed=1)
    weights = save_weights(tmp_path / "tiny.safetensors", rec.model, rec.cfg, rec.mean, rec.std)
    out = tmp_path / "out"
    rc = cli.main([str(gt_file), "--gt", str(gt_file), "-o", str(out), "--weights", str(weights), "--seed", "7",
                   "--device", "cpu", "--quiet", "--render-size", "128x72"])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["walk.blend", "walk_errors.csv", "walk_heatmap.png",
                                                     "walk_metrics.json"]
    # same device and thread count as this process (the addon fixture runs torch on 1 thread): bit-identical
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()), MKL_NUM_THREADS=str(torch.get_num_threads()))
    proc = subprocess.run([sys.executable, "-m", "model.eval", "--data", str(gt_file), "--weights", str(weights),
                           "--seed", "7", "--device", "cpu", "--json", str(tmp_path / "eval.json"), "--no-progress"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    ours = json.loads((out / "walk_metrics.json").read_text())
    theirs = json.loads((tmp_path / "eval.json").read_text())
    assert list(ours) == list(theirs) and ours == theirs
    img = bpy.data.images.load(str(out / "walk_heatmap.png"))
    px = np.empty(128 * 72 * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    assert tuple(img.size) == (128, 72) and px.reshape(-1, 4)[:, :3].std() > 0.02
    bpy.ops.wm.open_mainfile(filepath=str(out / "walk.blend"))
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert sorted(o.get("mmd_role") for o in arms) == ["ground_truth", "reconstruction"]
    recon = next(o for o in arms if heatmap.has_heatmap(o))
    assert heatmap.metrics_of(recon) == ours
    worst = heatmap.summary_of(recon)["worst_frame"]
    assert bpy.context.scene.frame_current == 1 + worst  # saved on the worst frame, as rendered


def test_mmd_convert_tracking_with_bvh_ground_truth(addon, tiny_model, tmp_path, capsys):
    """The bundled VR recording against the Bandai take it was made from (full-body BVH, retargeted)."""
    from mmd_blender import cli

    out = tmp_path / "o"
    rc = cli.main([str(ROOT / "assets" / "sample_vr_recording.csv"), "--gt", str(ROOT / "assets" / "sample_take.bvh"),
                   "-o", str(out), "--convention", "unity", "--offsets", "quest", "--quiet", "--no-render",
                   "--steps", "1", "--ghost-offset", "1.0"])
    text = capsys.readouterr()
    assert rc == 0, text.out + text.err
    metrics = json.loads((out / "sample_vr_recording_metrics.json").read_text())
    assert metrics["n_frames"] >= 495 and metrics["mpjpe"] > 0


def test_usage_errors_of_gt_options(addon, capsys, tmp_path):
    from mmd_blender import cli

    assert cli.main(["a.csv", "b.csv", "-o", str(tmp_path), "--gt", "g.npz"]) == 2
    assert "exactly one input" in capsys.readouterr().err
    assert cli.main(["a.csv", "-o", str(tmp_path), "--gt", "g.npz", "--heatmap-max", "0"]) == 2
    assert "--heatmap-max" in capsys.readouterr().err


def test_smpl_mesh_from_a_synthetic_model_file(scene, gt_file, tmp_path):
    """With the preferences' SMPL folder: the ghost gets the SMPL mesh with the file's betas, and Blender's
    armature deforms it exactly as SMPL's own linear blend skinning (smplx) does."""
    smplx = pytest.importorskip("smplx", reason="smplx is not installed: the SMPL-mesh path is optional "
                                                "(pip install --no-deps smplx to test it)")
    from mmd_blender import ghost, heatmap, pipeline, rig
    from model.body import mesh as body_mesh
    folder = tmp_path / "models"
    data = synthetic_smpl_model(folder / "smpl" / "SMPL_MALE.npz")
    motion = pipeline.load_ground_truth(gt_file)
    _recon_body, gt_body, notes = heatmap.bodies(motion, str(folder))
    assert notes == [] and gt_body.source == "smpl:SMPL_MALE.npz"
    g = ghost.add_ghost(scene, motion, name="gt", frame_start=1, body=gt_body)
    body = rig.body_of(g)
    assert len(body.data.vertices) == len(data["v_template"]) and body["mmd_body"].startswith("smpl")
    k = 30
    scene.frame_set(1 + k)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = body.evaluated_get(dg).to_mesh()
    got = np.array([v.co[:] for v in ev.vertices])
    body.evaluated_get(dg).to_mesh_clear()
    from model.geom.rotations import matrix_to_axis_angle

    aa = matrix_to_axis_angle(motion.local_rot[k].double()).reshape(1, 66)
    full = torch.cat([aa, torch.zeros(1, 6, dtype=torch.float64)], dim=1)
    betas = torch.from_numpy(np.asarray(motion.betas, dtype=np.float64)[:10]).reshape(1, 10)
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    parents = torch.tensor([-1] + [int(p) for p in data["kintree_table"][0][1:]])
    verts, _j = smplx.lbs.lbs(betas, full, t(data["v_template"]), t(data["shapedirs"]),
                              t(data["posedirs"]).reshape(-1, 207).T, t(data["J_regressor"]), parents,
                              t(data["weights"]))
    want = verts[0].numpy() + motion.trans[k].double().numpy()
    assert np.abs(got - want).max() < 1e-4
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no SMPL"):
        body_mesh.smpl_body(tmp_path / "empty", "male")


def test_panels_draw_without_a_heatmap_and_legend_follows_the_map(scene):
    from mmd_blender import panels
    from model.eval import colormap
    log: list = []
    for panel in (panels.VRMOCAP_PT_main, panels.VRMOCAP_PT_heatmap):
        panel.draw(SimpleNamespace(layout=_Layout(log)), bpy.context)
    assert ("operator", "vrmocap.benchmark") in log and ("operator", "vrmocap.import_ground_truth") in log
    assert any(kind == "label" and t.startswith("No heatmap yet") for kind, t in log)
    scene.vr_mocap.heatmap_colormap = "INFERNO"
    for k in (0, 7):
        want = colormap.apply((k + 0.5) / 8, 0.0, 1.0, "inferno")
        assert np.allclose(getattr(scene.vr_mocap, f"legend_{k}")[:], want, atol=1e-6)
    scene.vr_mocap.legend_3 = (1.0, 0.0, 0.0)  # display only: edits are ignored
    assert np.allclose(scene.vr_mocap.legend_3[:], colormap.apply(3.5 / 8, 0.0, 1.0, "inferno"), atol=1e-6)
    assert panels.legend_labels(0.0, 15.0)[:2] == ("0", "15 cm")
