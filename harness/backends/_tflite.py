"""Shared runner for the two TFLite interpreters (ai-edge-litert and tflite-runtime).

Both expose the same ``Interpreter`` API; only the import differs. Tensors are
addressed through the model's signature (``serving_default``) when it has one,
in signature order (litert-torch names them ``args_0``…, ``output_0``…, in the
torch forward's order), else through the plain input/output details.
Quantized (int8/uint8/int16) inputs and outputs are converted with the
tensor's scale and zero point, so callers always feed and get float32.

numpy only at import time: this module is imported inside the tflite-runtime venv.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

import numpy as np


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


class _Tensor:
    __slots__ = ("name", "index", "shape", "dtype", "scale", "zero_point")

    def __init__(self, name: str, detail: dict):
        self.name = name
        self.index = int(detail["index"])
        self.shape = tuple(int(s) for s in detail["shape"])
        self.dtype = np.dtype(detail["dtype"])
        scale, zp = detail.get("quantization", (0.0, 0))
        quantized = self.dtype.kind in "iu" and scale not in (0, 0.0)
        self.scale = float(scale) if quantized else None
        self.zero_point = int(zp) if quantized else None

    def quantize(self, x: np.ndarray) -> np.ndarray:
        if self.scale is None:
            return np.ascontiguousarray(x, dtype=self.dtype)
        info = np.iinfo(self.dtype)
        q = np.round(np.asarray(x, dtype=np.float32) / self.scale) + self.zero_point
        return np.clip(q, info.min, info.max).astype(self.dtype)

    def dequantize(self, y: np.ndarray) -> np.ndarray:
        if self.scale is None:
            return y
        return ((y.astype(np.float32) - self.zero_point) * self.scale).astype(np.float32)


class TFLiteInterpreterBackend:
    """Base for LiteRT and tflite-runtime; subclasses name the Interpreter class."""

    name = "tflite"
    formats: tuple[str, ...] = ("tflite",)
    python: str | None = None

    def __init__(self):
        self._it = None
        self._in: list[_Tensor] = []
        self._out: list[_Tensor] = []

    def _interpreter_class(self):
        raise NotImplementedError

    def _interpreter_kwargs(self, threads: int) -> dict:
        return {"num_threads": threads}

    def load(self, path: Path, threads: int) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: model file not found")
        interp_cls = self._interpreter_class()
        it = interp_cls(model_path=str(path), **self._interpreter_kwargs(threads))
        it.allocate_tensors()
        in_details = {int(d["index"]): d for d in it.get_input_details()}
        out_details = {int(d["index"]): d for d in it.get_output_details()}
        signatures = it._get_full_signature_list() if hasattr(it, "_get_full_signature_list") else {}
        if signatures:
            key = "serving_default" if "serving_default" in signatures else sorted(signatures)[0]
            sig = signatures[key]
            self._in = [_Tensor(n, in_details[int(i)]) for n, i in
                        sorted(sig["inputs"].items(), key=lambda kv: _natural_key(kv[0]))]
            self._out = [_Tensor(n, out_details[int(i)]) for n, i in
                         sorted(sig["outputs"].items(), key=lambda kv: _natural_key(kv[0]))]
        else:
            self._in = [_Tensor(d["name"], d) for d in in_details.values()]
            self._out = [_Tensor(d["name"], d) for d in out_details.values()]
        self._it, self._path, self._threads = it, path, threads

    def input_meta(self) -> list[tuple[str, tuple[int, ...], str]]:
        return [(t.name, t.shape, "float32" if t.scale is not None else t.dtype.name) for t in self._in]

    def output_names(self) -> list[str]:
        return [t.name for t in self._out]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        it = self._it
        for t in self._in:
            it.set_tensor(t.index, t.quantize(inputs[t.name]))
        it.invoke()
        return {t.name: t.dequantize(it.get_tensor(t.index)) for t in self._out}

    def bare(self, inputs: dict[str, np.ndarray]) -> Callable[[], object]:
        """The engine call alone (inputs set once): what a bare ``invoke()`` loop times."""
        for t in self._in:
            self._it.set_tensor(t.index, t.quantize(inputs[t.name]))
        return self._it.invoke

    def op_profile(self, inputs: dict[str, np.ndarray], budget_s: float = 3.0) -> dict | None:
        """Per-op times by prefix differences (``harness.backends.op_profile``); None where the flatbuffer
        tools of ai_edge_litert are missing (the tflite-runtime venv)."""
        from harness.backends.op_profile import tflite_prefix_profile

        def set_inputs(it):
            for t in self._in:
                it.set_tensor(t.index, t.quantize(inputs[t.name]))
        return tflite_prefix_profile(self._path, self._interpreter_class(), self._threads, set_inputs, budget_s)

    def profile(self) -> dict | None:
        if self._it is None:
            return None
        return {"quantized_inputs": [t.name for t in self._in if t.scale is not None],
                "quantized_outputs": [t.name for t in self._out if t.scale is not None],
                "tensors": len(self._it.get_tensor_details())}
