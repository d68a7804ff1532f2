"""The valid format x precision table: one row per variant.

Adding a variant is one row here plus one ``build(job) -> bytes`` function in
``export_onnx`` / ``export_tflite``. ``packages`` are recorded as the
manifest's ``converter`` versions.
"""
from __future__ import annotations

import fnmatch
from dataclasses import dataclass, field
from importlib import metadata
from typing import Callable

import numpy as np
import torch
from torch import nn

from models.registry import ModelSpec

from . import export_onnx, export_tflite
from .calibration import CalibrationConfig

FORMATS = ("onnx", "tflite")
# int8-static is the fully quantized file (every convolution but the stem and the output head in int8); a
# model whose fully quantized file misses its bounds also ships int8-static-mixed, the same scheme with the first
# convolutions its recipe names in float (quantization/float_layers.toml: which, and why)
PRECISIONS = ("fp32", "fp16", "int8-dynamic", "int8-static", "int8-static-mixed")
MIXED = ("int8-static-mixed",)
_EXT = {"onnx": "onnx", "tflite": "tflite"}


@dataclass
class ExportJob:
    """What a build function reads: the module, its spec, calibration feeds, and
    the cached fp32 artifact of each format (the quantized variants start from it)."""
    spec: ModelSpec
    module: nn.Module
    calib: CalibrationConfig
    samples: list[dict[str, np.ndarray]]
    _base: dict[str, bytes] = field(default_factory=dict)

    @property
    def example_inputs(self) -> tuple[torch.Tensor, ...]:
        return tuple(torch.from_numpy(self.samples[0][t.name]) for t in self.spec.inputs)

    def base(self, fmt: str) -> bytes:
        if fmt not in self._base:
            self._base[fmt] = variant(fmt, "fp32").build(self)
        return self._base[fmt]


@dataclass(frozen=True)
class Variant:
    format: str
    precision: str
    build: Callable[[ExportJob], bytes]
    packages: tuple[str, ...]
    calibrated: bool = False
    calib_method: str | None = None   # fixed method (converter offers one), else the configured one

    @property
    def key(self) -> str:
        return f"{self.format}.{self.precision}"

    def name(self, model: str) -> str:
        return f"{model}.{self.key}"

    def relpath(self, model: str) -> str:
        return f"{model}/{self.format}_{self.precision.replace('-', '_')}.{_EXT[self.format]}"

    def converter_versions(self) -> dict[str, str]:
        return {p: metadata.version(p) for p in self.packages}

    def op_counts(self, data: bytes) -> dict[str, int]:
        return (export_onnx if self.format == "onnx" else export_tflite).op_counts(data)


_ONNX = ("torch", "onnx", "onnxslim")
_ORT = (*_ONNX, "onnxruntime")
_TFL = ("torch", "litert-torch")
_AEQ = (*_TFL, "ai-edge-quantizer")

VARIANTS: tuple[Variant, ...] = (
    Variant("onnx", "fp32", export_onnx.fp32, _ONNX),
    Variant("onnx", "fp16", export_onnx.fp16, (*_ONNX, "onnxconverter-common")),
    Variant("onnx", "int8-dynamic", export_onnx.int8_dynamic, _ORT),
    Variant("onnx", "int8-static", export_onnx.int8_static, _ORT, calibrated=True),
    Variant("onnx", "int8-static-mixed", export_onnx.int8_static_mixed, _ORT, calibrated=True),
    Variant("tflite", "fp32", export_tflite.fp32, _TFL),
    Variant("tflite", "fp16", export_tflite.fp16, _AEQ),
    Variant("tflite", "int8-dynamic", export_tflite.int8_dynamic, _AEQ),
    Variant("tflite", "int8-static", export_tflite.int8_static, _AEQ, calibrated=True, calib_method="minmax"),
    Variant("tflite", "int8-static-mixed", export_tflite.int8_static_mixed, _AEQ, calibrated=True,
            calib_method="minmax"),
)


def variant(fmt: str, precision: str) -> Variant:
    for v in VARIANTS:
        if v.format == fmt and v.precision == precision:
            return v
    raise KeyError(f"no variant {fmt}.{precision}; valid: {', '.join(v.key for v in VARIANTS)}")


def select(pattern: str = "*") -> list[Variant]:
    """Variants whose ``format.precision`` matches any comma-separated glob, e.g. ``onnx.*,*.fp16``."""
    globs = [g.strip() for g in pattern.split(",") if g.strip()]
    return [v for v in VARIANTS if any(fnmatch.fnmatch(v.key, g) for g in globs)]
