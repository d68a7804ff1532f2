"""The whole pipeline on the unlabelled photos: our blendshape scores against MediaPipe's, and where they part.

    python research/photo_blendshapes.py [--out reports/photo_blendshapes]

The astronaut's and grace_hopper's 14 views of ``research/photo_agreement.py`` (MediaPipe's face box for every
pipeline, two landmark passes). Four pipelines, landmark model -> blendshape model: ours -> ours (the product; also
with each landmark pass mirror averaged, what ``blendbench run`` does on a picture),
MediaPipe's -> MediaPipe's (the reference), and the two crossings, which split a disagreement between the two
stages: MediaPipe's landmarks -> our blendshape model (ours' blendshape model alone), ours -> MediaPipe's
(our landmarks alone). Per pipeline against the reference, over views x the 51 scores (no _neutral): Pearson r and
the mean absolute difference; and the blendshapes the product disagrees on most. No labels: MediaPipe is a second
opinion, not the truth.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/photo_blendshapes"))
    a = ap.parse_args()
    import torch

    import photo_agreement as pa
    from harness.imports.baselines import locate
    from harness.pipeline import Stage
    from models.face.topology import blendshape_names
    from models.landmarks.task import predict
    from models.registry import load_model
    torch.set_num_threads(1)
    det, mp_lm = pa.mediapipe_models()
    mp_bs_file = pa.TFLite(locate().path("blendshapes"))
    model = load_model("landmarks")
    ours_bs = Stage("blendshapes")
    from models.landmarks.mirror import mirror_average
    landmarks = {"ours": lambda x: predict(model, x)[0], "mediapipe": mp_lm,
                 "ours, mirror averaged": lambda x: mirror_average(lambda b: predict(model, b), x)[0]}
    blends = {"ours": lambda p: np.asarray(ours_bs(p)[0]).reshape(-1),
              "mediapipe": lambda p: np.asarray(mp_bs_file(p)[0]).reshape(-1)}
    kinds = {"ours": ("ours", "ours"), "mediapipe": ("mediapipe", "mediapipe"),
             "ours, mirror averaged (blendbench run)": ("ours, mirror averaged", "ours"),
             "mediapipe landmarks -> our blendshapes": ("mediapipe", "ours"),
             "our landmarks -> mediapipe blendshapes": ("ours", "mediapipe")}
    all_names = blendshape_names()
    keep = [i for i, n in enumerate(all_names) if n != "_neutral"]
    names = [all_names[i] for i in keep]
    scores = {k: [] for k in kinds}
    views = []
    for name, kind, img, box in pa.face_views(det):
        views.append(f"{name} {kind}")
        pts = {k: pa.blendshape_points(f, img, box) for k, f in landmarks.items()}
        for k, (lm_k, bs_k) in kinds.items():
            scores[k].append(np.clip(blends[bs_k](pts[lm_k]), 0, 1)[keep])
    s = {k: np.asarray(v) for k, v in scores.items()}
    ref = s["mediapipe"]
    res = {"views": views, "n_scores": len(names), "pipelines": {}}
    for k, v in s.items():
        if k == "mediapipe":
            continue
        res["pipelines"][k] = versus(v, ref)
    res["worst"] = {k: worst(s[k], ref, names) for k in ("ours", "mediapipe landmarks -> our blendshapes")}
    res["scores"] = {k: v.round(4).tolist() for k, v in s.items()}
    lines = ["# The pipeline's blendshapes on the photos (`python research/photo_blendshapes.py`)", "",
             f"{len(views)} views of the astronaut and grace_hopper; against MediaPipe's pipeline, over views x "
             f"{len(names)} scores.", "", "| pipeline (landmarks -> blendshapes) | Pearson r | mean abs diff |",
             "|---|---:|---:|"]
    lines += [f"| {k} | {v['pearson_r']:.2f} | {v['mean_abs_diff']:.3f} |" for k, v in res["pipelines"].items()]
    for k, ws in res["worst"].items():
        lines += ["", f"| blendshape ({k}) | mean abs diff | its mean | MediaPipe's mean |", "|---|---:|---:|---:|"]
        lines += [f"| {w['blendshape']} | {w['mean_abs_diff']:.3f} | {w['mean']:.3f} | {w['mediapipe_mean']:.3f} |"
                  for w in ws]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def versus(v, ref: np.ndarray) -> dict[str, float]:
    """Pearson r over all scores and their mean absolute difference, ``v`` (views x scores) against ``ref``."""
    v = np.asarray(v)
    return {"pearson_r": float(np.corrcoef(v.ravel(), ref.ravel())[0, 1]), "mean_abs_diff": float(np.abs(v - ref).mean())}


def worst(v: np.ndarray, ref: np.ndarray, names: list[str], k: int = 8) -> list[dict]:
    """The ``k`` blendshapes of ``v`` (views x scores) farthest from ``ref`` on average."""
    gap = np.abs(v - ref).mean(0)
    return [{"blendshape": names[i], "mean_abs_diff": float(gap[i]), "mean": float(v[:, i].mean()),
             "mediapipe_mean": float(ref[:, i].mean())} for i in np.argsort(-gap)[:k]]


if __name__ == "__main__":
    main()
