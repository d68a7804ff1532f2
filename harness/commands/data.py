"""blendbench data: write a synthetic dataset, or benchmark the data engine."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from models.atomic import atomic_open


def register(sub):
    p = sub.add_parser("data", help="Generate a synthetic landmark/blendshape dataset or benchmark the data engine.",
                       description="Sample identities and blendshape coefficients from the prior, pose and project "
                                   "the ICT head, and write the landmarks (146 subset and all 478), coefficients "
                                   "(MediaPipe order), rotation, translation, identity and camera to an .npz.")
    p.add_argument("--n", type=int, default=10000, help="number of samples (default 10000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed -> identical data)")
    p.add_argument("--out", type=Path, help="output .npz path")
    p.add_argument("--bench", action="store_true",
                   help="generate the 146-landmark pairs without writing them; last line 'pairs/s: N'")
    p.add_argument("--batch", type=int, default=20000, help="samples per generated batch (default 20000)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def run(args) -> int:
    import torch

    from models.face.data_engine import DataEngine
    from models.errors import BadInput

    if args.n <= 0:
        raise BadInput(f"--n must be positive, got {args.n}")
    if not args.bench and args.out is None:
        raise BadInput("give --out FILE.npz (or --bench)")
    torch.set_num_threads(args.threads)
    eng = DataEngine()
    g = torch.Generator().manual_seed(args.seed)
    if args.bench:
        eng.sample(min(args.batch, 1000), torch.Generator().manual_seed(args.seed))  # warm-up
        t0, done = time.perf_counter(), 0
        while done < args.n:
            done += len(eng.sample(min(args.batch, args.n - done), g))
        dt = time.perf_counter() - t0
        print(f"{done} pairs in {dt:.2f} s on {args.threads} threads")
        print(f"pairs/s: {done / dt:.0f}")
        return 0
    t0 = time.perf_counter()
    parts = []
    for s in range(0, args.n, args.batch):
        parts.append(eng.sample(min(args.batch, args.n - s), g, full=True).to_numpy(eng.cfg.camera))
    data = {k: (np.concatenate([p[k] for p in parts]) if k != "camera" else parts[0][k]) for k in parts[0]}
    gen_s = time.perf_counter() - t0
    out = {"landmarks146": data["landmarks146"], "landmarks478": data["landmarks478"], "coeffs": data["coeffs"],
           "rotation": data["rotation"], "translation": data["translation"], "identity": data["identity"],
           "camera": data["camera"], "seed": np.int64(args.seed)}
    with atomic_open(args.out) as f:
        np.savez_compressed(f, **out)
    print(f"wrote {args.out}: {args.n} samples ({args.out.stat().st_size / 1e6:.1f} MB); "
          f"generated at {args.n / gen_s:.0f} samples/s (with all 478 landmarks)")
    return 0
