"""The landmark model's contract: registry entries, rendered calibration and held-out sets, scoring.

Input ``image`` [1, 256, 256, 3] float32 in [0, 1] (NHWC); output
``landmarks`` [1, 478, 3] (crop pixels, relative depth). Held-out sets are
renders of fresh data-engine samples (seeds clear of the training shards) with
random looks, on tracked crops (``models.landmarks.tracking``: eyes level, face centred and
scaled, as the pipeline feeds the model); ``noisy`` adds the camera artefacts.
Score = MNE (lips / eyes / avg, %) of the 146-subset 2D points, predicted vs
true, normalized by the true inter-ocular distance (``models.face.mne``).
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from pathlib import Path

from models.face.data_engine import HELDOUT_SEED_OFFSET, shared_engine
from models.landmarks.network import LandmarkConfig, LandmarkNet
from models.face.mne import mne
from models.registry import EvalSet, ModelSpec, TensorSpec, register_model
from models.face.topology import subset146
from models.landmarks.tracking import TrackJitter, jittered_align_matrix

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
INPUTS = (TensorSpec("image", (1, 256, 256, 3)),)
OUTPUTS = (TensorSpec("landmarks", (1, 478, 3), kind="points"),)
EVAL_SEED_OFFSET = 3 * HELDOUT_SEED_OFFSET
CALIB_SEED_OFFSET = 4 * HELDOUT_SEED_OFFSET
VAL_SEED_OFFSET = 5 * HELDOUT_SEED_OFFSET   # the validation split (training curves, choices): apart from the test split
TRACK_STREAM = 7                      # rng stream of the tracked-crop perturbation
EVAL_TRACK_JITTER = TrackJitter(shift_px=0.8, scale_sd=0.016, roll_deg=1.8)   # a first pass's measured error

@functools.lru_cache(maxsize=1)
def default_renderer():
    """The default renderer of this process (one EGL context, made on first use). The functions that render
    take a ``renderer`` of their own instead (another size, a test's, a second thread's)."""
    from models.landmarks.renderer import Renderer
    return Renderer()


def render_batch(n: int, seed: int, engine=None):
    """The data-engine draws behind ``render_set(n, seed, engine=engine)``: the faces' coefficients, identity, pose
    and true points (``models.face.data_engine.Batch``), for scoring what is read off those renders."""
    return (engine or shared_engine()).sample(n, torch.Generator().manual_seed(seed), full=True)


def render_set(n: int, seed: int, augment: bool, tracked: bool = False, renderer=None, look=None,
               engine=None) -> tuple[np.ndarray, np.ndarray]:
    """(n, 256, 256, 3) float32 images in [0, 1] and (n, 478, 3) true landmarks for one seed.

    Box crops (``tracked=False``): the renders as the camera framed them, ``augment`` adds the camera
    artefacts and the crop jitter of training. Tracked crops: each render warped to the crop a first
    pass would give (``models.landmarks.tracking``, true landmarks perturbed by ``EVAL_TRACK_JITTER``), then the
    artefacts if ``augment``. ``renderer``: default :func:`default_renderer`. ``look`` (a ``LookConfig``; default
    the plain look of the card's sets) also brings its overlays (hair, hats, glasses, occluders) onto the renders
    (``research/realism_factors.py`` scores each factor so); ``engine`` another DataEngine (e.g. wider poses)."""
    from models.landmarks.appearance import degrade, render_samples
    from models.landmarks.tracking import warp
    batch = render_batch(n, seed, engine)
    imgs, lms = render_samples(renderer or default_renderer(), batch, np.random.default_rng(seed), look,
                               augment=augment and not tracked)
    if look is not None and look.overlays:
        from models.landmarks.occluders import occlude
        occ = np.random.default_rng([seed, TRACK_STREAM + 1])
        imgs = np.stack([occlude(im, lm, occ, look) for im, lm in zip(imgs, lms)]) if len(imgs) else imgs
    if tracked:
        rng = np.random.default_rng([seed, TRACK_STREAM])
        out = [warp(im, lm, jittered_align_matrix(lm, rng, EVAL_TRACK_JITTER)) for im, lm in zip(imgs, lms)]
        iod = lambda lm: float(np.linalg.norm(lm[263, :2] - lm[33, :2]))  # noqa: E731
        imgs = np.stack([degrade(im, rng, look, iod(lm)) if augment else im for im, lm in out]) if out else imgs
        lms = np.stack([lm for _, lm in out]) if out else lms
    return imgs.astype(np.float32) / 255.0, lms


def make_eval_set(n: int, seed: int, noisy: bool, tracked: bool = True, split: str = "test",
                  renderer=None) -> EvalSet:
    """The held-out set the harness scores: tracked crops (the model's input in the pipeline);
    ``tracked=False`` gives the box crops (the first pass of a still image). ``split``: ``test`` (cards,
    tables, the harness) or ``val`` (training curves and choices; other seeds). ``renderer``: default
    :func:`default_renderer`."""
    if split not in ("test", "val"):
        raise ValueError(f"split {split!r}: expected test or val")
    offset = EVAL_SEED_OFFSET if split == "test" else VAL_SEED_OFFSET
    imgs, lms = render_set(n, seed + offset, augment=noisy, tracked=tracked, renderer=renderer)
    return EvalSet(inputs={"image": imgs},
                   extra={"landmarks": lms, "noisy": noisy, "seed": seed, "tracked": tracked, "split": split})


def calibration(n: int, seed: int) -> dict[str, np.ndarray]:
    """Renders over the full pose range: half tracked crops with the camera artefacts, half clean box crops."""
    half = n // 2
    a, _ = render_set(half, seed + CALIB_SEED_OFFSET, augment=True, tracked=True)
    b, _ = render_set(n - half, seed + CALIB_SEED_OFFSET + 1, augment=False)
    return {"image": np.concatenate([a, b])}


def score(outputs: dict[str, np.ndarray], es: EvalSet) -> dict[str, float]:
    sub = subset146()
    pred = np.asarray(outputs["landmarks"], np.float32).reshape(len(es), 478, 3)
    return mne(torch.from_numpy(pred[:, sub, :2]), torch.from_numpy(es.extra["landmarks"][:, sub, :2]))


def score_passes(run, n: int, seed: int, noisy: bool, renderer=None, split: str = "test") -> dict[str, dict[str, float]]:
    """MNE of a landmark predictor ``run`` ((N, 256, 256, 3) -> (N, 478, 3)) on held-out renders three ways:
    ``tracked`` (the harness's set), ``box_one_pass`` and ``box_two_passes`` (``models.landmarks.tracking.two_pass``)."""
    from models.landmarks.tracking import two_pass
    tracked = make_eval_set(n, seed, noisy, renderer=renderer, split=split)
    box = make_eval_set(n, seed, noisy, tracked=False, renderer=renderer, split=split)
    second, first = two_pass(run, box.inputs["image"])
    return {"tracked": score({"landmarks": run(tracked.inputs["image"])}, tracked),
            "box_one_pass": score({"landmarks": first}, box),
            "box_two_passes": score({"landmarks": second}, box)}


def predict(model, images: np.ndarray, batch: int = 16) -> np.ndarray:
    """(N, 478, 3) landmarks of (N, 256, 256, 3) float images with a torch module."""
    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch):
            out.append(model(torch.from_numpy(np.ascontiguousarray(images[i:i + batch], np.float32)))[0].numpy())
    return np.concatenate(out)


def spec(name, build, weights, description) -> ModelSpec:
    return ModelSpec(name=name, build=build, inputs=INPUTS, outputs=OUTPUTS, weights=weights, channel_last=True,
                     calibration=calibration, eval_set=make_eval_set, score=score, description=description,
                     task="landmarks")


@register_model("landmarks")
def landmarks() -> ModelSpec:
    return spec("landmarks", lambda: LandmarkNet(LandmarkConfig()), WEIGHTS_DIR / "landmarks.pt",
                 "MobileNetV2 (width 0.35), 256x256 face crop -> 478 landmarks (shipped weights)")
