"""The tests' tiny models, registered as a registry plugin (``BLENDBENCH_MODEL_PLUGINS=tiny_models``, set by
``tests/conftest.py`` so the harness's worker subprocesses see them too): seeded random weights, the same
contracts as the shipped models."""
from __future__ import annotations

import torch

from models.blendshapes import task as blendshape_task
from models.blendshapes.mixer import BlendshapeMixer, MixerConfig
from models.detector import task as detector_task
from models.detector.network import DetectorConfig, FaceDetector
from models.landmarks import task as landmark_task
from models.landmarks.network import LandmarkConfig, LandmarkNet
from models.registry import ModelSpec, register_model

TINY_MIXER = MixerConfig(tokens=16, channels=16, blocks=1, token_hidden=32, channel_hidden=32, head_channels=4)
TINY_DETECTOR = DetectorConfig(width=0.34, blocks=((24, 1), (32, 2), (48, 2), (64, 1), (96, 2), (96, 1)))
TINY_LANDMARKS = LandmarkConfig(width=0.25, head_channels=16,
                                stages=((1, 16, 1, 1), (2, 24, 1, 2), (2, 32, 1, 2), (2, 64, 1, 2), (2, 160, 1, 2)))


def _seeded(build):
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return build()


@register_model("blendshapes-tiny")
def blendshapes_tiny() -> ModelSpec:
    return blendshape_task.spec("blendshapes-tiny", lambda: _seeded(lambda: BlendshapeMixer(TINY_MIXER)), None,
                                "tiny MLP-Mixer with seeded random weights, for tests")


@register_model("landmarks-tiny")
def landmarks_tiny() -> ModelSpec:
    return landmark_task.spec("landmarks-tiny", lambda: _seeded(lambda: LandmarkNet(TINY_LANDMARKS)), None,
                              "tiny MobileNetV2 with seeded random weights, for tests")


@register_model("detector-tiny")
def detector_tiny() -> ModelSpec:
    return detector_task.spec("detector-tiny", lambda: _seeded(lambda: FaceDetector(TINY_DETECTOR)), None,
                              "tiny BlazeFace-like detector with seeded random weights, for tests")
