"""Headless batch conversion: ``blender -b -c mmd_convert INPUTS... -o OUTDIR [options]`` (with bpy as a
Python module: ``python -m mmd_blender.cli INPUTS... -o OUTDIR [options]``).

Each input (tracking file, AMASS .npz, or a folder of them) becomes a fresh scene with the input empties
and a keyed SMPL armature, exported to the chosen formats. A failing file is reported in one line and
skipped; a summary table closes the run (with every path of an input folder that was skipped, and why);
the exit status is non-zero if any file failed. Outputs never replace an input, and replace an existing
file only with ``--overwrite``: otherwise the stem gets Blender's ``.001``, ``.002``, ... (``OutputNamer``).

With ``--gt GT`` (an AMASS .npz or full-body BVH) the ground truth joins the scene as a ghost armature
and the reconstruction is scored against it: the .blend carries both armatures and the error heatmap,
and STEM_metrics.json (the keys of ``python -m model.eval --json``), STEM_errors.csv (per frame,
per joint) and STEM_heatmap.png (the worst frame, Workbench) are written. When the input is the
ground-truth file itself, the tracking is synthesised from it (benchmark mode), exactly as
``python -m model.eval`` does, so both report the same metrics for the same seed and device.

With ``--target-rig FILE.blend [--target-object NAME] [--map MAP.json]`` the result is also retargeted onto
that armature (appended into the scene; the same call as the panel's Retarget button): fbx and bvh exports
are then of that armature with its meshes, the .blend holds both, npz stays SMPL.
"""
from __future__ import annotations

import argparse
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from .model_api import model

EXPORTS = ("blend", "fbx", "bvh", "npz")


