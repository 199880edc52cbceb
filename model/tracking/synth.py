"""Make the bundled sample VR recording from a full-body mocap take.

    python -m model.tracking.synth TAKE.bvh -o assets/sample_vr_recording.csv

The take is retargeted to SMPL, its head and wrist joints are turned back into what a Meta Quest
would have logged (the `quest` device offsets undone), written in Unity's convention (Y-up,
left-handed) at the headset's 72 Hz: the kind of file an animator brings in.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..body import skeleton
from ..mocap.io import load_motion
from .recording import write_device_recording


def motion_transforms(motion, scale: float = 1.0) -> np.ndarray:
    """(N, 3, 4, 4) head / left wrist / right wrist world transforms of a Motion, positions times ``scale``."""
    pos, rot = motion.global_joints()
    pos = pos * scale
    idx = list(skeleton.SPARSE_JOINTS)
    m = np.tile(np.eye(4), (motion.num_frames, 3, 1, 1))
    m[:, :, :3, :3] = rot[:, idx].double().numpy()
    m[:, :, :3, 3] = pos[:, idx].double().numpy()
    return m


def joint_transforms(path: str | Path, scale: float = 1.0) -> np.ndarray:
    """(N, 3, 4, 4) head / left wrist / right wrist world transforms at 60 fps; ``scale`` makes the
    performer that much taller or shorter (the SMPL skeleton and the whole take scaled about the origin,
    which is on the floor: the ground truth is then ``Motion(local_rot, scale * trans, scale=scale)``)."""
    return motion_transforms(load_motion(path, fps=60.0), scale)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("take", help="full-body BVH (or AMASS npz)")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--rate", type=float, default=72.0, help="device sample rate in Hz")
    ap.add_argument("--convention", default="unity")
    ap.add_argument("--offsets", default="quest")
    ap.add_argument("--scale", type=float, default=1.0, help="performer size relative to the take (0.88: shorter)")
    args = ap.parse_args(argv)
    m = joint_transforms(args.take, args.scale)
    write_device_recording(m[:, 0], m[:, 1], m[:, 2], args.out, "csv", convention=args.convention,
                           rate_hz=args.rate, offsets=args.offsets, metadata=False)
    print(f"wrote {args.out} ({len(m)} frames at 60 fps -> {args.rate:g} Hz, {args.convention}, {args.offsets} offsets)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
