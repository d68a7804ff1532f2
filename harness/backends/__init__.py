"""Backends: one file each, all behind ``harness.backends.base.Backend``.

``BACKENDS`` maps a backend name to its class. Every module here imports only
numpy (and the standard library) at import time; engine packages are imported
in ``load()``, so the worker in a side venv (tflite-runtime: numpy<2, no torch)
can import this package.

Besides the protocol, backends here offer two harness extensions that the
worker uses when present: ``input_meta() -> [(name, shape, dtype)]`` /
``output_names()`` (the file's own I/O, in model order) and
``bare(inputs) -> callable`` (the engine call alone, for the bare-loop
overhead measurement).
"""
from __future__ import annotations

import importlib

from .litert import LiteRTBackend
from .litert_arm64 import LiteRTArm64Backend
from .litert_gpu import LiteRTGPUBackend, LiteRTGPUF32Backend
from .onnxruntime_backend import OnnxRuntimeBackend
from .opencl_opencv import OpenCLOpenCVBackend
from .opencl_tinygrad import OpenCLTinygradBackend
from .tflite_runtime import TFLiteRuntimeBackend
from .torch_backend import TorchBackend

BACKENDS: dict[str, type] = {
    "torch": TorchBackend,
    "onnxruntime": OnnxRuntimeBackend,
    "litert": LiteRTBackend,
    "tflite-runtime": TFLiteRuntimeBackend,
    "opencl-opencv": OpenCLOpenCVBackend,
    "opencl-tinygrad": OpenCLTinygradBackend,
    "litert-gpu": LiteRTGPUBackend,
    "litert-gpu-f32": LiteRTGPUF32Backend,
    "litert-arm64": LiteRTArm64Backend,
}

# The runtime that must pass a variant of each format (the others are reported too).
PRIMARY = {"torch": "torch", "onnx": "onnxruntime", "tflite": "litert"}
# The runtimes `blendbench validate` runs each format on (the OpenCL and GPU engines are bench-only).
VALIDATION_RUNTIMES = {"onnx": ("onnxruntime",), "tflite": ("litert", "tflite-runtime")}


def resolve_backend(ref: str | type) -> type:
    """A backend class from a name in BACKENDS, an import reference
    ``"package.module:Class"`` (test-only backends), or a class."""
    if isinstance(ref, type):
        return ref
    if ref in BACKENDS:
        return BACKENDS[ref]
    if ":" in ref:
        module, _, attr = ref.partition(":")
        return getattr(importlib.import_module(module), attr)
    raise KeyError(f"unknown backend {ref!r}; known: {', '.join(BACKENDS)}")


def backend_ref(cls: type) -> str:
    """The import reference a worker resolves back to ``cls``."""
    for name, c in BACKENDS.items():
        if c is cls:
            return name
    return f"{cls.__module__}:{cls.__qualname__}"


def backends_for(fmt: str, names=None) -> list[type]:
    """Backend classes that load artifacts of ``fmt``, in BACKENDS order,
    restricted to ``names`` (names or classes) when given."""
    pool = [resolve_backend(n) for n in names] if names is not None else list(BACKENDS.values())
    return [c for c in pool if fmt in c.formats]


def validation_runtimes(fmt: str, names=None) -> list[type]:
    """Backend classes `validate` runs artifacts of ``fmt`` on: the registered
    runtimes of ``VALIDATION_RUNTIMES[fmt]`` (restricted to ``names`` when given)
    plus any unregistered (test-only ``"module:Class"``) backend in ``names``."""
    allowed = {BACKENDS[n] for n in VALIDATION_RUNTIMES.get(fmt, ())}
    registered = set(BACKENDS.values())
    return [c for c in backends_for(fmt, names) if c in allowed or c not in registered]
