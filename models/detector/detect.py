"""Faces in a picture of any size: ``detect_faces(image, max_faces) -> [Detection(box, score)]``.

The picture is letterboxed (padded black to a square, then resized) to the detector's 128x128 input; a
picture larger than ``TILE_FROM`` px is also cut into overlapping square tiles (each letterboxed the same
way) so faces a few percent of the picture wide still cover enough input pixels. Each view also runs
mirrored (``FLIP``): the two passes' logits and offsets are averaged anchor by anchor (the anchor grid is
symmetric). Detections of all views go back to picture pixels; boxes touching a tile's inner border are dropped (the face is cut: an
overlapping tile holds it whole), then one weighted non-maximum suppression over everything, best first.
``run`` is the model: (N, 128, 128, 3) float32 in [0, 1] -> (regressors (N, 896, 4), classificators
(N, 896, 1)), e.g. a harness pipeline stage; default the shipped torch weights.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from models.detector.anchors import GRIDS, SIZE, nms, weighted_boxes
from models.detector.task import PICTURE_THRESHOLD, detections

TILE_FROM = 320          # px: pictures whose longer side is at least this are also tiled
# tile levels (tiles per side, tile side = longer side / k): 3 x 3 of a half; FINE adds 7 x 7 of a quarter, for
# pictures whose faces are a few percent of their width (a group photo: faces ~100-170 px of 1280)
LEVELS = ((3, 2),)
FINE = ((3, 2), (7, 4))
NMS_IOU = 0.3
# FINE only for pictures at least this large (longer side, px): below it the half tiles see the picture at >= 1/3 of
# its size, so a face box of >= 36 px (IOD ~15 px) is >= 12 px in the detector's input; the 7 x 7 quarter tiles
# would add 98 detector calls (~0.8 s on torch here) for faces smaller than that (the group photos are 1280 px)
FINE_FROM = 768
# mirrored views: on the validation group photos (step-6000 weights, fine tiles) recall / precision 0.943 / 0.928 at
# 0.6 without, 0.951 / 0.944 with (0.927 / 0.983 at 0.625); twice the detector calls per picture
FLIP = True


@dataclass(frozen=True)
class Detection:
    box: tuple[float, float, float, float]     # x0, y0, x1, y1 in picture pixels
    score: float

    def to_json(self) -> dict:
        return {"box": [round(v, 2) for v in self.box], "score": round(self.score, 4)}


def model_run(model):
    """A torch detector as ``detect_faces``' ``run``: views -> (regressors, classificators)."""
    from models.detector.task import predict

    def run(x):
        out = predict(model, x)
        return out["regressors"], out["classificators"]
    return run


@lru_cache(maxsize=1)
def _torch_run():
    import torch

    from models.registry import load_model
    model = load_model("detector")
    torch.set_num_threads(max(1, min(torch.get_num_threads(), 2)))
    return model_run(model)


@lru_cache(maxsize=1)
def _mirror() -> np.ndarray:
    """(896,) index: the anchor at the mirrored position of each anchor (same grid, same side)."""
    perm, off = [], 0
    for n, sides in GRIDS:
        k = len(sides)
        perm += [off + ((i * n + (n - 1 - j)) * k + a) for i in range(n) for j in range(n) for a in range(k)]
        off += n * n * k
    return np.asarray(perm)


def mirrored(run):
    """``run`` on the views and on their mirror images, averaged per anchor (x offsets of the mirror negated)."""
    def both(x):
        r1, c1 = run(x)
        r2, c2 = run(np.ascontiguousarray(x[:, :, ::-1]))
        n, m = len(x), _mirror()
        r2 = np.asarray(r2).reshape(n, 896, 4)[:, m] * np.array([-1, 1, 1, 1], np.float32)
        c2 = np.asarray(c2).reshape(n, 896, 1)[:, m]
        return (np.asarray(r1).reshape(n, 896, 4) + r2) / 2, (np.asarray(c1).reshape(n, 896, 1) + c2) / 2
    return both


def views(h: int, w: int, levels=LEVELS) -> list[tuple[int, int, int]]:
    """Square views (x0, y0, side) of an h x w picture: the whole (letterboxed), then the tiles of each level."""
    side = max(h, w)
    out = [(0, 0, side)]
    if side >= TILE_FROM:
        for grid, k in levels:
            t = side // k
            step = (side - t) / (grid - 1)
            for i in range(grid):
                for j in range(grid):
                    x0, y0 = int(round(j * step)), int(round(i * step))
                    if x0 < w and y0 < h:
                        out.append((x0, y0, t))
    return out


def picture_levels(h: int, w: int):
    """The tile levels a picture of h x w is searched with: :data:`FINE` from :data:`FINE_FROM` px, else :data:`LEVELS`."""
    return FINE if max(h, w) >= FINE_FROM else LEVELS


def view_input(img: np.ndarray, view: tuple[int, int, int]) -> np.ndarray:
    """(128, 128, 3) float32 in [0, 1]: the square view, padded black where it leaves the picture."""
    x0, y0, side = view
    sq = np.zeros((side, side, 3), np.uint8)
    part = img[y0:y0 + side, x0:x0 + side]
    sq[:part.shape[0], :part.shape[1]] = part
    interp = cv2.INTER_AREA if side > SIZE else cv2.INTER_LINEAR
    return cv2.resize(sq, (SIZE, SIZE), interpolation=interp).astype(np.float32) / 255.0


def detect_faces(image: np.ndarray, max_faces: int = 1, run=None, threshold: float = PICTURE_THRESHOLD,
                 tiles: bool = True, levels=LEVELS, flip: bool = FLIP) -> list[Detection]:
    """Up to ``max_faces`` faces of an (H, W, 3) uint8 RGB picture, best first (score >= ``threshold``);
    ``levels``: the tile levels (:data:`LEVELS`, :data:`FINE`); ``flip``: mirrored views too."""
    img = np.ascontiguousarray(np.asarray(image)[..., :3])
    h, w = img.shape[:2]
    run = run or _torch_run()
    run = mirrored(run) if flip else run
    vs = views(h, w, levels) if tiles else views(h, w)[:1]
    x = np.stack([view_input(img, v) for v in vs])
    reg, cls = run(x)
    boxes, scores = [], []
    for v, (b, s) in zip(vs, detections(np.asarray(reg).reshape(len(vs), 896, 4),
                                        np.asarray(cls).reshape(len(vs), 896, 1), min_score=threshold)):
        x0, y0, side = v
        k = side / SIZE
        b = b * k + np.array([x0, y0, x0, y0], np.float32)
        if v != vs[0]:                      # a tile: drop boxes its inner borders cut
            edge = 0.01 * side
            cut = (((b[:, 0] < x0 + edge) & (x0 > 0)) | ((b[:, 1] < y0 + edge) & (y0 > 0)) |
                   ((b[:, 2] > x0 + side - edge) & (x0 + side < w)) | ((b[:, 3] > y0 + side - edge) & (y0 + side < h)))
            b, s = b[~cut], s[~cut]
        boxes.append(b)
        scores.append(s)
    b, s = np.concatenate(boxes), np.concatenate(scores)
    if not len(b):
        return []
    keep = nms(b, s, NMS_IOU, max(1, int(max_faces)))
    merged = weighted_boxes(b, s, keep, NMS_IOU)
    merged[:, [0, 2]] = merged[:, [0, 2]].clip(0, w)
    merged[:, [1, 3]] = merged[:, [1, 3]].clip(0, h)
    return [Detection(tuple(float(v) for v in bb), float(s[i])) for bb, i in zip(merged, keep)]
