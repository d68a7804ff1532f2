"""The group-photo check: a composed picture of six people, faces 40-70 px IOD, through ``blendbench run``.

    python scripts/group_photo.py [--out reports/group_photo] [--max-faces 10] [--detector NAME|FILE]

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

import cv2
import numpy as np

SEED = 9_100_003
IODS = (40.0, 46.0, 52.0, 58.0, 64.0, 70.0)
SIZE = (1280, 860)


def compose(rng: np.random.Generator, seed: int = SEED, iods=IODS, background: str = "motorcycle_left.png"):
    """(picture, truth) of len(iods) heads rendered for ``seed`` on scikit-image's ``background``."""
    import skimage.data
    import torch

    from models.detector.data import face_box
    from models.face.data_engine import shared_engine
    from models.landmarks.appearance import LookConfig, render_samples
    from models.landmarks.task import default_renderer
    w, h = SIZE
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
    pic, truth = compose(np.random.default_rng(SEED))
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
    doc = {"picture": str(a.out.with_suffix(".png")), "size": SIZE, "seed": SEED, "detector": a.detector,
           "max_faces": a.max_faces, "faces": rows, "extra_detections": extra,
           "found": sum(r["found"] for r in rows), "true_faces": len(rows)}
    a.out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
    for r in rows:
        print(r)
    print(f"found {doc['found']} of {len(rows)} faces, {len(extra)} extra detection(s)")


if __name__ == "__main__":
    main()
