"""The pictures of docs/results.md "Picture path speed": package pictures with faces, written as PNG files.

    python research/picture_speed_inputs.py --out reports/picture_speed

astronaut.png (scikit-image's astronaut, 512 x 512), grace_hopper.png (matplotlib's sample picture, 512 x 600)
and group_test0.png (the first held-out composed group photo of the detector's test split,
``models.detector.photos.photos("test", 1)``, 1280 x 860, 4-6 heads at IODs of 30-80 px).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/picture_speed"))
    a = ap.parse_args()
    import numpy as np
    import skimage.data
    from matplotlib import cbook
    from PIL import Image

    from models.detector.photos import photos
    a.out.mkdir(parents=True, exist_ok=True)
    Image.fromarray(skimage.data.astronaut()).save(a.out / "astronaut.png")
    with cbook.get_sample_data("grace_hopper.jpg") as f:
        Image.fromarray(np.asarray(Image.open(f).convert("RGB"))).save(a.out / "grace_hopper.png")
    (pic, truth), = photos("test", 1)
    Image.fromarray(pic).save(a.out / "group_test0.png")
    print(f"{a.out}: astronaut.png, grace_hopper.png, group_test0.png ({len(truth)} heads)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
