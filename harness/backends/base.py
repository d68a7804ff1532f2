"""The one interface every backend implements (Polygraphy-style runner).

A backend is cheap to construct; ``available()`` says whether it can run here
(and why not), ``load()`` opens a model file, ``run()`` maps input arrays to
output arrays by name. Each backend lives in its own file in this package and
is registered in ``harness.backends.BACKENDS``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Backend(Protocol):
    name: str                       # e.g. "onnxruntime", "litert", "tflite-runtime", "torch"
    formats: tuple[str, ...]        # artifact formats it loads: "onnx", "tflite", "torch"
    python: str | None              # interpreter for its subprocess (None: this one)

    def version(self) -> str: ...

    def available(self) -> tuple[bool, str]: ...

    def load(self, path: Path, threads: int) -> None: ...

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def profile(self) -> dict | None: ...


def samples_for(backend, n: int) -> int:
    """Held-out samples per set a backend (class or instance) is checked on: n, or a slow engine's ``eval_n``."""
    return min(n, int(getattr(backend, "eval_n", None) or n))
