"""Labelled data for the blendshape task: ``--eval-data F.npz``.

The file holds ``landmarks146`` (N, 146, 2) float pixel coordinates in MediaPipe's subset order (the
model's input) and ``coeffs`` (N, 52) the true blendshape scores in MediaPipe's order (``_neutral``
first), e.g. from a capture rig or an artist's labels; ``blendbench data --out F.npz`` writes a file of
this form from synthetic faces. Other arrays are ignored. The score is the mean absolute error of the 51
expression scores (``_neutral`` left out), overall and per output.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models.errors import BadInput
from models.registry import EvalSet

MAX_SAMPLES = 100_000


def load_npz(path: str | Path) -> EvalSet:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("landmarks146", "coeffs") if k in z.files}
    except (OSError, ValueError) as e:
        raise BadInput(f"--eval-data {path}: not a readable .npz ({type(e).__name__})") from None
    for k in ("landmarks146", "coeffs"):
        if k not in arrays:
            raise BadInput(f"--eval-data {path}: missing array {k!r} (needs landmarks146 (N,146,2) and coeffs (N,52))")
    x, c = arrays["landmarks146"], arrays["coeffs"]
    if x.ndim != 3 or x.shape[1:] != (146, 2) or c.ndim != 2 or c.shape[1] != 52 or len(x) != len(c) or not len(x):
        raise BadInput(f"--eval-data {path}: landmarks146 {x.shape} and coeffs {c.shape} must be (N,146,2) and "
                       f"(N,52) with the same N > 0")
    if len(x) > MAX_SAMPLES:
        raise BadInput(f"--eval-data {path}: {len(x)} samples, at most {MAX_SAMPLES}")
    if not (np.isfinite(x).all() and np.isfinite(c).all()):
        raise BadInput(f"--eval-data {path}: NaN or Inf in landmarks146 or coeffs")
    return EvalSet(inputs={"landmarks": x.astype(np.float32)},
                   extra={"coeffs": c.astype(np.float32), "source": str(path)})


def score(outputs: dict[str, np.ndarray], es: EvalSet) -> dict:
    """``{"mae", "n", "worst": (name, mae), "per_output": {name: mae}}`` over the 51 expression scores."""
    from models.face.topology import blendshape_names
    names = blendshape_names()
    pred = np.asarray(outputs["blendshapes"], np.float64).reshape(len(es), 52)
    err = np.abs(pred - es.extra["coeffs"]).mean(0)[1:]
    per = dict(zip(names[1:], np.round(err, 5).tolist()))
    worst = max(per, key=per.get)
    return {"mae": float(err.mean()), "n": len(es), "worst": [worst, per[worst]], "per_output": per}
