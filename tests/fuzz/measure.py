"""Memory and time of the readers on big inputs, each in a fresh process (the README's reliability figures).

    python tests/fuzz/measure.py junk --mb 200      # random bytes named .csv/.jsonl/.bvh/.npz: time to the error
    python tests/fuzz/measure.py csv --mb 70        # a valid wide CSV (90 Hz, 6 decimals): load_tracking

Peak memory is the process's peak RSS minus its peak after the imports (``VmHWM`` in /proc/self/status;
the whole process's peak is printed too), so the file's bytes in the OS page cache do not count; wall time is the
load call alone.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

_CHILD = r"""
import json, sys, time


def hwm():  # peak RSS of this process image in MB (VmHWM starts afresh at exec, unlike ru_maxrss)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
sys.path.insert(0, ROOT)
from model.errors import is_input_error
from model.mocap.io import load_motion
from model.tracking.recording import load_tracking
path, kind = sys.argv[1], sys.argv[2]
import numpy
if kind == "motion":
    import torch, model.mocap.amass, model.mocap.retarget  # imported before the baseline
base = hwm()
t0 = time.perf_counter()
try:
    r = load_motion(path) if kind == "motion" else load_tracking(path)
    out = {"ok": True, "frames": int(r.num_frames), "warnings": len(r.warnings)}
except Exception as ex:
    if not is_input_error(ex):
        raise
    out = {"ok": False, "error": str(ex)[:200]}
out["seconds"] = time.perf_counter() - t0
out["peak_mb"] = hwm() - base
out["process_peak_mb"] = hwm()
print(json.dumps(out))
""".replace("ROOT", repr(str(ROOT)))


def run(path: Path, kind: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(path), kind], capture_output=True, text=True,
                          timeout=1800, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    if proc.returncode:
        raise SystemExit(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def write_csv(path: Path, mb: float, rate: float = 90.0) -> int:
    """A valid wide CSV of about ``mb`` MB: a person swaying, walking slowly, 6 decimals (a logger's precision)."""
    import numpy as np

    row_bytes = 210
    n = int(mb * 1e6 / row_bytes)
    cols = ["time"] + [f"{d}_{q}_{c}" for d in ("head", "left", "right") for q, cs in (("pos", "xyz"), ("rot", "xyzw"))
                       for c in cs]
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for a in range(0, n, 100_000):
            t = np.arange(a, min(n, a + 100_000)) / rate
            block = [t]
            for x, y in ((0.0, 1.6), (-0.3, 1.1), (0.3, 1.1)):
                block += [x + 0.05 * np.sin(3 * t), y + 0.02 * np.sin(5 * t), -0.4 * (y < 1.5) + 0.3 * np.sin(0.05 * t)]
                half = 0.2 * np.sin(2 * t + x)
                block += [0 * t, np.sin(half), 0 * t, np.cos(half)]
            np.savetxt(f, np.stack(block, 1), fmt="%.6f", delimiter=",")
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["junk", "csv"])
    ap.add_argument("--mb", type=float, default=200.0)
    args = ap.parse_args(argv)
    import numpy as np

    with tempfile.TemporaryDirectory() as d:
        if args.what == "junk":
            data = np.random.default_rng(0).integers(0, 256, int(args.mb * 1e6), dtype=np.uint8).tobytes()
            rng = np.random.default_rng(1)
            alphabet = np.frombuffer(b"abcdefghijklmnopqrstuvwxyz0123456789 ,.;:-+[]{}\"\n", dtype=np.uint8)
            text = alphabet[rng.integers(0, len(alphabet), int(args.mb * 1e6))].tobytes()
            cases = [("random bytes", data, ".csv", "tracking"), ("random bytes", data, ".jsonl", "tracking"),
                     ("random bytes", data, ".bvh", "tracking"), ("random bytes", data, ".npz", "motion"),
                     ("random bytes", data, ".bvh", "motion"), ("random text", text, ".csv", "tracking"),
                     ("random text", text, ".jsonl", "tracking"), ("random text", text, ".bvh", "tracking"),
                     ('"[" + random text', b"[" + text, ".json", "tracking"),
                     ("a valid CSV header + random text", b"time,head_pos_x,head_pos_y,head_pos_z,head_rot_x,"
                      b"head_rot_y,head_rot_z,head_rot_w,left_pos_x,left_pos_y,left_pos_z,left_rot_x,left_rot_y,"
                      b"left_rot_z,left_rot_w,right_pos_x,right_pos_y,right_pos_z,right_rot_x,right_rot_y,"
                      b"right_rot_z,right_rot_w\n" + text, ".csv", "tracking")]
            for what, blob, suffix, kind in cases:
                p = Path(d) / f"junk{suffix}"
                p.write_bytes(blob)
                r = run(p, kind)
                msg = r.get("error", "loaded?!").replace(str(p), p.name)
                print(f"{args.mb:g} MB {what} as {suffix} ({kind}): {r['seconds']:.3f} s, peak +{r['peak_mb']:.0f} MB "
                      f"(process {r['process_peak_mb']:.0f} MB): {msg[:100]}")
        else:
            p = Path(d) / "big.csv"
            n = write_csv(p, args.mb)
            size = p.stat().st_size / 1e6
            r = run(p, "tracking")
            print(f"valid CSV {size:.1f} MB ({n:,} rows at 90 Hz): load_tracking {r['seconds']:.1f} s, peak "
                  f"+{r['peak_mb']:.0f} MB = {r['peak_mb'] / size:.2f}x the file, {r.get('frames')} frames at 60 fps, "
                  f"{r.get('warnings')} warnings {r.get('error', '')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
