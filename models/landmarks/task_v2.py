"""Registry entry of the landmark model v2 (``models.landmarks.network_v2``): the landmark task's contract,
calibration, held-out sets and score, exactly v1's (``models.landmarks.task``); only the network differs.

``landmarks`` (v1) stays the shipped landmark model until v2 wins on the test split and on latency. Until
``weights/landmarks-v2.pt`` exists (``blendbench ship`` of a finished v2 training), ``landmarks-v2`` builds
the architecture with random weights, which is what its latency needs and nothing else does.
"""
from __future__ import annotations

from models.landmarks.network_v2 import LandmarkNetV2, LandmarkV2Config
from models.landmarks.task import WEIGHTS_DIR, spec
from models.registry import ModelSpec, register_model

V2_WEIGHTS = WEIGHTS_DIR / "landmarks-v2.pt"


@register_model("landmarks-v2")
def landmarks_v2() -> ModelSpec:
    shipped = V2_WEIGHTS.is_file()
    what = "shipped weights" if shipped else "no shipped weights yet: random init, for latency only"
    return spec("landmarks-v2", lambda: LandmarkNetV2(LandmarkV2Config()), V2_WEIGHTS if shipped else None,
                f"fused-MBConv + wide depthwise stages for XNNPACK int8, 256x256 face crop -> 478 landmarks ({what})")
