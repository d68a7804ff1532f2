"""A landmark checkpoint on held-out renders, one pass vs two: box crops (one pass; two passes, the second on the
tracked crop the first defines, as `blendbench run` does) and tracked crops (what the harness scores).

    python scripts/landmark_passes.py runs/landmarks_step14055.ckpt [--n 200] [--seed 0]

Prints the 146-subset MNE (lips / eyes / avg, %) of each; no file is written.
"""
import argparse

import torch

from models.landmark_task import make_eval_set, predict, score
from models.registry import load_model
from models.tracking import two_pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", nargs="?", help="training checkpoint or shipped weights (default: shipped)")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model("landmarks", a.checkpoint)
    run = lambda x: predict(model, x)  # noqa: E731
    box = make_eval_set(a.n, a.seed, False, tracked=False)
    second, first = two_pass(run, box.inputs["image"])
    tracked = make_eval_set(a.n, a.seed, False)
    rows = {"box crop, one pass": score({"landmarks": first}, box),
            "box crop, two passes": score({"landmarks": second}, box),
            "tracked crop": score({"landmarks": run(tracked.inputs["image"])}, tracked)}
    print(f"{a.checkpoint or 'shipped weights'}: {a.n} clean held-out renders, seed {a.seed} (MNE %, lips / eyes / avg)")
    for k, v in rows.items():
        print(f"  {k:<22} {v['lips']:.2f} / {v['eyes']:.2f} / {v['avg']:.2f}")


if __name__ == "__main__":
    main()
