"""Write reports/prior_histogram.png and reports/landmarks_on_ict*.png."""
import argparse

import torch

from models.face.figures import draw_landmarks_on_ict, write_prior_histogram
from models.paths import REPO_ROOT
from models.face.prior import BlendshapePrior
from models.face.topology import blendshape_names

if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__).parse_args()
    rep = REPO_ROOT / "reports"
    write_prior_histogram(BlendshapePrior().sample(100_000, torch.Generator().manual_seed(123)),
                          rep / "prior_histogram.png")
    draw_landmarks_on_ict(rep / "landmarks_on_ict.png")
    c = torch.zeros(1, 52)
    names = blendshape_names()
    for n, v in [("jawOpen", 0.6), ("eyeBlinkLeft", 1.0), ("eyeLookOutRight", 0.8), ("eyeLookInLeft", 0.8),
                 ("mouthSmileLeft", 0.7), ("mouthSmileRight", 0.7)]:
        c[0, names.index(n)] = v
    draw_landmarks_on_ict(rep / "landmarks_on_ict_expression.png", c, yaw_deg=-15)
    print("wrote", rep)
