"""Detector training and held-out images: rendered heads pasted onto pictures, several per image, small and large.

Faces come from landmark-render shards (``models.landmarks.train``: image, 478 landmarks and the head's
coverage) or from a freshly rendered held-out pool (``render_pool``). Each composed image is a background
of ``models.landmarks.appearance`` (package pictures, gradients, noise, clutter) with 0-6 heads pasted by
their coverage at a random size (face box side 7-110 px of the 128 input, log-uniform), place and mirror,
then the camera artefacts. A face's box is the extent of its 478 landmarks (forehead to chin, cheek to
cheek), the box the landmark crop is made from (``models.detector.detect``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from models.detector.anchors import SIZE, match
from models.landmarks.appearance import LookConfig, degrade, sample_background

MIN_SIDE, MAX_SIDE = 7.0, 110.0     # face box side in input pixels
MAX_FACES = 6


@dataclass
class FacePool:
    """Rendered heads: (N, H, W, 3) uint8 images, (N, H, W) uint8 coverage, (N, 478, 3) landmarks."""
    images: list
    alpha: list
    landmarks: list

    def __len__(self) -> int:
        return len(self.images)

    def get(self, k: int):
        return self.images[k], self.alpha[k], self.landmarks[k]


class ShardFaces:
    """A FacePool view of a landmark ShardCache (decoded on demand; shards without coverage are skipped)."""

    def __init__(self, cache):
        self.cache = cache

    def refresh(self) -> None:
        self.ok = [k for k, (s, _) in enumerate(self.cache.index) if self.cache.alpha[s] is not None]

    def __len__(self) -> int:
        return len(self.ok)

    def get(self, k: int):
        j = self.ok[k]
        img, lm = self.cache.image(j)
        return img, self.cache.coverage(j), lm


# the render factors the held-out heads have always had (the realism preset before shadows and lashes joined it):
# the detector's test, validation and calibration sets stay the same renders as the factors grow
POOL_FACTORS = "texture,light,background"


def render_pool(n: int, seed: int, look: LookConfig | None = None) -> FacePool:
    """``n`` held-out heads rendered with the given look (default: ``POOL_FACTORS``), seed ``seed``."""
    from models.face.data_engine import shared_engine
    from models.landmarks.appearance import render_samples
    from models.landmarks.task import default_renderer
    batch = shared_engine().sample(n, torch.Generator().manual_seed(seed), full=True)
    imgs, lms, alphas = render_samples(default_renderer(), batch, np.random.default_rng(seed), look or LookConfig.preset("real", POOL_FACTORS),
                                       augment=False, alpha=True)
    return FacePool(list(imgs), list(alphas), list(lms))


def face_box(lm: np.ndarray) -> np.ndarray:
    p = np.asarray(lm)[:, :2]
    return np.concatenate([p.min(0), p.max(0)]).astype(np.float32)


def compose(pool, rng: np.random.Generator, look: LookConfig, size: int = SIZE,
            n_faces: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One (size, size, 3) uint8 image and its (G, 4) face boxes in pixels."""
    canvas = sample_background(rng, size, look).astype(np.float32)
    n = int(rng.choice(MAX_FACES + 1, p=[0.08, 0.3, 0.16, 0.14, 0.12, 0.1, 0.1])) if n_faces is None else n_faces
    boxes = []
    for _ in range(n):
        img, alpha, lm = pool.get(int(rng.integers(len(pool))))
        box = face_box(lm)
        side = max(box[2] - box[0], box[3] - box[1])
        many = n >= 3
        target = np.exp(rng.uniform(np.log(MIN_SIDE), np.log(MAX_SIDE / (2.2 if many else 1.0))))
        f = target / side
        for _try in range(6):          # a place where it does not hide most of an earlier face
            c = rng.uniform(-0.1, 1.1, 2) * size
            flip = rng.uniform() < 0.5
            m = np.array([[-f if flip else f, 0, 0], [0, f, 0]], np.float64)
            bc = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
            m[:, 2] = c - m[:, :2] @ bc
            nb = np.array([*(m[:, :2] @ box[:2] + m[:, 2]), *(m[:, :2] @ box[2:] + m[:, 2])])
            nb = np.array([min(nb[0], nb[2]), min(nb[1], nb[3]), max(nb[0], nb[2]), max(nb[1], nb[3])])
            inside = np.clip(nb, 0, size)
            vis = np.prod(np.clip(inside[2:] - inside[:2], 0, None)) / np.prod(nb[2:] - nb[:2])
            if vis < 0.6:
                continue
            if boxes and _overlap(inside, np.asarray(boxes)).max() > 0.35:
                continue
            a = cv2.warpAffine(alpha, m, (size, size), flags=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)
            rgb = cv2.warpAffine(img, m, (size, size), flags=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)
            a = a.astype(np.float32)[..., None] / 255
            canvas = canvas * (1 - a) + rgb.astype(np.float32) * a
            covered = [b for b in boxes if _overlap(np.asarray(b), inside[None])[0] > 0.7]   # hidden behind it
            boxes = [b for b in boxes if not any(b is c for c in covered)] + [inside]
            break
    out = degrade(np.clip(canvas + 0.5, 0, 255).astype(np.uint8), rng, look)
    return out, np.asarray(boxes, np.float32).reshape(-1, 4)


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Share of each box in ``b`` (M, 4) covered by box ``a`` (4,)."""
    w = np.clip(np.minimum(a[2], b[:, 2]) - np.maximum(a[0], b[:, 0]), 0, None)
    h = np.clip(np.minimum(a[3], b[:, 3]) - np.maximum(a[1], b[:, 1]), 0, None)
    return w * h / np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-9)


def training_batch(pool, n: int, rng: np.random.Generator, look: LookConfig):
    """(n, 128, 128, 3) float images, (n, 896) anchor labels, (n, 896, 4) regression targets."""
    xs, labels, targets = [], [], []
    for _ in range(n):
        img, boxes = compose(pool, rng, look)
        lab, tgt = match(boxes / SIZE)
        xs.append(img)
        labels.append(lab)
        targets.append(tgt)
    x = torch.from_numpy(np.stack(xs)).float().div_(255.0)
    return x, torch.from_numpy(np.stack(labels)), torch.from_numpy(np.stack(targets))


def heldout_images(pool, n: int, seed: int, look: LookConfig | None = None):
    """``n`` composed images (float32 in [0, 1]) and their boxes (list of (G, 4) px), from ``pool``."""
    rng = np.random.default_rng([seed, 11])
    look = look or LookConfig.preset("real", "background,camera")
    out = [compose(pool, rng, look) for _ in range(n)]
    return np.stack([o[0] for o in out]).astype(np.float32) / 255.0, [o[1] for o in out]