@dataclass
class Row:
    """One input's line in the summary."""

    path: Path
    ok: bool = False
    frames: int = 0
    seconds: float = 0.0
    outputs: list[str] = field(default_factory=list)
    error: str = ""
    skipped: bool = False  # a path found but not converted (Row.error says why)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="blender -b -c mmd_convert",
        description="Convert VR recordings (head + 2 controllers) into full-body SMPL animation with MMD.")
    p.add_argument("inputs", nargs="+", help="tracking files (.csv .tsv .jsonl .bvh), AMASS .npz, or folders")
    p.add_argument("-o", "--output", required=True, help="output folder (created if missing)")
    p.add_argument("--export", default="blend", help=f"comma-separated formats from {','.join(EXPORTS)}")
    p.add_argument("--fps", type=float, default=None, help="output frame rate (default: the model's, 60)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda")
    p.add_argument("--steps", type=int, default=None, help="diffusion steps (default: the model's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overlap", type=int, default=None, help="window overlap in frames (default: the model's)")
    p.add_argument("--variation", type=float, default=None, metavar="T",
                   help="sampler noise scale 0..1: 0 one result whatever the seed (the most accurate), 1 the "
                        "trained diffusion's variety (default: the model's)")
    p.add_argument("--weights", default=None, help="weights .safetensors (default: the bundled ones)")
    p.add_argument("--convention", default="auto", help="tracking axes: auto, unity, openxr, blender, blender_xr")
    p.add_argument("--units", default="auto", help="tracking units: auto, m, cm, mm")
    p.add_argument("--time-units", default="auto", help="tracking time: auto, s, ms, us, ns, frames")
    p.add_argument("--offsets", default="auto",
                   help="device -> joint offsets: auto (detected and reported), none, quest, index")
    p.add_argument("--no-mesh", action="store_true", help="armature only, no proxy body mesh")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing output files (default: write NAME.001, NAME.002, ... beside them); "
                        "inputs are never replaced")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    g = p.add_argument_group("ground truth (benchmark)")
    g.add_argument("--gt", default=None, metavar="GT_FILE",
                   help="ground truth (AMASS .npz or full-body .bvh): add it as a ghost, score and render the heatmap; "
                        "give the input itself for benchmark mode")
    g.add_argument("--heatmap-min", type=float, default=0.0, help="error (cm) at the bottom of the colour map")
    g.add_argument("--heatmap-max", type=float, default=15.0, help="error (cm) at the top of the colour map")
    g.add_argument("--colormap", default="viridis", choices=["viridis", "inferno"])
    g.add_argument("--smpl-models", default="", metavar="DIR",
                   help="folder with your licensed SMPL / SMPL-H / SMPL-X .npz model files (needs smplx)")
    g.add_argument("--ghost-wire", action="store_true", help="show the ground truth as wireframe")
    g.add_argument("--ghost-offset", type=float, default=0.0, metavar="M",
                   help="move the ground truth this far along +X (metres) so both bodies are seen apart")
    g.add_argument("--render-size", default="1280x720", help="heatmap PNG size WxH")
    g.add_argument("--no-render", action="store_true", help="no heatmap PNG")
    a = p.add_argument_group("performer, cleanup and rig (defaults: calibrated, feet planted, game-ready rig)")
    a.add_argument("--height", type=float, default=None, metavar="M",
                   help="the performer's standing height in metres (default: from the head's standing height)")
    a.add_argument("--scale", type=float, default=None, help="skeleton scale given outright (1: the SMPL body)")
    a.add_argument("--no-calibrate", action="store_true", help="keep the SMPL male size (no performer scale)")
    a.add_argument("--no-feet", action="store_true", help="no foot contacts / locking / floor")
    a.add_argument("--no-pin", action="store_true", help="do not put head and wrists exactly on the tracking")
    a.add_argument("--smooth", type=float, nargs="?", const=0.03, default=0.0, metavar="SIGMA_S",
                   help="zero-phase Gaussian smoothing (seconds; bare --smooth: the documented 0.03)")
    a.add_argument("--reduce-keys", type=float, nargs="?", const=0.5, default=None, metavar="CM",
                   help="Bezier keys within this many cm of the per-frame animation (bare: 0.5) instead of a key "
                        "per frame")
    a.add_argument("--naming", default="blender", choices=["blender", "smpl"],
                   help="bone names: blender (thigh.L, mirrorable; default) or smpl (left_hip); npz keeps SMPL order")
    a.add_argument("--no-root", action="store_true", help="no root bone (the pelvis carries the motion)")
    a.add_argument("--in-place", action="store_true", help="the root stays at the origin (keeps the turn)")
    r = p.add_argument_group("retarget onto your character")
    r.add_argument("--target-rig", default=None, metavar="FILE.blend",
                   help="a .blend with your character's armature: the result is retargeted onto it (the panel's "
                        "Retarget); fbx/bvh exports are then of that armature")
    r.add_argument("--target-object", default=None, metavar="NAME",
                   help="the armature object in --target-rig (default: its only armature)")
    r.add_argument("--map", default=None, metavar="MAP.json",
                   help="joint mapping {smpl_joint: bone} (default: detected from the names, else the hierarchy)")
    return p


def parse_exports(text: str) -> list[str]:
    fmts = [f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()]
    bad = [f for f in fmts if f not in EXPORTS]
    if bad or not fmts:
        raise model.InputError(f"unknown export format(s) {', '.join(bad) or '(none)'}; choose from {', '.join(EXPORTS)}")
    return list(dict.fromkeys(fmts))


