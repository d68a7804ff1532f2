"""Write a small labelled image set for `--eval-images` from held-out renders (true landmarks as labels).

    python research/make_labelled_fixture.py OUT_DIR [--n 16] [--seed 0]

Even-numbered images get an iBUG 68-point .pts file (300-W format), odd ones a 478-point .json.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.landmarks.labelled import write_fixture  # noqa: E402

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    print(write_fixture(a.out, n=a.n, seed=a.seed))
