"""The blendshape model's contract: registry entries, held-out sets, calibration data, scoring.

Score = MNE (lips / eyes / avg, %) of the 146 landmarks rebuilt from the
predicted coefficients on the sample's true identity and pose, against the
true landmarks. Noisy input = Gaussian jitter of the input landmarks with
sigma = ``NOISE_SIGMA_IOD`` x inter-ocular distance, which gives the noisy
input itself an MNE of ~2.4 % (the paper's face-mesh level).
"""
from __future__ import annotations

import numpy as np
import torch

from .data_engine import DataEngine
from .mixer import BlendshapeMixer, MixerConfig
from .mne import mne
from .registry import WEIGHTS_DIR, EvalSet, ModelSpec, TensorSpec, register_model
from .topology import regions146

NOISE_MNE_PCT = 2.4
NOISE_SIGMA_IOD = NOISE_MNE_PCT / 100 / np.sqrt(np.pi / 2)   # E|N(0, s^2 I_2)| = s sqrt(pi/2)
HELDOUT_SEED_OFFSET = 1_000_003    # eval seeds never collide with training stream seeds 0..1e6

INPUTS = (TensorSpec("landmarks", (1, 146, 2)),)
OUTPUTS = (TensorSpec("blendshapes", (1, 52)), TensorSpec("rotation6d", (1, 6)))
TINY = MixerConfig(tokens=16, channels=16, blocks=1, token_hidden=32, channel_hidden=32, head_channels=4)

_ENGINE: DataEngine | None = None


def engine() -> DataEngine:
    global _ENGINE
    if _ENGINE is None:
        _ENGINE = DataEngine()
    return _ENGINE


def add_noise(landmarks: torch.Tensor, g: torch.Generator, sigma_iod: float = NOISE_SIGMA_IOD) -> torch.Tensor:
    r = regions146()
    iod = (landmarks[:, r.left_outer] - landmarks[:, r.right_outer]).norm(dim=-1)
    return landmarks + torch.randn(landmarks.shape, generator=g) * (sigma_iod * iod)[:, None, None]


def make_eval_set(n: int, seed: int, noisy: bool) -> EvalSet:
    g = torch.Generator().manual_seed(seed + HELDOUT_SEED_OFFSET)
    b = engine().sample(n, g)
    x = add_noise(b.landmarks146, g) if noisy else b.landmarks146
    return EvalSet(inputs={"landmarks": x.numpy().astype(np.float32)},
                   extra={"batch": b, "noisy": noisy, "seed": seed})


def rebuild(coeffs: np.ndarray | torch.Tensor, es: EvalSet) -> torch.Tensor:
    b = es.extra["batch"]
    return engine().rebuild146(torch.as_tensor(np.asarray(coeffs), dtype=torch.float32),
                               b.identity, b.rotation, b.translation)


def score(outputs: dict[str, np.ndarray], es: EvalSet) -> dict[str, float]:
    coeffs = np.asarray(outputs["blendshapes"], np.float32).reshape(len(es), 52)
    with torch.no_grad():
        return mne(rebuild(coeffs, es), es.extra["batch"].landmarks146)


def calibration(n: int, seed: int) -> dict[str, np.ndarray]:
    """Inputs over the full pose/expression range; half of them with landmark noise."""
    g = torch.Generator().manual_seed(seed + 2 * HELDOUT_SEED_OFFSET)
    x = engine().sample(n, g).landmarks146
    half = n // 2
    if half:
        x[:half] = add_noise(x[:half], g)
    return {"landmarks": x.numpy().astype(np.float32)}


def _tiny() -> BlendshapeMixer:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return BlendshapeMixer(TINY)


def _spec(name, build, weights, description) -> ModelSpec:
    return ModelSpec(name=name, build=build, inputs=INPUTS, outputs=OUTPUTS, weights=weights,
                     channel_last=False, calibration=calibration, eval_set=make_eval_set, score=score,
                     description=description)


@register_model("blendshapes")
def blendshapes() -> ModelSpec:
    return _spec("blendshapes", lambda: BlendshapeMixer(MixerConfig()), WEIGHTS_DIR / "blendshapes.pt",
                 "MLP-Mixer, 146 landmarks -> 52 ARKit blendshapes + 6D rotation (shipped weights)")


@register_model("blendshapes-tiny")
def blendshapes_tiny() -> ModelSpec:
    return _spec("blendshapes-tiny", _tiny, None, "tiny MLP-Mixer with seeded random weights, for tests")
