"""The face detector's contract: registry entry, held-out and calibration sets, scoring.

Input ``image`` [1, 128, 128, 3] float32 in [0, 1] (NHWC RGB, the whole picture letterboxed to a square);
outputs ``regressors`` [1, 896, 4] and ``classificators`` [1, 896, 1] (raw; ``models.detector.anchors.decode``).
Held-out sets: composed images (``models.detector.data``) of heads rendered for the set (seeds apart from the
training shards; ``split`` test for the card and the harness, val for the training curve), camera artefacts
always on (``noisy`` picks another composition seed). Score: average precision at IoU 0.5 (all-point),
recall and precision at ``THRESHOLD``, the best recall at precision >= 95 %; ``avg`` = 100 x (1 - AP), the
error in the slot the harness compares across variants (lower is better, like MNE).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from models.detector.anchors import SIZE, decode, iou, nms
from models.detector.network import DetectorConfig, FaceDetector
from models.face.data_engine import HELDOUT_SEED_OFFSET
from models.registry import EvalSet, ModelSpec, TensorSpec, register_model

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
INPUTS = (TensorSpec("image", (1, SIZE, SIZE, 3)),)
OUTPUTS = (TensorSpec("regressors", (1, 896, 4)), TensorSpec("classificators", (1, 896, 1)))
TEST_SEED_OFFSET = 6 * HELDOUT_SEED_OFFSET
VAL_SEED_OFFSET = 7 * HELDOUT_SEED_OFFSET
CALIB_SEED_OFFSET = 8 * HELDOUT_SEED_OFFSET
def _shipped_threshold(key: str = "threshold", default: float = 0.5) -> float:
    """An operating threshold chosen on validation data when the weights were shipped (``ship.py``)."""
    import json
    try:
        return float(json.loads((WEIGHTS_DIR / "detector.json").read_text())[key])
    except (OSError, KeyError, ValueError):
        return default


THRESHOLD = _shipped_threshold()   # score of a detection in one 128x128 view (the card's per-view figures)
# score of a reported face in a picture (detect_faces' default: tiles, mirrored views, one NMS), chosen on the
# validation group photos (models.detector.photos); the per-view one where the card has none
PICTURE_THRESHOLD = _shipped_threshold("picture_threshold", THRESHOLD)
IOU_MATCH = 0.5
SMALL_PX = 12            # faces smaller than this (box side, input px) are reported apart too
# 100 x (1 - AP) moves by s.d. 0.43 points on the nightly's 2 x 256 images for raw-output errors of an int8 file's
# size (p99 0.42; research/detector_ap_resolution.py, reports/detector_ap_resolution.md): two such builds differ by
# 2 x sqrt(2) x 0.43 = 1.2 points without either being worse (a 7-bit calibration rebuild: noisy -0.90, clean +0.46)
ACCURACY_RESOLUTION = {"int8-dynamic": 1.2, "int8-static": 1.2, "int8-static-mixed": 1.2}


@lru_cache(maxsize=4)
def _pool(n_images: int, seed: int):
    """The held-out heads of one split (the clean and noisy compositions share them)."""
    from models.detector.data import render_pool
    return render_pool(max(16, min(160, n_images // 3)), seed)


def make_eval_set(n: int, seed: int, noisy: bool, split: str = "test") -> EvalSet:
    from models.detector.data import heldout_images
    if split not in ("test", "val"):
        raise ValueError(f"split {split!r}: expected test or val")
    base = (TEST_SEED_OFFSET if split == "test" else VAL_SEED_OFFSET) + seed
    imgs, boxes = heldout_images(_pool(n, base), n, base + (1 if noisy else 0))
    return EvalSet(inputs={"image": imgs}, extra={"boxes": boxes, "noisy": noisy, "seed": seed, "split": split})


def calibration(n: int, seed: int) -> dict[str, np.ndarray]:
    from models.detector.data import heldout_images
    base = CALIB_SEED_OFFSET + seed
    imgs, _ = heldout_images(_pool(n, base), n, base)
    return {"image": imgs}


def detections(reg: np.ndarray, cls: np.ndarray, min_score: float = 0.05, max_out: int = 50):
    """Per image: (K, 4) boxes in input pixels and (K,) scores after NMS, best first."""
    boxes = decode(reg) * SIZE
    scores = 1 / (1 + np.exp(-np.clip(np.asarray(cls, np.float32)[..., 0], -30, 30)))
    out = []
    for b, s in zip(boxes, scores):
        ok = s >= min_score
        b, s = b[ok], s[ok]
        keep = nms(b, s, 0.3, max_out)
        out.append((b[keep], s[keep]))
    return out


def operating_threshold(outputs: dict[str, np.ndarray], es: EvalSet, min_precision: float = 0.95) -> float:
    """The lowest score threshold at which precision stays >= ``min_precision`` (the most recall), on ``es``."""
    grid = np.round(np.arange(0.1, 0.951, 0.025), 3)
    ok = [t for t in grid if score(outputs, es, float(t))["precision"] >= min_precision]
    return float(min(ok)) if ok else float(grid[-1])


def score(outputs: dict[str, np.ndarray], es: EvalSet, threshold: float | None = None) -> dict[str, float]:
    threshold = THRESHOLD if threshold is None else threshold
    reg = np.asarray(outputs["regressors"], np.float32).reshape(len(es), 896, 4)
    cls = np.asarray(outputs["classificators"], np.float32).reshape(len(es), 896, 1)
    dets = detections(reg, cls)
    recs = []            # (score, is true positive, gt is small)
    n_gt, n_small = 0, 0
    for (b, s), gt in zip(dets, es.extra["boxes"]):
        gt = np.asarray(gt, np.float32).reshape(-1, 4)
        small = np.maximum(gt[:, 2] - gt[:, 0], gt[:, 3] - gt[:, 1]) < SMALL_PX
        n_gt += len(gt)
        n_small += int(small.sum())
        used = np.zeros(len(gt), bool)
        ov = iou(b, gt) if len(gt) and len(b) else np.zeros((len(b), len(gt)))
        for i in range(len(b)):
            j = int(ov[i].argmax()) if len(gt) else -1
            tp = j >= 0 and ov[i, j] >= IOU_MATCH and not used[j]
            if tp:
                used[j] = True
            recs.append((float(s[i]), tp, bool(small[j]) if tp else False))
    recs.sort(key=lambda r: -r[0])
    sc = np.array([r[0] for r in recs])
    tp = np.array([r[1] for r in recs], bool)
    ctp = np.cumsum(tp)
    recall = ctp / max(n_gt, 1)
    precision = ctp / np.arange(1, len(tp) + 1) if len(tp) else np.zeros(0)
    # all-point interpolated AP
    mp = np.concatenate([[0], precision, [0]])
    mr = np.concatenate([[0], recall, [recall[-1] if len(recall) else 0]])
    mp = np.maximum.accumulate(mp[::-1])[::-1]
    ap = float(np.sum((mr[1:] - mr[:-1]) * mp[1:]))
    at = sc >= threshold
    r_at = float(tp[at].sum() / max(n_gt, 1))
    p_at = float(tp[at].sum() / max(at.sum(), 1))
    big_tp = np.array([r[1] and not r[2] for r in recs], bool)
    r_big = float(big_tp[at].sum() / max(n_gt - n_small, 1))
    ok95 = precision >= 0.95
    return {"ap": ap, "recall": r_at, "precision": p_at, "threshold": threshold,
            "recall_at_p95": float(recall[ok95].max()) if ok95.any() else 0.0,
            "recall_large": r_big, "n_faces": n_gt, "n_small": n_small, "avg": 100.0 * (1.0 - ap)}


def predict(model, images: np.ndarray, batch: int = 32) -> dict[str, np.ndarray]:
    model.eval()
    regs, clss = [], []
    with torch.inference_mode():
        for i in range(0, len(images), batch):
            r, c = model(torch.from_numpy(np.ascontiguousarray(images[i:i + batch], np.float32)))
            regs.append(r.numpy())
            clss.append(c.numpy())
    return {"regressors": np.concatenate(regs), "classificators": np.concatenate(clss)}


def spec(name, build, weights, description) -> ModelSpec:
    return ModelSpec(name=name, build=build, inputs=INPUTS, outputs=OUTPUTS, weights=weights, channel_last=True,
                     accuracy_resolution=ACCURACY_RESOLUTION,
                     calibration=calibration, eval_set=make_eval_set, score=score, description=description,
                     task="detector")


@register_model("detector")
def detector() -> ModelSpec:
    return spec("detector", lambda: FaceDetector(DetectorConfig()), WEIGHTS_DIR / "detector.pt",
                "BlazeFace-like face detector, 128x128 picture -> 896 anchors (shipped weights)")
