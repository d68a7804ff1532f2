"""The group-photo check: a composed picture of six people, faces 40-70 px IOD, through ``blendbench run``.

    python research/group_photo.py [--out reports/group_photo] [--max-faces 10] [--detector NAME|FILE]

No unlabelled group photo ships in any installed package, so the picture is composed: six held-out heads
(rendered for this check with the realism look, seed ``SEED``: not training renders) pasted by their
coverage onto scikit-image's motorcycle picture (no faces), scaled to inter-ocular distances spread over
40-70 px, in two rows, then a q85 JPEG round trip. ``OUT.png`` is the picture (so ``blendbench run OUT.png
--max-faces 10`` reproduces it), ``OUT.landmarks.png`` the overlay, ``OUT.json`` the truth and the result:
each true face matched to a detection (IoU >= 0.5 of the landmark-extent boxes), extra detections, and each
face's MNE (146 points, % of its true IOD) after the pipeline's two landmark passes.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import sys

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from models.detector.photos import PICTURE, group_photo  # noqa: E402

SEED = 9_100_003
IODS = (40.0, 46.0, 52.0, 58.0, 64.0, 70.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/group_photo"))
    ap.add_argument("--max-faces", type=int, default=10)
    ap.add_argument("--detector", default="detector")
    a = ap.parse_args()
    import torch

    from harness.pipeline import Pipeline, overlay_faces, save_png
    from models.detector.anchors import iou
    from models.face.topology import subset146
    torch.set_num_threads(1)
    pic, truth = group_photo(np.random.default_rng(SEED), SEED, IODS)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    save_png(a.out.with_suffix(".png"), pic)
    faces = Pipeline(detector=a.detector).faces(pic, a.max_faces)
    save_png(Path(f"{a.out}.landmarks.png"), overlay_faces(pic, faces, max_side=1280))
    gt = np.array([t["box"] for t in truth], np.float32)
    det = np.array([f.box for f in faces], np.float32).reshape(-1, 4)
    ov = iou(det, gt) if len(det) else np.zeros((0, len(gt)))
    sub = subset146()
    rows, used = [], set()
    for j, t in enumerate(truth):
        i = int(ov[:, j].argmax()) if len(det) else -1
        hit = i >= 0 and ov[i, j] >= 0.5 and i not in used
        row = {"iod_px": t["iod_px"], "found": bool(hit), "iou": float(ov[i, j]) if i >= 0 else 0.0}
        if hit:
            used.add(i)
            d = np.linalg.norm(faces[i].landmarks[sub, :2] - t["landmarks"][sub, :2], axis=1)
            row.update(score=faces[i].score, mne146=float(d.mean() / t["iod_px"] * 100))
        rows.append(row)
    extra = [{"box": list(faces[i].box), "score": faces[i].score} for i in range(len(faces)) if i not in used]
    doc = {"picture": str(a.out.with_suffix(".png")), "size": PICTURE, "seed": SEED, "detector": a.detector,
           "max_faces": a.max_faces, "faces": rows, "extra_detections": extra,
           "found": sum(r["found"] for r in rows), "true_faces": len(rows)}
    a.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    for r in rows:
        print(r)
    print(f"found {doc['found']} of {len(rows)} faces, {len(extra)} extra detection(s)")


if __name__ == "__main__":
    main()
