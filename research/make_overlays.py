"""The two overlay pictures of the README: a held-out render and scikit-image's astronaut.

    python research/make_overlays.py [--out reports]

Both go through the same path as ``blendbench run IMAGE`` (harness.pipeline, shipped weights, torch):
- ``landmarks_render.png``: held-out render 0 of the landmark model's eval set (seed 0, clean), the whole
  256x256 render as the crop; prints that render's MNE against its true landmarks.
- ``landmarks_astronaut.png``: the astronaut with the face box 170,60,300,200 (as
  ``blendbench run astronaut.png --box 170,60,300,200``).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

ASTRONAUT_BOX = (170, 60, 300, 200)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports"))
    a = ap.parse_args()
    import skimage.data

    from harness.pipeline import Pipeline, overlay, save_png
    from models.landmarks.task import make_eval_set
    from models.face.mne import mne
    from models.face.topology import subset146

    es = make_eval_set(1, 0, False)
    img = (es.inputs["image"][0] * 255).round().astype(np.uint8)
    res = Pipeline(box=(0, 0, 256, 256), margin=1.0)(img)
    sub = subset146()
    m = mne(torch.from_numpy(np.asarray(res.landmarks, np.float32)[None, sub, :2]),
            torch.from_numpy(es.extra["landmarks"][:1, sub, :2]))
    print(f"{save_png(a.out / 'landmarks_render.png', overlay(img, res.landmarks, res.crop))}: "
          f"held-out render 0, MNE avg {m['avg']:.2f} % (lips {m['lips']:.2f}, eyes {m['eyes']:.2f})")
    astro = skimage.data.astronaut()
    res = Pipeline(box=ASTRONAUT_BOX)(astro)
    top = res.top(3)
    print(f"{save_png(a.out / 'landmarks_astronaut.png', overlay(astro, res.landmarks, res.crop))}: "
          f"astronaut, box {ASTRONAUT_BOX}; top blendshapes " + ", ".join(f"{k} {v:.2f}" for k, v in top))


if __name__ == "__main__":
    main()
