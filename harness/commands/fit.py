"""blendbench fit: offline L-BFGS fit of blendshape coefficients (+ rigid pose) to landmarks."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from models.atomic import atomic_open

MAX_COORD = 1e6   # |landmark| bound: pixels of any real image, or cm of a head


def register(sub):
    p = sub.add_parser("fit", help="Offline L-BFGS fit of blendshape coefficients (+ rigid pose) to landmarks.",
                       description="Reads a dataset .npz (from `blendbench data`: landmarks146, identity) or "
                                   "fits --n fresh held-out samples, and recovers the 52 coefficients and a rigid "
                                   "transform per face, batched. Without identity in the file, use --fit-identity.")
    p.add_argument("input", nargs="?", type=Path, help="dataset .npz (default: fresh held-out samples)")
    p.add_argument("--n", type=int, default=500, help="samples when no input is given (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iters", type=int, default=200, help="L-BFGS iterations (default 200)")
    p.add_argument("--fit-identity", action="store_true", help="also fit identity weights (neutral-shape prior)")
    p.add_argument("--l1", type=float, default=0.0,
                   help="sparsity prior l1 * sum(coefficients); 0.3 suits landmarks with ~2.4 %% MNE noise "
                        "(default 0: clean landmarks)")
    p.add_argument("--noisy", action="store_true",
                   help="fresh samples only: fit the jittered landmarks (2.4 %% MNE) and score against the clean truth")
    p.add_argument("--out", type=Path, help="write coefficients/rotation/translation to this .npz")


def _load(path: Path):
    from models.errors import BadInput
    from models.face.mne import check_landmarks
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:
        raise BadInput(f"{path}: not a readable .npz ({type(e).__name__})") from None
    if "landmarks146" not in data:
        raise BadInput(f"{path}: no array 'landmarks146'")
    lm = check_landmarks(data["landmarks146"], f"{path}:landmarks146", 146)
    if len(lm) == 0:
        raise BadInput(f"{path}:landmarks146: no samples (shape {lm.shape})")
    if np.abs(lm).max() > MAX_COORD:
        raise BadInput(f"{path}:landmarks146: values up to {np.abs(lm).max():.3g}, beyond ±{MAX_COORD:g} "
                       f"(pixels or cm expected)")
    return lm, _optional(data, "identity", (len(lm), 100), path), _optional(data, "coeffs", (len(lm), 52), path)


def _optional(data: dict, key: str, shape: tuple, path: Path):
    """``data[key]`` as a finite float32 array of ``shape``, None when absent; BadInput otherwise."""
    from models.errors import BadInput
    a = data.get(key)
    if a is None:
        return None
    if a.dtype.kind not in "fiu" or a.shape != shape or not np.isfinite(a).all():
        raise BadInput(f"{path}: '{key}' must be a finite numeric array of shape {shape}, "
                       f"got {a.dtype} {a.shape}")
    return a.astype(np.float32)


def run(args) -> int:
    import torch

    from models.blendshapes.task import make_eval_set
    from models.face.data_engine import shared_engine
    from models.errors import BadInput
    from models.blendshapes.fitter import FitConfig, Fitter
    from models.face.mne import mne

    torch.set_num_threads(2)
    if not (args.l1 >= 0 and np.isfinite(args.l1)):
        raise BadInput(f"--l1: must be a finite number >= 0, got {args.l1}")
    if args.noisy and args.input:
        raise BadInput("--noisy: only for fresh samples (no input file)")
    truth = None
    if args.input:
        lm, ident, true_c = _load(args.input)
        if ident is None and not args.fit_identity:
            raise BadInput(f"{args.input}: no 'identity' array; pass --fit-identity")
    else:
        es = make_eval_set(args.n, args.seed, noisy=args.noisy)
        b = es.extra["batch"]
        lm, ident, true_c = es.inputs["landmarks"], b.identity.numpy(), b.coeffs.numpy()
        truth = b.landmarks146 if args.noisy else None
    fitter = Fitter(shared_engine(), FitConfig(iters=args.iters, fit_identity=args.fit_identity, l1=args.l1))
    r = fitter.fit(torch.from_numpy(lm), None if ident is None or args.fit_identity else torch.from_numpy(ident))
    m = mne(r.landmarks, lm)
    print(f"fitted {len(lm)} faces in {r.seconds:.1f} s ({len(lm) / r.seconds:.0f} faces/s)")
    print(f"MNE of the fit: lips {m['lips']:.3f} / eyes {m['eyes']:.3f} / avg {m['avg']:.3f} %")
    if truth is not None:   # the real-time model's noisy row: rebuilt on the true identity and pose vs clean truth
        from models.blendshapes.task import rebuild
        with torch.no_grad():
            m = mne(rebuild(r.coeffs, es), truth)
        print(f"MNE vs the clean truth (true identity/pose): lips {m['lips']:.3f} / eyes {m['eyes']:.3f} / "
              f"avg {m['avg']:.3f} %")
    if true_c is not None:
        mae = np.abs(r.coeffs.numpy() - true_c)[:, 1:].mean()
        print(f"coefficient MAE vs truth: {mae:.4f}")
    if args.out:
        with atomic_open(args.out) as f:
            np.savez_compressed(f, coeffs=r.coeffs.numpy(), rotation=r.rotation.numpy(),
                                translation=r.translation.numpy(), scale=r.scale.numpy(), identity=r.identity.numpy())
        print(f"wrote {args.out}")
    print(json.dumps({"faces_per_s": len(lm) / r.seconds, "mne": m}))
    return 0
