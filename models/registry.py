"""Registry of exportable models, each with its I/O contract (timm/qai-hub style).

Export, quantization and the harness only read a ModelSpec: the torch module's
forward takes the inputs positionally in ``spec.inputs`` order and returns a
tuple in ``spec.outputs`` order.
"""
from __future__ import annotations

import fnmatch
import importlib
import importlib.util
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from models.errors import BadInput

@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str = "float32"
    # what the values are, for the harness's per-output task metrics (harness/gate/output_metrics.py):
    # "coefficients" (one value per label), "rotation6d", "points" (pixels, x y [z]); "" = plain values
    kind: str = ""
    labels: tuple[str, ...] = ()


@dataclass
class EvalSet:
    """Held-out samples: ``inputs`` feed the model (arrays of shape (N, ...) per
    input name, one sample = index along axis 0); ``extra`` is what ``score`` needs."""
    inputs: dict[str, np.ndarray]
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(next(iter(self.inputs.values())))


@dataclass
class ModelSpec:
    name: str
    build: Callable[[], nn.Module]               # architecture (random init)
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    weights: Path | None                         # shipped checkpoint, or None (tests)
    channel_last: bool
    # (n, seed) -> {input name: (n, ...) float32}, drawn over the full pose range
    calibration: Callable[[int, int], dict[str, np.ndarray]]
    # (n, seed, noisy) -> EvalSet on held-out identities
    eval_set: Callable[[int, int, bool], EvalSet]
    # ({output name: (N, ...)}, EvalSet) -> {"lips", "eyes", "avg"} MNE in %
    score: Callable[[dict[str, np.ndarray], EvalSet], dict[str, float]]
    description: str = ""
    task: str = ""                               # the task whose contract it follows: "blendshapes", "landmarks"
    # precision -> the change of the score's "avg" that output errors of that precision's size make between two
    # equally good builds: the regression check flags a worsening of a stored row's score only beyond it
    accuracy_resolution: dict[str, float] = field(default_factory=dict)

    def example_inputs(self) -> tuple[torch.Tensor, ...]:
        batch = self.calibration(1, 0)
        return tuple(torch.from_numpy(np.ascontiguousarray(batch[t.name][:1], dtype=t.dtype)) for t in self.inputs)


_REGISTRY: dict[str, Callable[[], ModelSpec]] = {}


def register_model(name: str):
    """Decorator: register a zero-argument factory returning a ModelSpec."""
    def deco(fn: Callable[[], ModelSpec]):
        _REGISTRY[name] = fn
        return fn
    return deco


def list_models(pattern: str = "*") -> list[str]:
    _load_builtin()
    return sorted(n for n in _REGISTRY if fnmatch.fnmatch(n, pattern))


def get_model(name: str) -> ModelSpec:
    _load_builtin()
    if name not in _REGISTRY:
        raise KeyError(f"unknown model {name!r}; registered: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]()


def load_model(name: str, checkpoint: str | Path | None = None) -> nn.Module:
    """The registered module in eval mode, with the shipped (or given) weights."""
    spec = get_model(name)
    ckpt = Path(checkpoint) if checkpoint else spec.weights
    if ckpt is None:
        m = spec.build()
    else:
        m = load_checkpoint_module(ckpt, spec.build)
    return m.eval()


def load_checkpoint_module(path: Path, build: Callable[[], nn.Module]) -> nn.Module:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # zip/pickle errors of a corrupt file
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})") from None
    m = build()
    try:
        m.load_state_dict(state["model"])
    except (KeyError, RuntimeError) as e:
        raise ValueError(f"{path}: checkpoint does not fit model ({str(e).splitlines()[0]})") from None
    return m


# The folders under models/ that are models: each has a ``task.py`` that registers it.
MODEL_PACKAGES = ("blendshapes", "landmarks", "detector")
# Further modules that register a second architecture of a task beside its package's task.py
MODEL_MODULES = ("models.landmarks.task_v2",)
# Extra modules that register models, comma-separated: import paths or ``.py`` files (e.g. the tests'
# tiny models); the harness's worker subprocesses inherit them through the environment.
PLUGINS_ENV = "BLENDBENCH_MODEL_PLUGINS"


def _load_builtin() -> None:
    for pkg in MODEL_PACKAGES:
        importlib.import_module(f"models.{pkg}.task")
    for mod in MODEL_MODULES:
        importlib.import_module(mod)
    for entry in filter(None, (m.strip() for m in os.environ.get(PLUGINS_ENV, "").split(","))):
        _load_plugin(entry)


def _load_plugin(entry: str) -> None:
    if not entry.endswith(".py"):
        importlib.import_module(entry)
        return
    name = Path(entry).stem
    if name in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(name, entry)
    if spec is None or not Path(entry).is_file():
        raise BadInput(f"{PLUGINS_ENV}: {entry}: no such model plugin file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
