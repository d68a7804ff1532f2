"""Mirror averaging on held-out renders: each landmark pass as one pass on the crop, and as the mean of the crop's
and its mirror image's landmarks (``models.landmarks.mirror``, what ``blendbench run`` does on a picture).

    python research/mirror_average.py [--split val|test] [--n 200] [--n-looks 64] [--weights W]
                                     [--out reports/mirror_average_<split>]

Rows (146-subset MNE, lips / eyes / avg %): the card's sets (``models.landmarks.task.score_passes``: tracked crops
and box crops with two passes, clean and with the camera artefacts + crop jitter; ``--n`` renders each) and the
three sets the landmark fine-tunes were chosen on (``research/landmark_interpolate.py`` ``val_sets``: plain, all
realism factors, wide poses; ``--n-looks`` each). The choice to make mirror averaging the picture default was made
on ``--split val``; ``--split test`` gives the figures quoted for it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--n", type=int, default=200, help="renders per card set")
    ap.add_argument("--n-looks", type=int, default=64, help="renders per look set")
    ap.add_argument("--weights", help="landmark weights (default: shipped)")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from landmark_interpolate import val_sets

    from models.landmarks.mirror import mirror_average
    from models.landmarks.task import predict, score, score_passes
    from models.registry import EvalSet, load_model
    torch.set_num_threads(2)
    model = load_model("landmarks", a.weights)
    ways = {"one pass": lambda x: predict(model, x),
            "mirror averaged": lambda x: mirror_average(lambda b: predict(model, b), x)}
    rows = []

    def add(name: str, results: dict) -> None:
        rows.append({"set": name, **results})
        print(f"{name:<52} " + "   ".join(f"{k} {v['avg']:.2f}" for k, v in results.items()), flush=True)

    t0 = time.time()
    for noisy in (False, True):
        how = "camera artefacts + crop jitter" if noisy else "clean"
        got = {k: score_passes(run, a.n, 0, noisy, split=a.split) for k, run in ways.items()}
        add(f"tracked crops, {how}", {k: g["tracked"] for k, g in got.items()})
        add(f"box crops, {how}, two passes (blendbench run)", {k: g["box_two_passes"] for k, g in got.items()})
    for name, (imgs, lms) in val_sets(a.n_looks, a.split).items():
        es = EvalSet(inputs={"image": imgs}, extra={"landmarks": lms})
        add(f"{name}, tracked crops (n = {a.n_looks})", {k: score({"landmarks": run(imgs)}, es) for k, run in ways.items()})
    out = a.out or Path(f"reports/mirror_average_{a.split}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"split": a.split, "n": a.n, "n_looks": a.n_looks,
                                                    "weights": a.weights or "shipped", "rows": rows,
                                                    "seconds": round(time.time() - t0, 1)}, indent=1))
    f = lambda d: f"{d['lips']:.2f} / {d['eyes']:.2f} / {d['avg']:.2f}"  # noqa: E731
    lines = [f"Mirror averaging, {a.split} split, {a.weights or 'shipped weights'} (146-subset MNE %, lips / eyes / avg; "
             f"`python research/mirror_average.py --split {a.split}`)", "",
             "| set | one pass per crop | mirror averaged | change (avg) |", "|---|---:|---:|---:|"]
    lines += [f"| {r['set']} | {f(r['one pass'])} | {f(r['mirror averaged'])} | "
              f"{r['mirror averaged']['avg'] - r['one pass']['avg']:+.2f} |" for r in rows]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
