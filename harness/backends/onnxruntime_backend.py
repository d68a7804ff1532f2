"""ONNX Runtime, CPU execution provider, ``intra_op_num_threads = threads``."""
from __future__ import annotations

import importlib.metadata
import importlib.util
from pathlib import Path
from typing import Callable

import numpy as np

_ORT_DTYPES = {"tensor(float)": "float32", "tensor(float16)": "float16", "tensor(double)": "float64",
               "tensor(int8)": "int8", "tensor(uint8)": "uint8", "tensor(int32)": "int32",
               "tensor(int64)": "int64"}


class OnnxRuntimeBackend:
    name = "onnxruntime"
    formats = ("onnx",)
    python = None
    warm_imports = ("numpy", "onnxruntime")    # harness.workers.worker_server: imported once, forked per job

    def __init__(self):
        self._sess = None
        self._inputs: list = []
        self._outputs: list[str] = []

    def version(self) -> str:
        return importlib.metadata.version("onnxruntime")

    def available(self) -> tuple[bool, str]:
        if importlib.util.find_spec("onnxruntime") is None:
            return False, "onnxruntime not installed (pip install onnxruntime)"
        return True, ""

    def load(self, path: Path, threads: int) -> None:
        import onnxruntime as ort
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: model file not found")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self._sess = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
        self._inputs = self._sess.get_inputs()
        self._outputs = [o.name for o in self._sess.get_outputs()]
        self._path, self._threads = path, threads

    def input_meta(self) -> list[tuple[str, tuple[int, ...], str]]:
        return [(i.name, tuple(d if isinstance(d, int) else -1 for d in i.shape), _ORT_DTYPES.get(i.type, i.type))
                for i in self._inputs]

    def output_names(self) -> list[str]:
        return list(self._outputs)

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feed = {i.name: inputs[i.name] for i in self._inputs}
        return dict(zip(self._outputs, self._sess.run(self._outputs, feed)))

    def bare(self, inputs: dict[str, np.ndarray]) -> Callable[[], object]:
        """The engine call alone, feed prepared once."""
        sess, outs = self._sess, self._outputs
        feed = {i.name: inputs[i.name] for i in self._inputs}
        return lambda: sess.run(outs, feed)

    def op_profile(self, inputs: dict[str, np.ndarray], budget_s: float = 1.5) -> dict:
        """Node kernel times from ONNX Runtime's own profiler, in a second session of the same file."""
        from harness.backends.op_profile import ort_profile
        return ort_profile(self._path, self._threads, {i.name: inputs[i.name] for i in self._inputs}, budget_s)

    def profile(self) -> dict | None:
        if self._sess is None:
            return None
        return {"providers": self._sess.get_providers()}
