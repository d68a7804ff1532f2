"""The detector's anchors, box encoding and decoding, and non-maximum suppression (numpy / torch, no graph ops).

Anchors: a 16x16 grid (stride 8 px of the 128 input) with 2 square anchors per cell and an 8x8 grid
(stride 16) with 6, centred on the cells, in units of the input side (0..1), ordered as the network
flattens its maps (cell-major, anchors inner). A box is (x0, y0, x1, y1) in the same units.
Encoding (the regression target of a matched anchor of centre a and side s):
``((cx - ax) / s, (cy - ay) / s, log(w / s), log(h / s)) * (10, 10, 5, 5)`` (SSD's variances).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

SIZE = 128
ANCHORS_PER_CELL = (2, 6)
GRIDS = ((16, (0.07, 0.12)), (8, (0.18, 0.26, 0.36, 0.5, 0.68, 0.9)))
N_ANCHORS = 896
VARIANCE = np.array([10.0, 10.0, 5.0, 5.0], np.float32)


@lru_cache(maxsize=1)
def anchors() -> np.ndarray:
    """(896, 3) float32: centre x, centre y, side (units of the input side)."""
    out = []
    for n, sides in GRIDS:
        for i in range(n):
            for j in range(n):
                for s in sides:
                    out.append(((j + 0.5) / n, (i + 0.5) / n, s))
    return np.asarray(out, np.float32)


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of boxes (N, 4) and (M, 4)."""
    a, b = np.asarray(a, np.float32)[:, None], np.asarray(b, np.float32)[None]
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = w * h
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    return inter / np.maximum(area(a) + area(b) - inter, 1e-9)


def anchor_boxes() -> np.ndarray:
    a = anchors()
    return np.stack([a[:, 0] - a[:, 2] / 2, a[:, 1] - a[:, 2] / 2, a[:, 0] + a[:, 2] / 2, a[:, 1] + a[:, 2] / 2], 1)


def encode(boxes: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(K, 4) regression targets of boxes (K, 4) for their anchors (K, 3)."""
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    wh = np.maximum(boxes[:, 2:] - boxes[:, :2], 1e-6)
    return np.concatenate([(c - a[:, :2]) / a[:, 2:], np.log(wh / a[:, 2:])], 1) * VARIANCE


def decode(reg: np.ndarray) -> np.ndarray:
    """(..., 896, 4) raw regressors -> boxes (..., 896, 4) in units of the input side."""
    a = anchors()
    d = np.asarray(reg, np.float32) / VARIANCE
    c = a[:, :2] + d[..., :2] * a[:, 2:]
    wh = a[:, 2:] * np.exp(np.clip(d[..., 2:], -6, 6))
    return np.concatenate([c - wh / 2, c + wh / 2], -1)


def decode_at(reg: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(K, 4) raw regressors of the anchors ``idx`` (K,) -> boxes (K, 4) in units of the input side: ``decode`` of
    only the anchors whose score passed (a picture's views have 896 each, a few pass)."""
    a = anchors()[np.asarray(idx, np.int64)]
    d = np.asarray(reg, np.float32).reshape(-1, 4) / VARIANCE
    c = a[:, :2] + d[:, :2] * a[:, 2:]
    wh = a[:, 2:] * np.exp(np.clip(d[:, 2:], -6, 6))
    return np.concatenate([c - wh / 2, c + wh / 2], -1)


def match(gt: np.ndarray, pos_iou: float = 0.45, neg_iou: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Anchor labels for ground-truth boxes (G, 4): (896,) int8 label (1 face, 0 background, -1 ignored) and
    (896, 4) regression targets (zero where not a face). Every box keeps at least its best anchor."""
    label = np.zeros(N_ANCHORS, np.int8)
    target = np.zeros((N_ANCHORS, 4), np.float32)
    if len(gt) == 0:
        return label, target
    ov = iou(anchor_boxes(), gt)                      # (896, G)
    best_gt = ov.argmax(1)
    best = ov.max(1)
    label[best >= neg_iou] = -1
    label[best >= pos_iou] = 1
    forced = ov.argmax(0)
    label[forced] = 1
    best_gt[forced] = np.arange(len(gt))
    pos = label == 1
    target[pos] = encode(gt[best_gt[pos]], anchors()[pos])
    return label, target


def nms(boxes: np.ndarray, scores: np.ndarray, iou_thr: float = 0.3, max_out: int = 100) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression, best first (``weighted_boxes`` then averages each
    kept box with the ones it suppressed, BlazeFace's "weighted" NMS: steadier boxes)."""
    order = np.argsort(-scores)
    keep = []
    boxes = np.asarray(boxes, np.float32)
    while len(order) and len(keep) < max_out:
        i = order[0]
        keep.append(i)
        ov = iou(boxes[i:i + 1], boxes[order])[0]
        order = order[ov < iou_thr]
    return np.asarray(keep, np.int64)


def greedy_nms(boxes: np.ndarray, scores: np.ndarray, iou_thr: float = 0.3, max_out: int = 100,
               group: np.ndarray | None = None) -> np.ndarray:
    """``nms`` on one IoU matrix: indices kept, best first; ``group`` (K,): boxes suppress only boxes of their own
    group (a picture's views, each its own NMS at once) and ``max_out`` is per group."""
    boxes, scores = np.asarray(boxes, np.float32), np.asarray(scores, np.float32)
    if not len(boxes):
        return np.zeros(0, np.int64)
    order = np.argsort(-scores)
    ov = iou(boxes[order], boxes[order]) >= iou_thr
    g = np.zeros(len(order), np.int64) if group is None else np.asarray(group)[order]
    ov &= g[:, None] == g[None, :]
    alive = np.ones(len(order), bool)
    count: dict[int, int] = {}
    keep = []
    for i in range(len(order)):
        if not alive[i] or count.get(int(g[i]), 0) >= max_out:
            continue
        keep.append(order[i])
        count[int(g[i])] = count.get(int(g[i]), 0) + 1
        alive &= ~ov[i]
    return np.asarray(keep, np.int64)


def weighted_boxes(boxes: np.ndarray, scores: np.ndarray, keep: np.ndarray, iou_thr: float = 0.3) -> np.ndarray:
    """(len(keep), 4) boxes: each kept box replaced by the score-weighted mean of the boxes overlapping it."""
    ov = iou(boxes[keep], boxes)                       # (K, N)
    w = (ov >= iou_thr) * scores[None]
    return (w @ boxes) / np.maximum(w.sum(1, keepdims=True), 1e-9)
