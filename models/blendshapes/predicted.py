"""Training pairs for the blendshape model from the landmark model's own outputs: rendered faces, the 146 points
our landmark model reads off them (box crop, then the tracked crop, each pass mirror averaged: ``blendbench run``
on a picture until it mirrored the second pass only), and the faces' true coefficients, identity and pose.

The blendshape model learnt on the data engine's true points plus Gaussian jitter; the landmark model's errors are
not Gaussian (a blink's lids stay half open: ``research/apertures.py``), so the blendshape model reads them wrong.
``TrainConfig.pred_dir`` / ``p_pred`` mix these pairs into its batches. Seeds: ``PRED_SEED_OFFSET`` + shard, apart
from every held-out split.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from models.landmarks.task import HELDOUT_SEED_OFFSET

PRED_SEED_OFFSET = 6 * HELDOUT_SEED_OFFSET
FIELDS = ("pred146", "landmarks146", "coeffs", "identity", "rotation", "translation")


def real_look():
    """The realism factors that keep the camera's framing (no crop-outs, no camera artefacts)."""
    from models.landmarks.appearance import LookConfig
    return LookConfig.preset("real", "light,background,occluders,hair,shadows,lashes")


def render_pairs(n: int, seed: int, landmarks=None, look=None) -> dict[str, np.ndarray]:
    """``n`` faces of seed ``seed``: FIELDS as float32 arrays (points in the render's pixels)."""
    from models.face.topology import subset146
    from models.landmarks.mirror import mirror_average
    from models.landmarks.task import predict, render_batch, render_set
    from models.landmarks.tracking import two_pass
    from models.registry import load_model
    model = landmarks or load_model("landmarks")
    batch = render_batch(n, seed)
    imgs, lms = render_set(n, seed, augment=False, look=look)
    pred = two_pass(lambda x: mirror_average(lambda b: predict(model, b), x), imgs)[0]
    sub = subset146()
    out = {"pred146": pred[:, sub, :2], "landmarks146": batch.landmarks146.numpy(), "coeffs": batch.coeffs.numpy(),
           "identity": batch.identity.numpy(), "rotation": batch.rotation.numpy(),
           "translation": batch.translation.numpy()}
    if not np.allclose(out["landmarks146"], lms[:, sub, :2], atol=1e-3):
        raise ValueError("renders and data-engine draws disagree: the pairs would not match")
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def write_shard(folder: str | Path, index: int, n: int, look=None) -> Path:
    from models.atomic import atomic_open
    path = Path(folder) / f"pairs_{index:04d}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    pairs = render_pairs(n, PRED_SEED_OFFSET + index, look=look)
    with atomic_open(path) as f:
        np.savez(f, **pairs)
    return path


def load_pairs(folder: str | Path) -> dict[str, torch.Tensor]:
    """Every shard of ``folder`` concatenated (FIELDS as tensors)."""
    from models.errors import BadInput
    files = sorted(Path(folder).glob("pairs_*.npz"))
    if not files:
        raise BadInput(f"{folder}: no pairs_*.npz (python research/predicted_pairs.py --out {folder})")
    parts = []
    for f in files:
        with np.load(f) as z:
            parts.append({k: z[k] for k in FIELDS})
    return {k: torch.from_numpy(np.concatenate([p[k] for p in parts])) for k in FIELDS}