def main(argv: list[str]) -> int:
    """The mmd_convert command; returns the process exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        exports = parse_exports(args.export)
        gt_options = _gt_options(args)
        target_options = _target_options(args)
        if args.variation is not None and not 0.0 <= args.variation <= 1.0:
            raise ValueError(f"--variation must be in 0..1, got {args.variation:g}")
    except SystemExit as ex:  # argparse already printed the message / help
        return int(ex.code or 0)
    except ValueError as ex:
        print(f"mmd_convert: error: {ex}", file=sys.stderr)
        return 2

    from . import deps, pipeline

    try:
        deps.require_torch()
        fps = float(args.fps) if args.fps else pipeline.MODEL_FPS
        if fps <= 0:
            raise model.InputError(f"--fps must be positive, got {args.fps}")
        rec = pipeline.reconstructor(args.weights, args.device)
    except Exception as ex:
        print(f"mmd_convert: error: {pipeline.error_line(ex)}", file=sys.stderr)
        if not pipeline.is_expected_error(ex):
            traceback.print_exception(ex)
        return 1

    tracking_options = {"convention": args.convention, "units": args.units, "time_units": args.time_units,
                        "offsets": args.offsets}
    out_dir = Path(args.output)
    out_dir.mkdir(parents=True, exist_ok=True)
    files, skipped = pipeline.scan_inputs(args.inputs)
    rows: list[Row] = [Row(p, error=why, skipped=True) for p, why in skipped]
    if not files:
        print("mmd_convert: error: no input files found", file=sys.stderr)
        print(summary_table(rows))
        return 1
    _ensure_registered()
    bars = _Bars(enabled=not args.quiet, total=len(files))
    namer = OutputNamer(out_dir, files, exports, gt_options, overwrite=args.overwrite)
    for path in files:
        row = Row(path)
        rows.append(row)
        stem = namer.stem_for(path)
        t0 = time.perf_counter()
        try:
            row.frames, row.outputs = convert_one(path, out_dir, stem, rec, exports=exports, fps=fps,
                                                  steps=args.steps, seed=args.seed, overlap=args.overlap,
                                                  temperature=args.variation,
                                                  mesh=not args.no_mesh, progress=bars.step,
                                                  tracking_options=tracking_options, gt_options=gt_options,
                                                  log=bars.write, target_options=target_options,
                                                  finish=_finish(args), rig_options=_rig_options(args))
            row.ok = True
        except Exception as ex:
            row.error = pipeline.error_line(ex, path)
            bars.write(f"error: {row.error}")
            if not pipeline.is_expected_error(ex):
                traceback.print_exception(ex)
        row.seconds = time.perf_counter() - t0
        bars.file_done()
    bars.close()
    print(summary_table(rows))
    return 0 if all(r.ok or r.skipped for r in rows) else 1


def _ensure_registered() -> None:
    """The add-on's scene properties (scene.vr_mocap, used by --gt) exist without ``blender -c``: register it here
    when nobody has (``python -m mmd_blender.cli``, or ``cli.main`` called from a script)."""
    import bpy

    if not hasattr(bpy.types.Scene, "vr_mocap"):
        from . import register

        register()


class OutputNamer:
    """Output stems that never replace an input and, without ``overwrite``, never replace an existing file:
    STEM, then STEM.001, STEM.002, ... (as Blender names copies) until every output of the input is free.
    Files written earlier in the run are never replaced either (two inputs with the same stem)."""

    def __init__(self, out_dir: Path, inputs: list[Path], exports: list[str], gt_options: dict | None,
                 overwrite: bool = False) -> None:
        self.out_dir, self.exports, self.gt, self.overwrite = out_dir, exports, gt_options, overwrite
        self.protected = {self._key(p) for p in inputs}
        if gt_options is not None:
            self.protected.add(self._key(gt_options["path"]))
        self.written: set[str] = set()

    @staticmethod
    def _key(p: Path) -> str:
        try:
            return str(Path(p).resolve())
        except OSError:
            return str(Path(p).absolute())

    def names(self, stem: str) -> list[Path]:
        out = [self.out_dir / f"{stem}.{fmt}" for fmt in self.exports]
        if self.gt is not None:
            out += [self.out_dir / f"{stem}_metrics.json", self.out_dir / f"{stem}_errors.csv"]
            if self.gt.get("render"):
                out.append(self.out_dir / f"{stem}_heatmap.png")
        return out

    def _free(self, p: Path) -> bool:
        key = self._key(p)
        if key in self.protected or key in self.written:
            return False
        return self.overwrite or not (p.exists() or p.is_symlink())

    def stem_for(self, path: Path) -> str:
        base = path.stem
        for k in range(10_000):
            stem = base if k == 0 else f"{base}.{k:03d}"
            names = self.names(stem)
            if all(self._free(p) for p in names):
                self.written.update(self._key(p) for p in names)
                return stem
        raise model.InputError(f"no free output name for {path.name} in {self.out_dir} (tried {base}.001 to .9999)")


def _gt_options(args: argparse.Namespace) -> dict | None:
    """The --gt group as a dict (None without --gt); ValueError for bad values."""
    if args.gt is None:
        return None
    if len(args.inputs) != 1 or Path(args.inputs[0]).is_dir():
        raise model.InputError("--gt compares one input with its ground truth; give exactly one input file")
    if not args.heatmap_max > args.heatmap_min:
        raise model.InputError(f"--heatmap-max ({args.heatmap_max}) must be above --heatmap-min ({args.heatmap_min})")
    try:
        w, h = (int(v) for v in args.render_size.lower().split("x"))
    except ValueError:
        raise model.InputError(f"--render-size must be WxH, got {args.render_size!r}") from None
    return {"path": Path(args.gt), "min": args.heatmap_min, "max": args.heatmap_max, "colormap": args.colormap,
            "smpl_models": args.smpl_models, "wire": args.ghost_wire, "offset": args.ghost_offset,
            "size": (w, h), "render": not args.no_render}


def _target_options(args: argparse.Namespace) -> dict | None:
    """--target-rig / --target-object / --map as a dict (None without --target-rig); InputError for bad ones."""
    if args.target_rig is None and args.target_object is None and args.map is None:
        return None
    from . import retarget

    return retarget.cli_options(args.target_rig, args.target_object, args.map)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and a.samefile(b))
    except OSError:
        return False


def convert_one(path: Path, out_dir: Path, stem: str, rec, *, exports: list[str], fps: float,
                steps: int | None, seed: int, overlap: int | None, temperature: float | None = None,
                mesh: bool = True,
                progress: Callable[[int, int], None] | None = None,
                tracking_options: dict[str, str] | None = None,
                gt_options: dict | None = None,
                log: Callable[[str], None] | None = None,
                target_options: dict | None = None, finish=None,
                rig_options: dict | None = None) -> tuple[int, list[str]]:
    """One input -> a fresh scene -> exported files; returns (output frames, written paths).

    ``log`` (default: stderr) gets what the loader detected and every loader warning, one line each;
    ``finish`` (pipeline.Finish: performer scale, cleanup, smoothing) and ``rig_options`` (naming, root,
    in_place, reduce_tol) shape the result; the raw result is kept in the .blend as the action "NAME raw"."""
    import bpy

    from . import pipeline, rig, takes

    gt_motion = None
    same = gt_options is not None and _same_file(path, gt_options["path"])
    if gt_options is not None and not same:
        gt_motion = _load_ground_truth(gt_options["path"])  # first: a bad ground truth fails before any work
    if gt_options is not None and (same or path.suffix.lower() == ".npz"):
        take = pipeline.load_motion_take(path)  # benchmark mode: the protocol input from the ground truth
        if same:
            gt_motion = take.ground_truth
    else:
        take = pipeline.load_any_take(path, **(tracking_options or {}))
    log = log or (lambda text: print(text, file=sys.stderr))
    if pipeline.detection_line(take):
        log(f"detected: {pipeline.detection_line(take)}")
    for w in take.warnings:
        log(f"warning: {path.name}: {w}")
    if same:  # benchmark mode scores the model itself, as python -m model.eval does: no calibration, no cleanup
        finish = pipeline.Finish(calibrate=False, feet=False, pin=False)
    result, raw, cal, report = pipeline.run_take(take, rec, finish or pipeline.Finish(), steps=steps, seed=seed,
                                                 overlap=overlap, temperature=temperature, progress=progress)
    for line in pipeline.finish_lines(take, result, cal, report):
        log(f"{line}" if line.startswith("warning:") else f"cleanup: {path.name}: {line}")
    scene = _fresh_scene(fps)
    coll = takes.add_take(scene, take, frame_start=scene.frame_start)
    written = []
    ro = dict(rig_options or {})
    in_place, reduce_tol = ro.pop("in_place", False), ro.pop("reduce_tol", None)
    if gt_options is None:
        obj, _action = rig.add_result(scene, result, name=stem, frame_start=scene.frame_start, proxy_mesh=mesh,
                                      raw=raw if raw is not result else None, rig_options=ro, in_place=in_place,
                                      reduce_tol=reduce_tol,
                                      raw_action=bool(reduce_tol) or bool(finish and finish.smooth_s > 0))
    else:
        obj, png_frame, extra = _compare(scene, coll, result, gt_motion, stem, out_dir, gt_options, mesh)
        written += extra
    retargeted = None
    if target_options is not None:  # the panel's Retarget onto the character from --target-rig
        from . import retarget

        retargeted = retarget.cli_retarget(scene, obj, target_options, name=stem)
    out_frames = int(scene.frame_end - scene.frame_start + 1)
    for fmt in exports:
        target = out_dir / f"{stem}.{fmt}"
        if target.resolve() == path.resolve():
            raise model.InputError(f"exporting {fmt} into {out_dir} would overwrite the input; choose another -o")
        if fmt == "blend":
            bpy.ops.wm.save_as_mainfile(filepath=str(target), copy=True, check_existing=False)
        elif fmt == "fbx" and retargeted is not None:
            retarget.export_fbx(target, retargeted.target)
        elif fmt == "fbx":
            _export_fbx(target, obj)
        elif fmt == "bvh" and retargeted is not None:
            retarget.export_bvh(target, retargeted.target, scene, scene.frame_start, scene.frame_end)
        elif fmt == "bvh":
            _export_bvh(target, pipeline.resample_result(result, fps))
        elif fmt == "npz":
            _export_npz(target, pipeline.resample_result(result, fps))
        written.append(str(target))
    if gt_options is not None and gt_options["render"]:
        from . import heatmap

        w, h = gt_options["size"]
        written.append(str(heatmap.render_png(scene, out_dir / f"{stem}_heatmap.png", png_frame, w, h)))
    return out_frames, written


def _load_ground_truth(path: Path):
    """The --gt file as a Motion; its problems are reported as the ground truth's, not the input's."""
    from . import pipeline

    try:
        return pipeline.load_ground_truth(path)
    except Exception as ex:
        if not pipeline.is_expected_error(ex):
            raise
        err = model.InputError(f"ground truth: {model.one_line(ex)}")
        err.path = str(path)  # the file at fault: error_line adds no input name
        raise err from None


def _compare(scene, take_coll, result, gt_motion, stem: str, out_dir: Path, opts: dict, mesh: bool):
    """Ghost + heatmap + metrics JSON + errors CSV (+ the render set-up); returns (armature, worst frame, files)."""
    import json

    import numpy as np

    from . import heatmap

    s = scene.vr_mocap
    s.heatmap_min, s.heatmap_max, s.heatmap_colormap = opts["min"], opts["max"], opts["colormap"].upper()
    s.ghost_wire = opts["wire"]
    recon, gt, evaluation = heatmap.setup_comparison(
        scene, result, gt_motion, name=stem, frame_start=scene.frame_start, smpl_folder=opts["smpl_models"],
        proxy_mesh=mesh, wire=opts["wire"], take_collection=take_coll)
    for w in evaluation.warnings:
        print(f"warning: {stem}: {w}", file=sys.stderr)
    if opts["offset"]:
        gt.location.x += opts["offset"]
    files = []
    metrics_path = out_dir / f"{stem}_metrics.json"
    metrics_path.write_text(json.dumps(heatmap.metrics_of(recon), indent=2) + "\n")
    files.append(str(metrics_path))
    files.append(str(heatmap.export_csv(recon, scene, out_dir / f"{stem}_errors.csv")))
    summary = heatmap.summary_of(recon)
    frame = heatmap.scene_frame(recon, scene, int(summary["worst_frame"]))
    scene.frame_set(frame)
    if opts["render"]:
        points = [np.array(o.matrix_world @ pb.head) for o in (gt, recon) for pb in heatmap.ordered_bones(o)]
        heatmap.stage_render(scene, np.array(points))
    return recon, frame, files


def _fresh_scene(fps: float):
    """An empty file whose scene runs at fps (integer rates exactly, others through fps_base)."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    whole = max(1, round(fps))
    scene.render.fps = whole
    scene.render.fps_base = whole / fps
    scene.frame_start = scene.frame_current = scene.frame_end = 1
    return scene


