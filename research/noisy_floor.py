"""How low can the noisy Table-1 row go? An oracle fit on the same noisy landmarks.

The real-time model's noisy row (``blendbench eval``) sees the held-out landmarks with Gaussian jitter
(2.4 % MNE) and is scored by rebuilding its coefficients on the TRUE identity and pose. This script
gives an optimizer more than the model has: the true identity AND the true rigid pose, so only the
52 coefficients are fitted (projected to [0, 1]), with a sparsity prior ``lam * sum(c)`` (MAP under
a Laplace-like prior; lam = 0 is plain least squares), swept over lam. The best of the sweep is a
yardstick for what the noise leaves recoverable; it is not a proof of a floor (a posterior-mean
estimator with the exact prior could do somewhat better). Second sweep: the offline fitter
(``blendbench fit --noisy --l1 L``), true identity, rigid pose fitted, over its ``l1`` prior.

    python research/noisy_floor.py [--n 500] [--seed 0]
"""
from __future__ import annotations

import argparse
import json

import torch

from models.blendshapes.task import NOISE_SIGMA_IOD, make_eval_set, rebuild
from models.blendshapes.evaluate import neutral_baseline, offline_fit_row, oracle_fit
from models.face.mne import mne


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    es = make_eval_set(a.n, a.seed, noisy=True)
    truth = es.extra["batch"].landmarks146
    neutral = neutral_baseline(a.n, a.seed)["avg"]
    rows = {}
    for lam in (0.0, 1.0, 3.0, 10.0, 30.0, 100.0):
        c = oracle_fit(es, lam, NOISE_SIGMA_IOD)
        with torch.no_grad():
            m = mne(rebuild(c, es), truth)
        rows[lam] = m
        print(f"lam {lam:6.1f}: lips {m['lips']:.2f} eyes {m['eyes']:.2f} avg {m['avg']:.2f} %  "
              f"({100 * m['avg'] / neutral:.0f} % of neutral {neutral:.2f})", flush=True)
    best = min(rows, key=lambda k: rows[k]["avg"])
    fits = {}
    for l1 in (0.0, 0.1, 0.3, 0.5):
        fits[l1] = m = offline_fit_row(a.n, a.seed, noisy=True, l1=l1)["mne"]
        print(f"fitter, pose fitted, l1 {l1:.1f}: lips {m['lips']:.2f} eyes {m['eyes']:.2f} avg {m['avg']:.2f} %  "
              f"({100 * m['avg'] / neutral:.0f} % of neutral)", flush=True)
    print(json.dumps({"n": a.n, "seed": a.seed, "neutral_avg": neutral, "best_lam": best, "best": rows[best],
                      "sweep": {str(k): v for k, v in rows.items()},
                      "fitter_sweep": {str(k): v for k, v in fits.items()}}))


if __name__ == "__main__":
    main()
