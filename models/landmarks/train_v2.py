"""Training of the landmark model v2 (``models.landmarks.network_v2``): v1's loop (``models.landmarks.train.train``:
the same loss, shards, sampler, validation curve and checkpoints), another network and another start.

v1 was trained on plain renders, then fine-tuned on realism renders and blended (every further fine-tune lost
render accuracy). v2 trains on the mixture that transfers from step 0: half of each batch plain renders
(``p_plain``), half renders with the realism factors whose fine-tune helped on the validation split
(``research/factor_ablation.py``: one fine-tune per factor, each read against a plain control on the validation
renders and on the unlabelled photos): backgrounds, light, occluders and glasses, hair and hats, camera artefacts,
faces partly out of the crop with wide poses on odd shards, cast shadows and eyelashes; 70 % of the samples on
tracked crops. Texture maps are left out: their fine-tune moved the photos away from MediaPipe (+0.29 pp).

    nice -n 19 blendbench train --model landmarks-v2 --out .cache/train/landmarks-v2/landmarks-v2.ckpt \
        --no-progress

renders the missing shards under ``.cache/train/landmarks-v2/`` (git-ignored, made again from their seeds on a new
machine; a shard is one atomic file),
trains on one torch thread, checkpoints every ``ckpt_every`` steps and resumes from the checkpoint when run
again (the same command; the checkpoint's model config must match).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from models.landmarks.network_v2 import LandmarkV2Config
from models.landmarks.train import LandmarkTrainConfig
from models.training import apply_overrides

ROOT = ".cache/train/landmarks-v2"
FACTORS = "background,light,occluders,hair,camera,crop_out,shadows,lashes"


@dataclass
class LandmarkV2TrainConfig(LandmarkTrainConfig):
    MODEL_NAME = "landmarks-v2"
    model: LandmarkV2Config = field(default_factory=LandmarkV2Config)
    steps: int = 100_000           # the wall-time budget ends the run first
    max_minutes: float = 720.0     # the cosine schedule's length in training wall time (kept across resumes)
    lr: float = 2e-3
    threads: int = 1
    ckpt_every: int = 100
    eval_every: int = 500
    data_dir: str = f"{ROOT}/shards_real"
    shards: int = 16
    shard_size: int = 250
    look: str = "real"
    factors: str = FACTORS
    wide_poses: bool = True
    p_tracked: float = 0.7
    p_plain: float = 0.5
    plain_dir: str = f"{ROOT}/shards_plain"
    plain_shards: int = 4

    @classmethod
    def from_overrides(cls, overrides: dict) -> "LandmarkV2TrainConfig":
        return apply_overrides(cls(), overrides)
