"""Face detectors on composed group photos: recall / precision per detector x tile levels x threshold.

    python research/detector_photos.py [--split val|test] [--n 12] [--detectors detector,mediapipe]
                                      [--json reports/detector_photos_val.json]

A photo is ``models/detector/photos.py``'s composition (1280 x 860, a q85 JPEG round trip) with 4-6 held-out heads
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from models.detector.photos import SPLITS, photos, scores_at  # noqa: E402

THRESHOLDS = (0.5, 0.55, 0.6, 0.625, 0.65, 0.7, 0.75, 0.8)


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
                row = {"detector": name, "tiles": label, **scores_at(dets, shots, thr)}
                res.append(row)
                print(f"{name:10s} {label:15s} thr {thr:.2f}: recall {row['recall']:.3f} precision "
                      f"{row['precision']:.3f} (tp {row['tp']}, fp {row['fp']}, missed {row['missed']})", flush=True)
    doc = {"split": a.split, "photos": a.n, "faces": n_faces, "rows": res}
    if a.json:
        a.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
