"""blendbench eval: evaluate a blendshape checkpoint on held-out identities."""
from __future__ import annotations

import json
from pathlib import Path


def register(sub):
    p = sub.add_parser("eval", help="Evaluate a blendshape checkpoint on held-out identities (MNE, MAE, rotation).",
                       description="MNE lips/eyes/avg of landmarks rebuilt from predicted coefficients (true identity "
                                   "and pose) vs the true landmarks, on clean and noisy (~2.4 %% MNE) input; "
                                   "coefficient MAE per blendshape; rotation error in degrees; optional "
                                   "responsiveness and yaw-sweep checks.")
    p.add_argument("--checkpoint", type=Path, help="checkpoint (default: the shipped weights)")
    p.add_argument("--n", type=int, default=2000, help="held-out samples (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="held-out seed")
    p.add_argument("--full", action="store_true", help="also run the responsiveness and yaw-sweep checks")
    p.add_argument("--json", action="store_true", help="print JSON")


def run(args) -> int:
    import torch

    from models.blendshapes.evaluate import evaluate_model, neutral_baseline, responsiveness, yaw_sweep
    from models.registry import load_model

    torch.set_num_threads(2)
    model = load_model("blendshapes", args.checkpoint)
    res = evaluate_model(model, args.n, args.seed)
    res["neutral_baseline"] = neutral_baseline(args.n, args.seed)
    if args.full:
        res["responsiveness"] = responsiveness(model, seed=args.seed)
        res["yaw_sweep"] = yaw_sweep(model, seed=args.seed)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    f = lambda d: f"lips {d['lips']:.3f} / eyes {d['eyes']:.3f} / avg {d['avg']:.3f} %"  # noqa: E731
    print(f"held-out: n={args.n}, seed={args.seed}")
    print(f"  MNE clean  : {f(res['mne_clean'])}")
    print(f"  MNE noisy  : {f(res['mne_noisy'])}   (noisy input itself: {f(res['noisy_input_mne'])})")
    print(f"  neutral    : {f(res['neutral_baseline'])}")
    print(f"  rotation   : clean mean {res['rotation_deg_clean']['mean']:.2f} deg, "
          f"noisy mean {res['rotation_deg_noisy']['mean']:.2f} deg")
    print(f"  coef MAE   : clean {res['mae_clean']['mean']:.4f}, noisy {res['mae_noisy']['mean']:.4f}")
    if args.full:
        weak = {k: round(v, 3) for k, v in res["responsiveness"].items() if v < 0.5}
        print(f"  responsiveness: {51 - len(weak)}/51 outputs rise >= 0.5; weak: {weak or 'none'}")
        ys = res["yaw_sweep"]
        print(f"  yaw sweep  : frontal {ys['frontal']:.3f} %, worst {ys['worst']:.3f} % "
              f"(x{ys['worst_ratio']:.2f})")
    return 0
