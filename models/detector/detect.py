"""Faces in a picture of any size: ``detect_faces(image, max_faces) -> [Detection(box, score)]``.

The picture is letterboxed (padded black to a square, then resized) to the detector's 128x128 input and searched in
one pass (the view and its mirror image, ``FLIP``). Only a picture whose longer side is at least ``TILE_FROM`` px can
hold faces too small for that view (a face box under ``MIN_FACE_VIEW_PX`` px of the 128 input is ``TILE_FROM`` x
``MIN_FACE_VIEW_PX`` / 128 px of the picture); such a picture is also cut into overlapping square tiles (each
letterboxed the same way), and only when the whole view has not already found ``max_faces`` faces of at least
``LARGE_VIEW_PX`` px of its input: a picture whose asked-for faces are large costs one detector pass. ``search`` (a dict) receives what was searched: ``views``,
``tiled`` and ``why``. Each view also runs mirrored: the two passes' logits and offsets are averaged anchor by
anchor (the anchor grid is symmetric). Detections of all views go back to picture pixels in one array operation;
boxes touching a tile's inner border are dropped (the face is cut: an overlapping tile holds it whole), then one
weighted non-maximum suppression over everything, best first (per view first, as before: one IoU matrix, masked to
the view's own pairs). ``run`` is the model: (N, 128, 128, 3) float32 in [0, 1] -> (regressors (N, 896, 4),
classificators (N, 896, 1)), e.g. a harness pipeline stage; default the shipped torch weights.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from models.detector.anchors import GRIDS, SIZE, decode_at, greedy_nms, weighted_boxes

WEIGHTS_CARD = Path(__file__).resolve().parent / "weights" / "detector.json"
# a face box under this many px of the 128 input is a small face (``models.detector.task.SMALL_PX`` is 12: the
# card's small-face row); the whole view alone serves pictures where no face can be smaller than this many view px
MIN_FACE_VIEW_PX = 12
# a face the whole view finds at this size or larger (longer box side, px of the 128 input) is found there well:
# the whole view's answer stands without tiles (on the composed group photos every face is 7-19 px of the whole view,
# so they are always tiled; skimage's astronaut is ~27 px)
LARGE_VIEW_PX = 20
# px: pictures whose longer side is at least this are also tiled. Below it a face of 30 px (the smallest the
# landmark model is given: its 256 crop is then 54 px of the picture) is at least 12 px of the whole view
TILE_FROM = 320
# tile levels (tiles per side, tile side = longer side / k): 3 x 3 of a half; FINE adds 7 x 7 of a quarter, for
# pictures whose faces are a few percent of their width (a group photo: faces ~100-170 px of 1280)
LEVELS = ((3, 2),)
FINE = ((3, 2), (7, 4))
NMS_IOU = 0.3
PER_VIEW_MAX = 50        # kept per view by the per-view NMS (``models.detector.task.detections``' max_out)
# FINE only for pictures at least this large (longer side, px): below it the half tiles see the picture at >= 1/3 of
# its size, so a face box of >= 36 px (IOD ~15 px) is >= 12 px in the detector's input; the 7 x 7 quarter tiles
# would add 98 detector calls (~0.8 s on torch here) for faces smaller than that (the group photos are 1280 px)
FINE_FROM = 768
# mirrored views: on the validation group photos (step-6000 weights, fine tiles) recall / precision 0.943 / 0.928 at
# 0.6 without, 0.951 / 0.944 with (0.927 / 0.983 at 0.625); twice the detector calls per picture
FLIP = True


@lru_cache(maxsize=1)
def shipped_picture_threshold() -> float:
    """The shipped card's picture threshold (``models.detector.task.PICTURE_THRESHOLD``, read here without torch)."""
    try:
        card = json.loads(WEIGHTS_CARD.read_text())
        return float(card.get("picture_threshold", card.get("threshold", 0.5)))
    except (OSError, ValueError, TypeError):
        return 0.5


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


