"""A picture of each realism factor: validation renders as ``research/realism_factors.py --split val`` scores them.

    python research/factor_examples.py [--n 6] [--out reports/factor_examples.jpg]

One row per factor (the plain look first, then each of ``LookConfig.FACTORS`` alone, then the wide poses), ``--n``
tracked crops per row with the camera artefacts, the row's name written on its first picture. A factor drawn on
some renders only (hair in 35 %, glasses in 20 %, ...) shows the renders it changed first, out of 3 x ``--n``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--size", type=int, default=160, help="pixels per picture")
    ap.add_argument("--out", type=Path, default=Path("reports/factor_examples.jpg"),
                    help="a .jpg (quality 90) or a .png")
    a = ap.parse_args()
    from harness.pipeline import save_png
    from models.landmarks.appearance import LookConfig
    from models.landmarks.task import VAL_SEED_OFFSET, render_set
    from models.landmarks.train import wide_engine
    rows = [("plain", {})] + [(f, {"look": LookConfig.preset("real", f)}) for f in LookConfig.FACTORS if f != "crop_out"]
    rows += [("wide poses", {"engine": wide_engine()})]
    strips, plain = [], None
    for name, kw in rows:
        imgs, _ = render_set(3 * a.n, VAL_SEED_OFFSET, augment=True, tracked=True, **kw)
        plain = imgs if plain is None else plain
        changed = np.abs(imgs - plain).max(axis=(1, 2, 3)) > 0.1
        imgs = imgs[np.argsort(~changed, kind="stable")[:a.n]]
        pics = [cv2.resize(np.round(im * 255).astype(np.uint8), (a.size, a.size), interpolation=cv2.INTER_AREA)
                for im in imgs]
        cv2.putText(pics[0], name, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2, cv2.LINE_AA)
        strips.append(np.concatenate(pics, 1))
    grid = np.concatenate(strips, 0)
    if a.out.suffix.lower() in (".jpg", ".jpeg"):
        a.out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(a.out), grid[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        print(a.out)
    else:
        print(save_png(a.out, grid))


if __name__ == "__main__":
    main()
