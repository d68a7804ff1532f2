"""Composed group photos: held-out heads on package pictures without people, the detector's picture-level test.

No unlabelled group photo ships in any installed package, so pictures are composed: heads rendered for the
picture's seed with the realism look (not training renders), pasted by their coverage onto a scikit-image
picture at given inter-ocular distances, in two rows, then a q85 JPEG round trip. ``photos(split, n)``: 4-6
heads each at IODs drawn from 30-80 px; the splits differ in seeds and backgrounds: ``val`` (seeds 9_200_000
+ i; motorcycle_right, coffee, rocket) is where thresholds and tile levels are chosen, ``test`` (seeds
9_300_000 + i; chelsea, hubble_deep_field, gravel, brick) is scored with the choice. A detection is a true
positive when its IoU with an unmatched true box (the landmarks' extent, ``models.detector.data.face_box``) is
>= 0.5, greedily by score (``count_matches``).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

PICTURE = (1280, 860)      # w, h
SPLITS = {"val": (9_200_000, ("motorcycle_right.png", "coffee.png", "rocket.jpg")),
          "test": (9_300_000, ("chelsea.png", "hubble_deep_field.jpg", "gravel.png", "brick.png"))}
GRID = tuple(round(t, 3) for t in np.arange(0.3, 0.951, 0.025))     # picture thresholds tried


def group_photo(rng: np.random.Generator, seed: int, iods, background: str = "motorcycle_left.png"):
    """(picture, truth) of len(iods) heads rendered for ``seed`` on scikit-image's ``background``; truth: per
    head {"iod_px", "box", "landmarks"} in picture pixels."""
    import skimage.data
    import torch

    from models.detector.data import face_box
    from models.face.data_engine import shared_engine
    from models.landmarks.appearance import LookConfig, render_samples
    from models.landmarks.task import default_renderer
    w, h = PICTURE
    bg = cv2.resize(np.asarray(cv2.imread(str(Path(skimage.data.__file__).parent / background))[..., :3][..., ::-1]),
                    (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    batch = shared_engine().sample(len(iods), torch.Generator().manual_seed(seed), full=True)
    look = LookConfig.preset("real", "texture,light")
    imgs, lms, alphas = render_samples(default_renderer(), batch, np.random.default_rng(seed), look, augment=False, alpha=True)
    order = rng.permutation(len(iods))
    slots = [(w * (i % 3 + 0.5) / 3 + rng.uniform(-60, 60), h * (0.3 + 0.42 * (i // 3)) + rng.uniform(-30, 30))
             for i in range(len(iods))]
    truth = []
    for k, (img, a, lm) in enumerate(zip(imgs, alphas, lms)):
        iod = float(np.linalg.norm(lm[263, :2] - lm[33, :2]))
        f = iods[order[k]] / iod
        c = lm[:, :2].mean(0)
        m = np.array([[f, 0, slots[k][0] - f * c[0]], [0, f, slots[k][1] - f * c[1]]])
        al = cv2.warpAffine(a, m, (w, h), flags=cv2.INTER_LINEAR).astype(np.float32)[..., None] / 255
        bg = bg * (1 - al) + cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR).astype(np.float32) * al
        p = lm.copy()
        p[:, :2] = lm[:, :2] * f + m[:, 2]
        truth.append({"iod_px": iods[order[k]], "box": face_box(p).tolist(), "landmarks": p})
    pic = np.clip(bg + 0.5, 0, 255).astype(np.uint8)
    ok, enc = cv2.imencode(".jpg", pic[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    return np.ascontiguousarray(cv2.imdecode(enc, cv2.IMREAD_COLOR)[..., ::-1]), truth


def photos(split: str, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` composed photos of ``split`` with their true boxes (G, 4)."""
    base, backgrounds = SPLITS[split]
    out = []
    for i in range(n):
        rng = np.random.default_rng(base + i)
        iods = tuple(float(x) for x in rng.uniform(30, 80, int(rng.integers(4, 7))))
        pic, truth = group_photo(rng, seed=base + i, iods=iods, background=backgrounds[i % len(backgrounds)])
        out.append((pic, np.array([t["box"] for t in truth], np.float32)))
    return out


def count_matches(det: list, gt: np.ndarray, thr: float) -> tuple[int, int, int]:
    """(true positives, false positives, missed faces) of the detections scoring >= thr."""
    from models.detector.anchors import iou
    d = [x for x in det if x.score >= thr]
    if not d:
        return 0, 0, len(gt)
    ov = iou(np.array([x.box for x in d], np.float32), gt)
    used, tp = set(), 0
    for i in range(len(d)):
        j = next((j for j in np.argsort(-ov[i]) if ov[i, j] >= 0.5 and j not in used), None)
        if j is not None:
            used.add(j)
            tp += 1
    return tp, len(d) - tp, len(gt) - tp


def scores_at(dets: list[list], shots: list, thr: float) -> dict:
    """Recall / precision over photos of their detections (lists of ``Detection``) at ``thr``."""
    tp, fp, fn = map(sum, zip(*(count_matches(d, g, thr) for d, (_, g) in zip(dets, shots))))
    return {"threshold": thr, "tp": tp, "fp": fp, "missed": fn, "recall": round(tp / max(1, tp + fn), 3),
            "precision": round(tp / max(1, tp + fp), 3)}


def picture_threshold(dets: list[list], shots: list, min_precision: float = 0.95) -> float:
    """The lowest threshold of ``GRID`` at which precision over the photos is >= ``min_precision``."""
    ok = [t for t in GRID if scores_at(dets, shots, t)["precision"] >= min_precision]
    return float(min(ok)) if ok else float(GRID[-1])
