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

from models.face.data_engine import HELDOUT_SEED_OFFSET, shared_engine
from models.blendshapes.mixer import BlendshapeMixer, MixerConfig
from models.face.mne import mne
from pathlib import Path

from models.registry import EvalSet, ModelSpec, TensorSpec, register_model
from models.face.topology import regions146

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
NOISE_MNE_PCT = 2.4
NOISE_SIGMA_IOD = NOISE_MNE_PCT / 100 / np.sqrt(np.pi / 2)   # E|N(0, s^2 I_2)| = s sqrt(pi/2)

INPUTS = (TensorSpec("landmarks", (1, 146, 2)),)
OUTPUTS = (TensorSpec("blendshapes", (1, 52), kind="coefficients"),
           TensorSpec("rotation6d", (1, 6), kind="rotation6d"))


def outputs() -> tuple[TensorSpec, ...]:
    """OUTPUTS with the 52 coefficient names (read from the shared data when a spec is made, not at import)."""
    from models.face.topology import blendshape_names
    return (TensorSpec("blendshapes", (1, 52), kind="coefficients", labels=blendshape_names()), OUTPUTS[1])

def add_noise(landmarks: torch.Tensor, g: torch.Generator, sigma_iod: float = NOISE_SIGMA_IOD) -> torch.Tensor:
    r = regions146()
    iod = (landmarks[:, r.left_outer] - landmarks[:, r.right_outer]).norm(dim=-1)
    return landmarks + torch.randn(landmarks.shape, generator=g) * (sigma_iod * iod)[:, None, None]


def make_eval_set(n: int, seed: int, noisy: bool) -> EvalSet:
    g = torch.Generator().manual_seed(seed + HELDOUT_SEED_OFFSET)
    b = shared_engine().sample(n, g)
    x = add_noise(b.landmarks146, g) if noisy else b.landmarks146
    return EvalSet(inputs={"landmarks": x.numpy().astype(np.float32)},
                   extra={"batch": b, "noisy": noisy, "seed": seed})


# The training monitor's own split (models/blendshapes/train.py): never the held-out test seeds that the
# model card, Table 1 and the harness score on (HELDOUT_SEED_OFFSET, and 2x for the calibration data).
VALIDATION_SEED_OFFSET = 6 * HELDOUT_SEED_OFFSET


def make_validation_set(n: int, seed: int, noisy: bool = False) -> EvalSet:
    """Validation samples for training curves and stage choices (not the test split of ``make_eval_set``)."""
    g = torch.Generator().manual_seed(seed + VALIDATION_SEED_OFFSET)
    b = shared_engine().sample(n, g)
    x = add_noise(b.landmarks146, g) if noisy else b.landmarks146
    return EvalSet(inputs={"landmarks": x.numpy().astype(np.float32)},
                   extra={"batch": b, "noisy": noisy, "seed": seed, "split": "validation"})


def rebuild(coeffs: np.ndarray | torch.Tensor, es: EvalSet) -> torch.Tensor:
    b = es.extra["batch"]
    return shared_engine().rebuild146(torch.as_tensor(np.asarray(coeffs), dtype=torch.float32),
                               b.identity, b.rotation, b.translation)


def score(outputs: dict[str, np.ndarray], es: EvalSet) -> dict[str, float]:
    coeffs = np.asarray(outputs["blendshapes"], np.float32).reshape(len(es), 52)
    with torch.no_grad():
        return mne(rebuild(coeffs, es), es.extra["batch"].landmarks146)


@torch.no_grad()
def predict(model, landmarks: np.ndarray | torch.Tensor, batch: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 52) coefficients and (N, 6) rotations of (N, 146, 2) landmarks with a torch module."""
    x = torch.as_tensor(landmarks, dtype=torch.float32)
    cs, rs = [], []
    for s in range(0, len(x), batch):
        c, r = model(x[s:s + batch])
        cs.append(c)
        rs.append(r)
    return torch.cat(cs), torch.cat(rs)


def calibration(n: int, seed: int) -> dict[str, np.ndarray]:
    """Inputs over the full pose/expression range; half of them with landmark noise."""
    g = torch.Generator().manual_seed(seed + 2 * HELDOUT_SEED_OFFSET)
    x = shared_engine().sample(n, g).landmarks146
    half = n // 2
    if half:
        x[:half] = add_noise(x[:half], g)
    return {"landmarks": x.numpy().astype(np.float32)}


def spec(name, build, weights, description) -> ModelSpec:
    return ModelSpec(name=name, build=build, inputs=INPUTS, outputs=outputs(), weights=weights,
                     channel_last=False, calibration=calibration, eval_set=make_eval_set, score=score,
                     description=description, task="blendshapes")


@register_model("blendshapes")
def blendshapes() -> ModelSpec:
    return spec("blendshapes", lambda: BlendshapeMixer(MixerConfig()), WEIGHTS_DIR / "blendshapes.pt",
                 "MLP-Mixer, 146 landmarks -> 52 ARKit blendshapes + 6D rotation (shipped weights)")
