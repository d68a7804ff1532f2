"""Test helpers: a tiny ModelSpec and fault-injecting backends.

The fault backends are real backends as far as the harness is concerned (a
worker imports them by ``"doubles:Class"``), so tests and the
regression checks of nightly can inject a crash, a hang or a slowdown:

- :class:`CrashingBackend` kills its own worker with SIGSEGV in ``run``;
- :class:`HangingBackend` sleeps far past any timeout in ``load``;
- :class:`SlowedBackend` wraps a real backend and makes every ``run`` (and
  bare call) slower by ``BLENDBENCH_SLOWDOWN`` (default 0.15 = 15 %);
- :class:`SkewedBackend` loads and runs but returns wrong numbers;
- :class:`MissingBackend` is never available;
- :class:`NaNBackend` / :class:`ZerosBackend` return NaN / all zeros of the right shape;
- :class:`OOMBackend` allocates far past the worker's memory limit in ``run``;
- :class:`UnsupportedBackend` says "unsupported: ..." in ``load`` (like an OpenCL engine);
- :class:`ThreadSkewedBackend` / :class:`SomeSamplesThreadSkewedBackend` are wrong only with 2 threads (on every
  sample / on about one in ten);
- :class:`PartialWrongBackend` reports part of its graph on the CPU and returns wrong numbers.

torch is imported only by :func:`tiny_spec`.
"""
from __future__ import annotations

import os
import signal
import time
import zlib
from pathlib import Path

import numpy as np

from harness.backends.litert import LiteRTBackend
from harness.backends.onnxruntime_backend import OnnxRuntimeBackend

N_POINTS = 146


def _landmarks(n: int, seed: int, noise_px: float = 0.0) -> np.ndarray:
    """(n, 146, 2) float32 pixel landmarks: a fixed point cloud, randomly scaled,
    rotated and moved, plus per-sample jitter."""
    rng = np.random.default_rng(seed)
    base = np.random.default_rng(12345).normal(size=(N_POINTS, 2)) * 40.0
    ang = rng.uniform(-0.5, 0.5, n)
    rot = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    pts = np.einsum("nij,pj->npi", rot, base) * rng.uniform(0.7, 1.4, (n, 1, 1))
    pts = pts + rng.normal(scale=3.0, size=pts.shape) + rng.uniform(150, 350, (n, 1, 2))
    if noise_px:
        pts = pts + rng.normal(scale=noise_px, size=pts.shape)
    return pts.astype(np.float32)


def tiny_spec(name: str = "tiny-mixer", config: dict | None = None):
    """A seeded BlendshapeMixer (tiny unless ``config`` gives MixerConfig fields)
    as a ModelSpec with a simple MNE-like score:
    mean |pred - target| in % over the first 26 coefficients ("lips") and the
    rest ("eyes"); targets are fixed uniform draws per sample."""
    import torch
    from models.blendshapes.mixer import BlendshapeMixer, MixerConfig
    from models.registry import EvalSet, ModelSpec, TensorSpec

    def build():
        torch.manual_seed(0)
        cfg = config if config is not None else dict(tokens=16, channels=16, blocks=1, token_hidden=32,
                                                     channel_hidden=32, head_channels=4)
        return BlendshapeMixer(MixerConfig(**cfg))

    def eval_set(n: int, seed: int, noisy: bool) -> EvalSet:
        target = np.random.default_rng(seed + 1).uniform(0, 1, (n, 52)).astype(np.float32)
        return EvalSet({"landmarks": _landmarks(n, 1000 + seed, 2.0 if noisy else 0.0)}, {"target": target})

    def score(outputs: dict, es: EvalSet) -> dict:
        err = np.abs(outputs["blendshapes"] - es.extra["target"]) * 100.0
        lips, eyes = float(err[:, :26].mean()), float(err[:, 26:].mean())
        return {"lips": lips, "eyes": eyes, "avg": (lips + eyes) / 2}

    return ModelSpec(name=name, build=build,
                     inputs=(TensorSpec("landmarks", (1, N_POINTS, 2)),),
                     outputs=(TensorSpec("blendshapes", (1, 52), kind="coefficients"),
                              TensorSpec("rotation6d", (1, 6), kind="rotation6d")),
                     weights=None, channel_last=False,
                     calibration=lambda n, seed: {"landmarks": _landmarks(n, seed)},
                     eval_set=eval_set, score=score, description="tiny Mixer for harness tests")


class CrashingBackend(OnnxRuntimeBackend):
    """Loads like onnxruntime, then segfaults its worker on the first run."""
    name = "test-crash"

    def run(self, inputs):
        os.kill(os.getpid(), signal.SIGSEGV)
        return super().run(inputs)


class HangingBackend(OnnxRuntimeBackend):
    """Never finishes loading (sleeps an hour): the parent's timeout must end it."""
    name = "test-hang"

    def load(self, path: Path, threads: int) -> None:
        time.sleep(3600)


class MissingBackend(OnnxRuntimeBackend):
    """Never available: its rows must be skipped with the reason."""
    name = "test-missing"

    def available(self) -> tuple[bool, str]:
        return False, "test-missing is not installed on purpose"


