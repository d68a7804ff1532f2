"""Mean normalized error (MNE): mean L2 landmark distance / inter-ocular distance, in %.

The inter-ocular distance is taken between the outer eye corners (MediaPipe
33 and 263) of the *true* landmarks. Regions: lips (FACEMESH_LIPS), eyes
(both eye contours + irises), all. Works on the 146-subset order (default)
or the full 478.
"""
from __future__ import annotations

import numpy as np
import torch

from models.errors import BadInput
from models.face.topology import Regions, regions146, regions478

REGION_NAMES = ("lips", "eyes", "avg")


def _regions(k: int) -> Regions:
    if k == 146:
        return regions146()
    if k == 478:
        return regions478()
    raise BadInput(f"landmarks: expected 146 or 478 points, got {k}")


def check_landmarks(x, name: str = "landmarks", k: int | None = None) -> np.ndarray:
    """Validate an (N, K, 2|3) landmark array: numeric, finite, right shape."""
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise BadInput(f"{name}: expected a numeric array, got dtype {a.dtype}")
    if a.ndim != 3 or a.shape[2] not in (2, 3) or (k is not None and a.shape[1] != k):
        want = f"(N, {k or 'K'}, 2)"
        raise BadInput(f"{name}: expected shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise BadInput(f"{name}: contains NaN or Inf ({(~np.isfinite(a)).any(axis=(1, 2)).sum()} samples)")
    return a.astype(np.float32, copy=False)


def per_sample(pred, true) -> dict[str, torch.Tensor]:
    """{'lips', 'eyes', 'avg'}: (N,) MNE in % per sample, 2D (x, y) only."""
    p = torch.as_tensor(pred)[..., :2].float()
    t = torch.as_tensor(true)[..., :2].float()
    if p.shape != t.shape:
        raise BadInput(f"landmarks: prediction {tuple(p.shape)} and truth {tuple(t.shape)} differ in shape")
    r = _regions(t.shape[1])
    iod = (t[:, r.left_outer] - t[:, r.right_outer]).norm(dim=-1)
    err = (p - t).norm(dim=-1) / iod[:, None] * 100
    return {"lips": err[:, r.lips].mean(1), "eyes": err[:, r.eyes].mean(1), "avg": err[:, r.all].mean(1)}


def mne(pred, true) -> dict[str, float]:
    """Mean over samples of :func:`per_sample`."""
    return {k: float(v.mean()) for k, v in per_sample(pred, true).items()}
