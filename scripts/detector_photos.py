"""Face detectors on composed group photos: recall / precision per detector x tile levels x threshold.

    python scripts/detector_photos.py [--split val|test] [--n 12] [--detectors detector,mediapipe]
                                      [--json reports/detector_photos_val.json]

A photo is ``scripts/group_photo.py``'s composition (1280 x 860, a q85 JPEG round trip) with 4-6 held-out heads
(realism look) at inter-ocular distances drawn from 30-80 px on a scikit-image picture without people. The
splits differ in seeds and in backgrounds: ``val`` (seeds 9_200_000 + i; motorcycle_right, coffee, rocket)
is where the tile levels and the threshold are chosen; ``test`` (seeds 9_300_000 + i; chelsea, hubble_deep_field,
gravel, brick) is scored once with the choice; the acceptance photo (``reports/group_photo.png``) is apart
from both. A detection is a true positive when its IoU with an unmatched true box (the landmarks' extent,
``models.detector.data.face_box``) is >= 0.5, greedily by score.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SPLITS = {"val": (9_200_000, ("motorcycle_right.png", "coffee.png", "rocket.jpg")),
          "test": (9_300_000, ("chelsea.png", "hubble_deep_field.jpg", "gravel.png", "brick.png"))}
THRESHOLDS = (0.5, 0.55, 0.6, 0.625, 0.65, 0.7, 0.75, 0.8)


def photos(split: str, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from group_photo import compose
    base, backgrounds = SPLITS[split]
    out = []
    for i in range(n):
        rng = np.random.default_rng(base + i)
        iods = tuple(float(x) for x in rng.uniform(30, 80, int(rng.integers(4, 7))))
        pic, truth = compose(rng, seed=base + i, iods=iods, background=backgrounds[i % len(backgrounds)])
        out.append((pic, np.array([t["box"] for t in truth], np.float32)))
    return out


def match(det: list, gt: np.ndarray, thr: float) -> tuple[int, int, int]:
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=sorted(SPLITS), default="val")
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--detectors", default="detector,mediapipe")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    import torch

    from harness.pipeline.detect import DetectorStage
    from models.detector.detect import FINE, LEVELS
    torch.set_num_threads(1)
    shots = photos(a.split, a.n)
    n_faces = sum(len(g) for _, g in shots)
    res = []
    for name in a.detectors.split(","):
        stage = DetectorStage(name, None if name == "detector" else "litert")
        for label, levels in (("3x3 halves", LEVELS), ("+ 7x7 quarters", FINE)):
            dets = [stage(pic, 12, threshold=min(THRESHOLDS), levels=levels) for pic, _ in shots]
            for thr in THRESHOLDS:
                tp, fp, fn = map(sum, zip(*(match(d, g, thr) for d, (_, g) in zip(dets, shots))))
                row = {"detector": name, "tiles": label, "threshold": thr, "tp": tp, "fp": fp, "missed": fn,
                       "recall": round(tp / n_faces, 3), "precision": round(tp / max(1, tp + fp), 3)}
                res.append(row)
                print(f"{name:10s} {label:15s} thr {thr:.2f}: recall {row['recall']:.3f} precision "
                      f"{row['precision']:.3f} (tp {tp}, fp {fp}, missed {fn})", flush=True)
    doc = {"split": a.split, "photos": a.n, "faces": n_faces, "rows": res}
    if a.json:
        a.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
