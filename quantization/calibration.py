"""Calibration data for the static int8 variants, drawn from ``spec.calibration(n, seed)``.

The registry's calibration source samples the full pose range (static int8
clips whatever the calibration set never reached, and the 6D-rotation head is
the first to suffer), so N and the seed are all a caller chooses. The method
applies to ONNX Runtime's static QDQ quantizer; ai-edge-quantizer's static
recipe is min/max only, so TFLite variants record ``"minmax"``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.errors import BadInput
from models.registry import ModelSpec

METHODS = ("minmax", "entropy", "percentile")


@dataclass(frozen=True)
class CalibrationConfig:
    n: int = 256
    seed: int = 0
    method: str = "minmax"

    def __post_init__(self):
        if self.method not in METHODS:
            raise BadInput(f"calibration method {self.method!r}: use one of {', '.join(METHODS)}")
        if self.n < 1:
            raise BadInput(f"calibration n={self.n}: need at least 1 sample")

    def record(self, method: str | None = None) -> dict:
        """The manifest's ``calibration`` field."""
        return {"n": self.n, "seed": self.seed, "method": method or self.method}


def calibration_samples(spec: ModelSpec, cfg: CalibrationConfig) -> list[dict[str, np.ndarray]]:
    """``cfg.n`` feeds ``{input name: (1, ...) array}``, checked against the spec's inputs."""
    data = spec.calibration(cfg.n, cfg.seed)
    checked = {}
    for t in spec.inputs:
        if t.name not in data:
            raise BadInput(f"{spec.name} calibration data: input {t.name!r} missing (has {sorted(data)})")
        a = np.asarray(data[t.name])
        want = (cfg.n, *t.shape[1:])
        if a.shape != want:
            raise BadInput(f"{spec.name} calibration data {t.name!r}: shape {a.shape}, expected {want}")
        a = a.astype(t.dtype, copy=False)
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise BadInput(f"{spec.name} calibration data {t.name!r}: contains NaN or inf")
        checked[t.name] = a
    return [{k: np.ascontiguousarray(v[i:i + 1]) for k, v in checked.items()} for i in range(cfg.n)]


def ort_method(name: str):
    from onnxruntime.quantization import CalibrationMethod
    return {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
            "percentile": CalibrationMethod.Percentile}[name]


class OrtDataReader:
    """onnxruntime's ``CalibrationDataReader`` protocol over a list of feeds."""

    def __init__(self, samples: list[dict[str, np.ndarray]]):
        self._samples = samples
        self._it = iter(samples)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = iter(self._samples)
