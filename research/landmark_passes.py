"""A landmark checkpoint on held-out renders, one pass vs two: box crops (one pass; two passes, the second on the
tracked crop the first defines, as `blendbench run` does) and tracked crops (what the harness scores).

    python research/landmark_passes.py runs/landmarks_step14055.ckpt [--n 200] [--seed 0]

Prints the 146-subset MNE (lips / eyes / avg, %) of each; no file is written.
"""
import argparse

import torch

from models.landmarks.task import predict, score_passes
from models.registry import load_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", nargs="?", help="training checkpoint or shipped weights (default: shipped)")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model("landmarks", a.checkpoint)
    r = score_passes(lambda x: predict(model, x), a.n, a.seed, False)
    rows = {"box crop, one pass": r["box_one_pass"], "box crop, two passes": r["box_two_passes"],
            "tracked crop": r["tracked"]}
    print(f"{a.checkpoint or 'shipped weights'}: {a.n} clean held-out renders, seed {a.seed} (MNE %, lips / eyes / avg)")
    for k, v in rows.items():
        print(f"  {k:<22} {v['lips']:.2f} / {v['eyes']:.2f} / {v['avg']:.2f}")


if __name__ == "__main__":
    main()
