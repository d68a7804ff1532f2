"""Smiles that show the teeth, on renders: does the landmark model open the lips as far as they are open?

    python research/teeth_smiles.py [--weights W.pt] [--n 64]

The VALIDATION split's seeds, tracked crops, clean: the plain set as the card draws it, and the same faces with
the prior's mouth overridden by a smile that bares the teeth (``BlendshapePrior.teeth_smile``), which the prior's
random mix of 1-4 mouth shapes rarely draws (training shards get them with ``--set p_teeth=...``). Prints the
MNE (lips / eyes / avg) and the median inner lips' gap (points 13-14, % IOD), true and predicted. Why: on the astronaut photo MediaPipe reads an open smile (gap 12-16 % IOD) where ours reads the lips
nearly closed (1-4 %; ``research/photo_regions.py``).
"""
from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", help="landmark weights (default: shipped)")
    ap.add_argument("--n", type=int, default=64)
    a = ap.parse_args()
    import torch

    from models.landmarks.task import VAL_SEED_OFFSET, predict, render_set, score
    from models.landmarks.train import shard_engine
    from models.registry import EvalSet, load_model
    torch.set_num_threads(2)
    smile = shard_engine(p_teeth=1.0)
    model = load_model("landmarks", a.weights)
    for name, engine in (("plain", None), ("teeth-baring smile", smile)):
        imgs, lms = render_set(a.n, VAL_SEED_OFFSET, augment=False, tracked=True, engine=engine)
        pred = predict(model, imgs)
        r = score({"landmarks": pred}, EvalSet(inputs={"image": imgs}, extra={"landmarks": lms}))
        iod = np.linalg.norm(lms[:, 263, :2] - lms[:, 33, :2], axis=1)
        gap = lambda p: float(np.median(np.linalg.norm(p[:, 13, :2] - p[:, 14, :2], axis=1) / iod * 100))  # noqa: E731
        print(f"{name}: MNE lips {r['lips']:.2f} eyes {r['eyes']:.2f} avg {r['avg']:.2f} %; inner lips' gap, "
              f"median % IOD: true {gap(lms):.1f}, predicted {gap(pred):.1f}")


if __name__ == "__main__":
    main()
