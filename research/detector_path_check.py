"""Recall / precision of the picture path's detector on the held-out composed group photos, as `blendbench run
--max-faces 12` searches them: the shipped picture threshold, the tile levels ``picture_levels`` picks (1280 px:
the whole view, 3x3 halves and 7x7 quarters), mirrored views, up to 12 faces a photo.

    python research/detector_path_check.py [--split test] [--n 24] [--detectors detector,FILE.tflite] [--json F]

``detector`` is the registered torch detector; a .tflite / .onnx file runs on LiteRT / ONNX Runtime (the file
``blendbench run`` ships, e.g. ``.cache/shipped/detector/tflite_fp32.tflite``). Only the calls both the code of
today and of before a change have (``DetectorStage(ref, backend)(picture, 12)`` and ``scores_at``), so the same
script scores a checkout of either (run it with that checkout first on ``sys.path``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="test")
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--detectors", default="detector")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    import torch

    from harness.pipeline.detect import DetectorStage
    from models.detector.photos import photos, scores_at
    from models.detector.task import PICTURE_THRESHOLD
    torch.set_num_threads(1)
    shots = photos(a.split, a.n)
    rows = []
    for name in a.detectors.split(","):
        stage = DetectorStage(name, None)
        dets = [stage(pic, 12) for pic, _ in shots]
        row = {"detector": name, "split": a.split, "photos": a.n, "threshold": PICTURE_THRESHOLD,
               **scores_at(dets, shots, PICTURE_THRESHOLD)}
        rows.append(row)
        print(f"{name}: recall {row['recall']:.3f} precision {row['precision']:.3f} (tp {row['tp']}, fp {row['fp']}, "
              f"missed {row['missed']}) at {PICTURE_THRESHOLD}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