def detect_faces(image: np.ndarray, max_faces: int = 1, run=None, threshold: float | None = None,
                 tiles: bool = True, levels=LEVELS, flip: bool = FLIP, search: dict | None = None) -> list[Detection]:
    """Up to ``max_faces`` faces of an (H, W, 3) uint8 RGB picture, best first (score >= ``threshold``, default
    :func:`shipped_picture_threshold`); ``levels``: the tile levels (:data:`LEVELS`, :data:`FINE`); ``flip``:
    mirrored views too; ``search``: filled with what was searched (module docstring)."""
    img = np.ascontiguousarray(np.asarray(image)[..., :3])
    h, w = img.shape[:2]
    threshold = shipped_picture_threshold() if threshold is None else float(threshold)
    max_faces = max(1, int(max_faces))
    run = run or _torch_run()
    run = mirrored(run) if flip else run
    every = views(h, w, levels) if tiles else views(h, w)[:1]
    b, s = _kept(_found(img, every[:1], run, threshold, w, h))
    if len(every) == 1:
        why = f"whole picture only: longer side {max(h, w)} < {TILE_FROM} px, no face under {MIN_FACE_VIEW_PX} px"
    elif _large(b, greedy_nms(b, s, NMS_IOU, max_faces), max(h, w)) >= max_faces:
        why = (f"whole picture only: its view found the {max_faces} face{'s' if max_faces > 1 else ''} asked for, "
               f"each at least {LARGE_VIEW_PX} px of the view")
    else:
        b2, s2 = _kept(_found(img, every[1:], run, threshold, w, h, first=1))
        b, s = np.concatenate([b, b2]), np.concatenate([s, s2])
        why = (f"tiled: longer side {max(h, w)} >= {TILE_FROM} px (faces under {MIN_FACE_VIEW_PX} px of the whole "
               f"view possible) and the whole view found fewer than {max_faces} of at least {LARGE_VIEW_PX} px")
    n = len(every) if why.startswith("tiled") else 1
    if search is not None:
        search.update(views=n, detector_calls=n * (2 if flip else 1), tiled=n > 1, why=why)
    if not len(b):
        return []
    keep = greedy_nms(b, s, NMS_IOU, max_faces)
    merged = weighted_boxes(b, s, keep, NMS_IOU)
    merged[:, [0, 2]] = merged[:, [0, 2]].clip(0, w)
    merged[:, [1, 3]] = merged[:, [1, 3]].clip(0, h)
    return [Detection(tuple(float(x) for x in bb), float(s[i])) for bb, i in zip(merged, keep)]


def _large(b: np.ndarray, keep: np.ndarray, side: int) -> int:
    """How many of the kept boxes are at least ``LARGE_VIEW_PX`` px (longer box side) of a whole view of ``side``."""
    if not len(keep):
        return 0
    bb = b[keep]
    return int((np.maximum(bb[:, 2] - bb[:, 0], bb[:, 3] - bb[:, 1]) * SIZE / side >= LARGE_VIEW_PX).sum())


def _kept(found) -> tuple[np.ndarray, np.ndarray]:
    """Each view's own NMS (``PER_VIEW_MAX`` per view, ``models.detector.task.detections``), then the boxes a tile's
    inner borders cut dropped: (boxes, scores) of the views, in view order, each view best first."""
    b, s, view, cut = found
    if not len(b):
        return b, s
    keep = greedy_nms(b, s, NMS_IOU, PER_VIEW_MAX, group=view)
    keep = keep[np.lexsort((np.arange(len(keep)), view[keep]))]            # view order, best first in each
    keep = keep[~cut[keep]]
    return b[keep], s[keep]


def _found(img, vs, run, threshold, w, h, first: int = 0):
    """(boxes (K, 4) picture px, scores (K,), view index (K,), cut (K,)) of the views' detections at ``threshold``:
    anchors decoded only where the score passes; ``cut``: a tile's box touching its inner border. ``first``: the
    index of ``vs[0]`` among all views (0 = the whole picture, never cut)."""
    x = np.stack([view_input(img, v) for v in vs])
    reg, cls = run(x)
    n = len(vs)
    scores = 1 / (1 + np.exp(-np.clip(np.asarray(cls, np.float32).reshape(n, 896), -30, 30)))
    vi, ai = np.nonzero(scores >= threshold)
    geo = np.asarray(vs, np.float32).reshape(-1, 3)[vi]                   # x0, y0, side of each detection's view
    boxes = decode_at(np.asarray(reg, np.float32).reshape(n, 896, 4)[vi, ai], ai) * SIZE
    b = boxes * (geo[:, 2:3] / SIZE) + np.concatenate([geo[:, :2], geo[:, :2]], 1)
    x0, y0, side = geo[:, 0], geo[:, 1], geo[:, 2]
    edge = 0.01 * side
    cut = (((b[:, 0] < x0 + edge) & (x0 > 0)) | ((b[:, 1] < y0 + edge) & (y0 > 0)) |
           ((b[:, 2] > x0 + side - edge) & (x0 + side < w)) | ((b[:, 3] > y0 + side - edge) & (y0 + side < h)))
    return b.astype(np.float32), scores[vi, ai], vi + first, cut & ((vi + first) > 0)
