"""Where our landmarks and MediaPipe's part on the unlabelled photos: per region, and the mouth's opening and width.

    python research/photo_regions.py [--weights W.pt] [--out reports/photo_regions]

The astronaut's and grace_hopper's 14 views of ``research/photo_agreement.py`` (same MediaPipe box, both models'
own second pass), the camera-man left out. Per region of the 146 blendshape-input points (lips, eye contours,
irises, brows, nose, face oval; the eye contours without the irises, unlike ``regions146().eyes``): median over the views of the mean distance to MediaPipe's points, % of
MediaPipe's IOD. Per view: the inner lips' gap (points 13-14) and the mouth's width (61-291) by each model, %
IOD: a mouth one model reads open and the other closed shows there, not in a mean.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

GAP, WIDTH = (13, 14), (61, 291)


def regions() -> dict[str, np.ndarray]:
    """MediaPipe indices of the 146 subset per region (the rest of the subset is the face oval)."""
    from models.face.topology import connections, subset146
    c = connections()
    sub = set(map(int, subset146()))
    pick = lambda *names: sub & {i for n in names for e in c[n] for i in e}  # noqa: E731
    out = {"lips": pick("FACEMESH_LIPS"), "eye contours": pick("FACEMESH_LEFT_EYE", "FACEMESH_RIGHT_EYE"),
           "irises": sub & set(range(468, 478)), "brows": pick("FACEMESH_LEFT_EYEBROW", "FACEMESH_RIGHT_EYEBROW"),
           "nose": pick("FACEMESH_NOSE"), "face oval": pick("FACEMESH_FACE_OVAL")}
    return {k: np.array(sorted(v)) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", help="landmark weights (default: shipped)")
    ap.add_argument("--out", type=Path, default=Path("reports/photo_regions"))
    a = ap.parse_args()
    import torch

    import photo_agreement as pa
    from models.landmarks.task import predict
    from models.registry import load_model
    torch.set_num_threads(1)
    det, mp = pa.mediapipe_models()
    model = load_model("landmarks", a.weights)
    groups = regions()
    views = []
    for name, kind, img, box in pa.face_views(det):
        ref = pa.two_passes(mp, img, box)
        ours = pa.two_passes(lambda x: predict(model, x)[0], img, box)
        d, iod = pa.point_distances(ours, ref)
        span = lambda p, ij: float(np.linalg.norm(p[ij[0], :2] - p[ij[1], :2]) / iod * 100)  # noqa: E731
        views.append({"photo": name, "view": kind, **{g: float(d[i].mean()) for g, i in groups.items()},
                      "gap_ours": span(ours, GAP), "gap_mediapipe": span(ref, GAP),
                      "width_ours": span(ours, WIDTH), "width_mediapipe": span(ref, WIDTH)})
    summary = {g: float(np.median([v[g] for v in views])) for g in groups}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps({"weights": a.weights or "shipped", "points": {
        g: len(i) for g, i in groups.items()}, "median": summary, "views": views}, indent=1))
    lines = ["| region (points) | median % IOD to MediaPipe |", "|---|---:|"]
    lines += [f"| {g} ({len(groups[g])}) | {summary[g]:.2f} |" for g in groups]
    lines += ["", "| photo | view | inner lips' gap, ours / MediaPipe | mouth width, ours / MediaPipe |", "|---|---|---:|---:|"]
    lines += [f"| {v['photo']} | {v['view']} | {v['gap_ours']:.1f} / {v['gap_mediapipe']:.1f} | "
              f"{v['width_ours']:.1f} / {v['width_mediapipe']:.1f} |" for v in views]
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
