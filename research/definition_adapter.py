"""Our blendshape model behind MediaPipe's landmark model: how much the two landmark definitions cost, and a fix.

    python research/definition_adapter.py [--fit 768] [--n 256] [--out reports/definition_adapter]

Our blendshape model learnt our landmark definition (ICT vertices registered to MediaPipe's mesh); MediaPipe's
landmark model places the same 146 points its own way (``research/definition_gap.py``). Fed MediaPipe's points, our
blendshape model reads the offsets as expressions. On renders, where the true coefficients are known: the
blendshape model on the true points, on our landmark model's, on MediaPipe's, and on MediaPipe's mapped into our
definition by an adapter fitted on other renders (``--fit``, their own seeds; ``models.blendshapes.definition``): a
per-point mean offset, or a ridge-regressed linear map, in a frame centred on the points' mean and scaled by their
eye-corner distance. Scored
against the true coefficients (mean absolute error over the 51 scores, Pearson r over faces x scores); VALIDATION
split, plain looks, tracked crops. On the photos (``research/photo_blendshapes.py``' 14 views): agreement with
MediaPipe's own pipeline with and without the adapter.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", type=int, default=768, help="renders the adapters are fitted on")
    ap.add_argument("--n", type=int, default=256, help="validation renders scored")
    ap.add_argument("--out", type=Path, default=Path("reports/definition_adapter"))
    a = ap.parse_args()
    import torch

    import photo_agreement as pa
    from photo_blendshapes import versus
    from harness.imports.baselines import locate
    from models.blendshapes.definition import DefinitionAdapter, fit_points
    from models.face.topology import blendshape_names, subset146
    from models.landmarks.task import VAL_SEED_OFFSET, predict, render_batch, render_set
    from models.registry import load_model
    torch.set_num_threads(2)
    sub = subset146()
    det, mp = pa.mediapipe_models()
    mp_bs = pa.TFLite(locate().path("blendshapes"))
    lm_model, bs_model = load_model("landmarks"), load_model("blendshapes")
    keep = [i for i, n in enumerate(blendshape_names()) if n != "_neutral"]

    def ours_bs(pts: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return np.clip(bs_model(torch.from_numpy(np.ascontiguousarray(pts, np.float32)))[0].numpy(), 0, 1)[:, keep]

    def mediapipe_points(imgs):
        return np.stack([mp(imgs[i:i + 1])[sub, :2] for i in range(len(imgs))])

    fit_theirs, fit_true = fit_points(mp, a.fit)
    adapters = {k: DefinitionAdapter(k).fit(fit_theirs, fit_true) for k in ("offset", "linear")}
    imgs, lms = render_set(a.n, VAL_SEED_OFFSET, augment=False, tracked=True)
    coeffs = render_batch(a.n, VAL_SEED_OFFSET).coeffs.numpy()
    truth = coeffs[:, keep]
    theirs = mediapipe_points(imgs)
    inputs = {"true landmarks": lms[:, sub, :2], "our landmark model": predict(lm_model, imgs)[:, sub, :2],
              "MediaPipe's landmark model": theirs,
              "MediaPipe's, offset adapter": adapters["offset"](theirs),
              "MediaPipe's, linear adapter": adapters["linear"](theirs)}
    renders = {}
    for k, pts in inputs.items():
        pred = ours_bs(pts)
        renders[k] = {"mae": float(np.abs(pred - truth).mean()),
                      "pearson_r": float(np.corrcoef(pred.ravel(), truth.ravel())[0, 1])}
    photo = {"ours": [], "mediapipe": [], "mediapipe landmarks -> our blendshapes": [],
             "mediapipe landmarks -> offset adapter -> our blendshapes": [],
             "mediapipe landmarks -> linear adapter -> our blendshapes": []}
    for name, kind, img, box in pa.face_views(det):
        p_o = pa.blendshape_points(lambda x: predict(lm_model, x)[0], img, box)
        p_m = pa.blendshape_points(mp, img, box)
        photo["ours"].append(ours_bs(p_o)[0])
        photo["mediapipe"].append(np.clip(np.asarray(mp_bs(p_m)[0]).reshape(-1), 0, 1)[keep])
        photo["mediapipe landmarks -> our blendshapes"].append(ours_bs(p_m)[0])
        for k in ("offset", "linear"):
            photo[f"mediapipe landmarks -> {k} adapter -> our blendshapes"].append(ours_bs(adapters[k](p_m))[0])
    ref = np.asarray(photo.pop("mediapipe"))
    photos = {k: versus(v, ref) for k, v in photo.items()}
    res = {"fit": a.fit, "n": a.n, "views": len(ref), "renders": renders, "photos_vs_mediapipe": photos}
    lines = [f"# Our blendshape model behind MediaPipe's landmarks (`python research/definition_adapter.py --fit "
             f"{a.fit} --n {a.n}`)", "", f"Validation renders (n = {a.n}), our blendshape model's 51 scores against "
             "the true coefficients:", "", "| landmarks fed to our blendshape model | MAE | Pearson r |", "|---|---:|---:|"]
    lines += [f"| {k} | {v['mae']:.3f} | {v['pearson_r']:.2f} |" for k, v in renders.items()]
    lines += ["", f"Photos ({len(ref)} views): against MediaPipe's own pipeline", "",
              "| pipeline | Pearson r | mean abs diff |", "|---|---:|---:|"]
    lines += [f"| {k} | {v['pearson_r']:.2f} | {v['mean_abs_diff']:.3f} |" for k, v in photos.items()]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