class SkewedBackend(LiteRTBackend):
    """LiteRT that loads fine and returns wrong numbers (+0.05 on the first
    output), like tflite-runtime 2.14 on ai-edge-quantizer dynamic-int8 models:
    validation must fail it with the numbers."""
    name = "test-skewed"

    def run(self, inputs):
        out = super().run(inputs)
        first = self._out[0].name
        out[first] = out[first] + np.float32(0.05)
        return out


class ThreadSkewedBackend(OnnxRuntimeBackend):
    """onnxruntime whose numbers go wrong (+0.05 on the first output) only with more than one thread: a
    bug the 1-thread row cannot show, which the other thread count's own check must catch."""
    name = "test-thread-skewed"

    def load(self, path, threads: int) -> None:
        super().load(path, threads)
        self._skew = np.float32(0.05 if threads > 1 else 0.0)

    def run(self, inputs):
        out = super().run(inputs)
        first = next(iter(out))
        out[first] = out[first] + self._skew
        return out


class SomeSamplesThreadSkewedBackend(ThreadSkewedBackend):
    """Wrong numbers with more than one thread on about one sample in ten only (those whose input bytes hash
    to 0 mod 10): a bug that a check on a few fixed samples can miss night after night."""
    name = "test-some-samples-skewed"

    def run(self, inputs):
        x = next(iter(inputs.values()))
        if zlib.crc32(np.ascontiguousarray(x).tobytes()) % 10:
            return OnnxRuntimeBackend.run(self, inputs)
        return super().run(inputs)


class PartialWrongBackend(OnnxRuntimeBackend):
    """An OpenCL-like engine that ran part of the graph on its CPU (its proof of device says 3 of 9 layers)
    and returns wrong numbers: partial, and failed on its numbers like any row."""
    name = "test-partial-wrong"

    def run(self, inputs):
        out = super().run(inputs)
        first = next(iter(out))
        out[first] = out[first] + np.float32(0.05)
        return out

    def profile(self):
        return {"platform": "test", "device": "test-device", "ran_on_opencl": True, "target": "OPENCL",
                "evidence": {"layers": 9, "layer_targets": {"OCV/OCL": 9}, "cpu_fallback_layers": 3,
                             "cpu_fallback_layer_types": {"Reshape": 3}}}


class SlowedBackend(OnnxRuntimeBackend):
    """onnxruntime with every call made ``BLENDBENCH_SLOWDOWN`` (fraction) slower
    by busy-waiting after it: an injected regression of known size."""
    name = "test-slowed"

    def __init__(self):
        super().__init__()
        self.factor = float(os.environ.get("BLENDBENCH_SLOWDOWN", "0.15"))

    def _slow(self, fn):
        pc = time.perf_counter

        def call(*a):
            t0 = pc()
            out = fn(*a)
            end = pc() + (pc() - t0) * self.factor
            while pc() < end:
                pass
            return out
        return call

    def run(self, inputs):
        return self._slow(super().run)(inputs)

    def bare(self, inputs):
        return self._slow(super().bare(inputs))


class NaNBackend(OnnxRuntimeBackend):
    """onnxruntime whose outputs are all NaN (right shape, right dtype)."""
    name = "test-nan"

    def run(self, inputs):
        return {k: np.full_like(v, np.nan) for k, v in super().run(inputs).items()}


class ZerosBackend(OnnxRuntimeBackend):
    """onnxruntime whose outputs are all zeros (right shape, right dtype)."""
    name = "test-zeros"

    def run(self, inputs):
        return {k: np.zeros_like(v) for k, v in super().run(inputs).items()}


class OOMBackend(OnnxRuntimeBackend):
    """Loads, then tries to hold 64 GiB in ``run``: the worker's memory limit
    (``mem_limit_mb``) must turn it into a failed row, not a dead machine."""
    name = "test-oom"

    def run(self, inputs):
        hog = np.ones(8 * 2**30, dtype=np.float64)
        return {**super().run(inputs), "_hog": hog[:1]}


class UnsupportedBackend(OnnxRuntimeBackend):
    """An engine that cannot run the graph: its rows fail ("unsupported: ...") unless a known limit names them."""
    name = "test-unsupported"

    def load(self, path: Path, threads: int) -> None:
        raise RuntimeError("unsupported: test engine has no kernel for this graph")


def bright_square_detector(x):
    """A fake face detector model: a face wherever a (N, 128, 128, 3) view shows bright pixels (red > 0.5), as
    (regressors (N, 896, 4), classificators (N, 896, 1)) with the anchors' own targets for that box."""
    import numpy as np

    from models.detector.anchors import SIZE, match
    regs, clss = [], []
    for v in x:
        ys, xs = np.nonzero(v[..., 0] > 0.5)
        gt = np.array([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], np.float32) / SIZE if len(xs) else np.zeros((0, 4))
        label, target = match(gt)
        regs.append(target)
        clss.append(np.where(label == 1, 6.0, -6.0)[:, None])
    return np.stack(regs), np.stack(clss)
