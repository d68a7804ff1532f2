"""How much of the photo disagreement is definition: MediaPipe's landmark model on OUR renders, per region.

    python research/definition_gap.py [--n 64] [--weights W.pt] [--out reports/definition_gap]

Our landmarks are ICT-FaceKit vertices registered to MediaPipe's canonical mesh (``research/register_topology.py``);
MediaPipe's model learnt its own placement of the same 478 points from its own data. Where the two placements
differ, no amount of realism closes the gap on real photos. On the VALIDATION split's plain renders (tracked
crops, clean), per region of the 146 blendshape-input points (``photo_regions.regions``): the mean distance to the
render's true points of MediaPipe's prediction and of ours (% IOD), and the signed radial offset (the mean of
|p - c| - |t - c| over the region's points, c the centroid of the true 146 points, % IOD; > 0: outside the true
points). The same radial offset of our points against MediaPipe's on the 14 photo views
(``research/photo_regions.py``'s views). And the mouth's width (corners 61-291): MediaPipe's minus the truth on
the renders, ours minus MediaPipe's on the photos. Last, how far our points at the 68-point map's indices sit from
ICT's own 68 landmark vertices (the labelled photos' definition) on the neutral head. A region whose MediaPipe-on-renders offset mirrors ours-on-photos
(opposite sign, like size) disagrees by definition there, not by domain.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def radial(p: np.ndarray, t: np.ndarray, idx: np.ndarray, centre: np.ndarray, iod: float) -> float:
    """Mean over ``idx`` of |p - centre| - |t - centre| (2D), % of ``iod``."""
    r = lambda q: np.linalg.norm(q[idx, :2] - centre, axis=1)  # noqa: E731
    return float((r(p) - r(t)).mean() / iod * 100)


def region_stats(pred: np.ndarray, true: np.ndarray, groups: dict) -> dict[str, dict[str, float]]:
    """Per region: mean distance and signed radial offset of ``pred`` from ``true`` (one face), % of true IOD."""
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, subset146
    iod = float(np.linalg.norm(true[LEFT_EYE_OUTER, :2] - true[RIGHT_EYE_OUTER, :2]))
    centre = true[subset146(), :2].mean(0)
    d = np.linalg.norm(pred[:, :2] - true[:, :2], axis=1) / iod * 100
    return {k: {"dist": float(d[idx].mean()), "radial": radial(pred, true, idx, centre, iod)} for k, idx in groups.items()}


MOUTH = (61, 291)   # the mouth corners


def width_diff(pred: np.ndarray, true: np.ndarray) -> float:
    """Mouth width (corner to corner) of ``pred`` minus that of ``true``, % of true IOD."""
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER
    iod = float(np.linalg.norm(true[LEFT_EYE_OUTER, :2] - true[RIGHT_EYE_OUTER, :2]))
    w = lambda p: float(np.linalg.norm(p[MOUTH[0], :2] - p[MOUTH[1], :2]))  # noqa: E731
    return (w(pred) - w(true)) / iod * 100


def map68_offset() -> float:
    """Mean 2D (frontal) distance, % IOD, on ICT's neutral head, between our points at the 68-point map's indices
    (``multipie68_to_mediapipe.json``) and ICT's own 68 landmark vertices, over the 51 inner points (no jaw)."""
    import json as js

    from models.face import ict
    from models.face.registration import OUT
    from models.face.topology import LEFT_EYE_OUTER, RIGHT_EYE_OUTER
    from models.paths import data_dir
    z, neutral = np.load(OUT), ict.load_ict()["neutral"]
    p478 = (neutral[z["vertices"]] * z["bary"][..., None]).sum(1)
    m = js.loads((data_dir() / "mediapipe-face" / "multipie68_to_mediapipe.json").read_text())
    ict68 = neutral[np.asarray(ict.vertex_indices()["idx_to_landmark_verts"])]
    iod = np.linalg.norm(p478[LEFT_EYE_OUTER, :2] - p478[RIGHT_EYE_OUTER, :2])
    d = np.linalg.norm(p478[np.asarray(m["mediapipe_index_of_multipie68"])][:, :2] - ict68[:, :2], axis=1)
    return float(d[17:].mean() / iod * 100)


def mean_over(stats: list[dict]) -> dict[str, dict[str, float]]:
    return {k: {m: float(np.median([s[k][m] for s in stats])) for m in ("dist", "radial")} for k in stats[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--weights", help="landmark weights (default: shipped)")
    ap.add_argument("--out", type=Path, default=Path("reports/definition_gap"))
    a = ap.parse_args()
    import torch

    import photo_agreement as pa
    from photo_regions import regions
    from models.landmarks.task import VAL_SEED_OFFSET, predict, render_set
    from models.registry import load_model
    torch.set_num_threads(1)
    det, mp = pa.mediapipe_models()
    model = load_model("landmarks", a.weights)
    groups = regions()
    imgs, lms = render_set(a.n, VAL_SEED_OFFSET, augment=False, tracked=True)
    ours = predict(model, imgs)
    theirs = np.stack([mp(imgs[i:i + 1]) for i in range(len(imgs))])
    renders = {"mediapipe vs truth": mean_over([region_stats(theirs[i], lms[i], groups) for i in range(len(imgs))]),
               "ours vs truth": mean_over([region_stats(ours[i], lms[i], groups) for i in range(len(imgs))])}
    widths = {"renders: mediapipe - truth": float(np.median([width_diff(theirs[i], lms[i]) for i in range(len(imgs))])),
              "renders: ours - truth": float(np.median([width_diff(ours[i], lms[i]) for i in range(len(imgs))]))}
    photo, photo_w = [], []
    for name, kind, img, box in pa.face_views(det):
        ref = pa.two_passes(mp, img, box)
        pred = pa.two_passes(lambda x: predict(model, x)[0], img, box)
        photo.append(region_stats(pred, ref, groups))
        photo_w.append(width_diff(pred, ref))
    widths["photos: ours - mediapipe"] = float(np.median(photo_w))
    widths["map68_vs_ict68"] = map68_offset()
    res = {"n_renders": a.n, "n_views": len(photo), "renders": renders, "photos: ours vs mediapipe": mean_over(photo),
           "mouth_width_diff": widths}
    lines = ["| region | renders: MediaPipe to truth, dist / radial | renders: ours to truth, dist / radial | "
             "photos: ours to MediaPipe, dist / radial |", "|---|---:|---:|---:|"]
    for k in groups:
        cell = lambda s: f"{s[k]['dist']:.2f} / {s[k]['radial']:+.2f}"  # noqa: E731
        lines.append(f"| {k} | {cell(renders['mediapipe vs truth'])} | {cell(renders['ours vs truth'])} | "
                     f"{cell(res['photos: ours vs mediapipe'])} |")
    lines += ["", "Mouth width (points 61-291), median difference, % IOD: " + ", ".join(
        f"{k} {v:+.2f}" for k, v in widths.items() if k != "map68_vs_ict68"),
              "", f"Our points at the 68-point map's indices vs ICT's 68 landmark vertices (neutral head, 51 inner "
              f"points): {widths['map68_vs_ict68']:.2f} % IOD"]
    table = "\n".join(lines)
    print(table)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    a.out.with_suffix(".md").write_text(f"# Definition gap (`python research/definition_gap.py --n {a.n}`)\n\n"
                                        f"Medians over {a.n} validation renders and {len(photo)} photo views; % IOD.\n\n"
                                        + table + "\n")


if __name__ == "__main__":
    main()
