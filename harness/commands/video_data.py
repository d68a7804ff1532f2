"""blendbench video-data: synthetic 30 FPS sequences with the truth of every frame, as npz + mp4 (or frames)."""
from __future__ import annotations

from pathlib import Path


def register(sub):
    from models.face.sequences import KINDS
    p = sub.add_parser("video-data", help="Synthetic 30 FPS sequences with per-frame truth: npz + mp4 (or frames).",
                       description="Seeded sequences of held-out identities (models/face/sequences.py): "
                                   f"{', '.join(KINDS)}. Writes <out>/<name>.npz (per-frame coeffs, "
                                   "geometry_coeffs, rotation, translation, identity, landmarks478 / landmarks146 in "
                                   "frame pixels, inside = fraction of landmarks in the frame, fps, camera, "
                                   "rest_offset) and the rendered frames as <out>/<name>.mp4 (or a folder of PNGs).")
    p.add_argument("--kinds", default="still,mouth_step,turn_step,leave", help="comma-separated sequence kinds")
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--split", choices=("val", "test"), default="test", help="seed range (default: test)")
    p.add_argument("--rest-offset", action="store_true", help="give each identity a resting offset (calibration)")
    p.add_argument("--frames", action="store_true", help="write a folder of PNG frames instead of an mp4")
    p.add_argument("--no-video", action="store_true", help="truth only (no rendering)")
    p.add_argument("--out", type=Path, required=True, help="output folder")


def run(args) -> int:
    import numpy as np

    from harness.progress import Steps
    from models.errors import BadInput
    from models.face.sequences import KINDS, make_sequence
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise BadInput(f"--kinds {args.kinds!r}: unknown kind {bad[0] if bad else '(none)'}; known: {', '.join(KINDS)}")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise BadInput(f"--seeds {args.seeds!r}: expected comma-separated integers") from None
    if not seeds or min(seeds) < 0:
        raise BadInput(f"--seeds {args.seeds!r}: need non-negative integers")
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(k, s) for k in kinds for s in seeds]
    with Steps(not args.no_video, len(jobs), "video-data") as step:
        for kind, seed in jobs:
            seq = make_sequence(kind, seed, args.split, rest_offset=args.rest_offset or None)
            np.savez_compressed(args.out / f"{seq.name}.npz", **seq.to_npz_dict())
            where = f"{seq.name}.npz"
            if not args.no_video:
                from models.landmarks.video import render_sequence, write_frames_dir, write_mp4
                step(f"rendering {seq.name}")
                frames = render_sequence(seq)
                if args.frames:
                    write_frames_dir(frames, args.out / seq.name)
                    where += f" + {seq.name}/ ({len(frames)} PNG)"
                else:
                    write_mp4(frames, args.out / f"{seq.name}.mp4", seq.fps)
                    where += f" + {seq.name}.mp4"
            print(f"{args.out}/{where}: {len(seq)} frames at {seq.fps:g} FPS, {seq.camera.size}x{seq.camera.size}")
    return 0