def _ensure_addon(module: str) -> None:
    import addon_utils

    if not addon_utils.check(module)[1]:
        addon_utils.enable(module, default_set=False, handle_error=None)


def _export_fbx(target: Path, obj) -> None:
    import bpy

    _ensure_addon("io_scene_fbx")
    bpy.ops.export_scene.fbx(filepath=str(target), object_types={"ARMATURE", "MESH"}, bake_anim=True,
                             add_leaf_bones=False, bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False,
                             axis_forward="-Z", axis_up="Y")


def _export_bvh(target: Path, result) -> None:
    from . import pipeline

    pipeline.export_bvh(target, result)


def _export_npz(target: Path, motion) -> None:
    from . import pipeline

    pipeline.export_amass(target, motion)


def _finish(args: argparse.Namespace):
    """The cleanup options from the command line (pipeline.Finish)."""
    from . import pipeline

    return pipeline.Finish(calibrate=not args.no_calibrate, height=args.height, scale=args.scale,
                           feet=not args.no_feet, pin=not args.no_pin, smooth_s=float(args.smooth or 0.0))


def _rig_options(args: argparse.Namespace) -> dict:
    """create_armature / write_motion options from the command line."""
    return {"naming": args.naming, "root": not args.no_root, "lift": True, "in_place": bool(args.in_place),
            "reduce_tol": None if args.reduce_keys is None else float(args.reduce_keys) / 100.0}


