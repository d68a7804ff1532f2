"""How far the detector's AP moves for output errors of an int8 file's size: the resolution of its accuracy rows.

    python research/detector_ap_resolution.py [--n 256] [--seed 0] [--trials 200] [--out reports/detector_ap_resolution]

The nightly scores the detector by 100 x (1 - AP@0.5) on the held-out composed renders (``--n`` clean and ``--n``
noisy, the harness's sets, seed 0); an int8 file differs from fp32 in its raw outputs by a p99 of 0.18-0.42
(box offsets and logits, run 20261218T143851Z-fe4d). Here the torch fp32 outputs get Gaussian errors of that
size (sigma = p99 / 2.576, independent per output) ``--trials`` times, and the AP of each is compared with the
unperturbed one: the spread is what two equally good builds can differ by on these images. The regression
check's floor for the detector (``models/detector/task.py`` ``ACCURACY_RESOLUTION``) is read off this table.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

P99 = (0.1, 0.2, 0.3, 0.42)          # raw-output error p99s: the int8 rows' 0.18-0.42


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("reports/detector_ap_resolution"))
    a = ap.parse_args()
    import torch

    from models.detector.task import predict, score
    from models.registry import get_model, load_model
    torch.set_num_threads(2)
    spec, model = get_model("detector"), load_model("detector")
    rng = np.random.default_rng(0)
    rows = []
    for noisy in (False, True):
        es = spec.eval_set(a.n, a.seed, noisy)
        out = predict(model, es.inputs["image"])
        base = score(out, es)["avg"]
        for p99 in P99:
            sd = p99 / 2.576
            d = np.array([score({k: v + rng.normal(0, sd, v.shape).astype(np.float32) for k, v in out.items()},
                                es)["avg"] - base for _ in range(a.trials)])
            row = {"set": "noisy" if noisy else "clean", "output_p99": p99, "base": base, "mean": float(d.mean()),
                   "sd": float(d.std()), "p95_abs": float(np.percentile(np.abs(d), 95)),
                   "max_abs": float(np.abs(d).max())}
            rows.append(row)
            print(row, flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps({"n": a.n, "seed": a.seed, "trials": a.trials, "rows": rows},
                                                     indent=1))
    lines = [f"# Detector AP under int8-sized output errors (`python research/detector_ap_resolution.py --n {a.n}`)", "",
             f"{a.trials} trials per row; change of 100 x (1 - AP@0.5) from the torch fp32 outputs, points.", "",
             "| set | raw-output error p99 | mean change | s.d. | p95 of abs change | max abs change |",
             "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['set']} | {r['output_p99']:g} | {r['mean']:+.2f} | {r['sd']:.2f} | {r['p95_abs']:.2f} | "
              f"{r['max_abs']:.2f} |" for r in rows]
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
