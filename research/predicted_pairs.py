"""Render training pairs for the blendshape model from our landmark model's outputs (``models.blendshapes.predicted``).

    python research/predicted_pairs.py --out runs/pred_pairs [--shards 8] [--n 500] [--first 0]

Even shards the plain look, odd ones the realism factors that keep the framing; each shard its own seed
(``PRED_SEED_OFFSET`` + index). Then ``blendbench train --set init=<weights> --set pred_dir=runs/pred_pairs --set
p_pred=0.5 ...``.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--first", type=int, default=0)
    a = ap.parse_args()
    import torch

    from models.blendshapes.predicted import real_look, write_shard
    torch.set_num_threads(2)
    for k in range(a.first, a.first + a.shards):
        t0 = time.time()
        path = write_shard(a.out, k, a.n, look=real_look() if k % 2 else None)
        print(f"{path}: {a.n} pairs in {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