def summary_table(rows: list[Row]) -> str:
    """A plain-text table: one line per input, then the totals."""
    head = ("file", "status", "frames", "time", "result")
    lines = [head]
    for r in rows:
        status = "ok" if r.ok else ("skipped" if r.skipped else "FAILED")
        lines.append((r.path.name, status, str(r.frames) if r.ok else "-", f"{r.seconds:.1f}s" if not r.skipped else "-",
                      ", ".join(Path(o).name for o in r.outputs) if r.ok else r.error))
    widths = [max(len(line[i]) for line in lines) for i in range(4)]
    out = []
    for i, line in enumerate(lines):
        out.append("  ".join(line[c].ljust(widths[c]) for c in range(4)) + "  " + line[4])
        if i == 0:
            out.append("-" * (sum(widths) + 8 + len(head[4])))
    ok = sum(r.ok for r in rows)
    failed = sum(not r.ok and not r.skipped for r in rows)
    out.append(f"{ok} converted, {failed} failed")
    return "\n".join(out)


class _Bars:
    """tqdm progress (files, and diffusion steps of the current file); plain prints without tqdm."""

    def __init__(self, enabled: bool, total: int) -> None:
        self._tqdm = None
        self._files = None
        self._steps = None
        if enabled:
            try:
                from tqdm import tqdm
                self._tqdm = tqdm
                self._files = tqdm(total=total, desc="files", unit="file", position=0, file=sys.stderr)
            except ImportError:
                pass

    def step(self, done: int, total: int) -> None:
        if self._tqdm is None:
            return
        if self._steps is None:
            self._steps = self._tqdm(total=total, desc="steps", unit="step", position=1, leave=False,
                                     file=sys.stderr)
        self._steps.total = total
        self._steps.n = done
        self._steps.refresh()

    def file_done(self) -> None:
        if self._steps is not None:
            self._steps.close()
            self._steps = None
        if self._files is not None:
            self._files.update(1)

    def write(self, text: str) -> None:
        if self._tqdm is not None:
            self._tqdm.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr)

    def close(self) -> None:
        if self._files is not None:
            self._files.close()


def _run_as_module() -> int:
    """``python -m mmd_blender.cli ARGS`` with Blender as a Python module (no ``blender -c`` there)."""
    import bpy

    import mmd_blender

    if not hasattr(bpy.types.Scene, "vr_mocap"):
        mmd_blender.register()
    return main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(_run_as_module())
