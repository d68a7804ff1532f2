"""Mirror test-time averaging for the landmark model: predict on a crop and on its mirror image, map the mirror's
points back (x -> W - x, each point to its left-right twin) and average the two.

A face's mirror image is another plausible face, so the two predictions err differently and their mean is closer to
the truth than either (an ensemble of two views at the cost of a second pass). MediaPipe's canonical mesh is exactly
symmetric, so each of the 478 points has a twin (28 on the midline are their own).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=1)
def twin_index() -> np.ndarray:
    """(478,) int: the index of each canonical point's left-right twin (an involution). A brute-force nearest
    neighbour (478 x 478 distances): numpy alone, so a ``blendbench run`` call does not import scipy."""
    from models.face.topology import canonical_mesh
    v = canonical_mesh()[0].astype(np.float64)
    flipped = v * np.array([-1.0, 1.0, 1.0])
    d = ((v[:, None, :] - flipped[None, :, :]) ** 2).sum(-1)
    idx = d.argmin(0)
    dist = np.sqrt(d[idx, np.arange(len(v))])
    if dist.max() > 1e-3 or not np.array_equal(idx[idx], np.arange(len(v))):
        raise ValueError("canonical mesh is not left-right symmetric: no mirror twins")
    return idx


def unmirror(lm: np.ndarray, width: int) -> np.ndarray:
    """(..., 478, 3) points predicted on horizontally flipped crops of ``width`` pixels, in the unflipped crops'
    pixel-corner coordinates and point order."""
    out = np.asarray(lm, np.float32)[..., twin_index(), :].copy()
    out[..., 0] = width - out[..., 0]
    return out


def mirror_average(predict, images: np.ndarray) -> np.ndarray:
    """``predict`` ((N, H, W, 3) -> (N, 478, 3)) on the crops and on their mirror images, averaged."""
    images = np.asarray(images, np.float32)
    direct = np.asarray(predict(images), np.float32)
    mirrored = np.asarray(predict(np.ascontiguousarray(images[:, :, ::-1])), np.float32)
    return 0.5 * (direct + unmirror(mirrored, images.shape[2]))
