"""Stages: one model of the pipeline, run in-process on a harness backend (the one the worker runs in its
subprocess, with the worker's name mapping), so the two stages may use different variants."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models.errors import BadInput

FILE_BACKENDS = {".onnx": "onnxruntime", ".tflite": "litert"}


class Stage:
    """One model: a registered name (torch, shipped weights or ``checkpoint``) or an exported .onnx/.tflite
    file on a harness backend. ``__call__(array)`` feeds the model's one input and returns its outputs in
    ``outputs`` order (a file's own names are mapped to them by name, else by position, as the worker does;
    default: the model's own order). ``task``: a file whose I/O does not line up with it (MediaPipe's landmark
    model: three outputs) runs through the adapter ``blendbench import`` would record (``harness.backends.adapters``);
    ``adapter`` is then its name, else None."""

    def __init__(self, ref: str, backend: str | None = None, threads: int = 1, checkpoint: str | None = None,
                 inputs: list[str] | None = None, outputs: list[str] | None = None, task: str | None = None):
        self.ref = ref
        suffix = Path(ref).suffix
        self.adapter, self._lean = None, None
        if suffix == ".tflite" and backend in (None, "litert") and _litert_present() and Path(ref).is_file():
            from harness.pipeline.engine import LiteEngine
            try:                        # the lean in-process LiteRT engine, when the file fits the task as it is
                self._lean = LiteEngine(ref, threads, outputs)
                self.kind = f"litert:{Path(ref).name}"
                return
            except BadInput:            # another layout: the harness backend behind an import adapter (below)
                self._lean = None
        from harness.backends import BACKENDS, TorchBackend
        from harness.workers.worker import InputError, NameMap
        if suffix in FILE_BACKENDS:
            name = backend or FILE_BACKENDS[suffix]
            if name not in BACKENDS:
                raise BadInput(f"--backend {name!r}: unknown; known: {', '.join(BACKENDS)}")
            b = BACKENDS[name]()
            ok, why = b.available()
            if not ok:
                raise BadInput(f"{ref}: backend {name} unavailable ({why})")
            if not Path(ref).is_file():
                raise BadInput(f"{ref}: model file not found")
            b.load(Path(ref), threads)
            self.kind = f"{name}:{Path(ref).name}"
        else:
            b = TorchBackend(checkpoint)
            try:
                b.load(ref, threads)
            except KeyError as e:                       # not a registered model
                raise BadInput(str(e.args[0])) from None
            except ValueError as e:                     # a checkpoint that does not fit it
                raise BadInput(str(e)) from None
            self.kind = f"torch:{ref}"
        try:
            self._names = NameMap(b, inputs, outputs)
        except InputError as e:
            if task is None or suffix not in FILE_BACKENDS:
                raise BadInput(f"{ref}: {e}") from None
            b = self._adapted(b, ref, suffix, task, outputs)
            self._names = NameMap(b, inputs, outputs)
        if len(self._names.inp) != 1:
            raise BadInput(f"{ref}: a pipeline stage takes one input, the model has {list(self._names.inp)}")
        (self._in,) = self._names.inp
        self._outs = list(self._names.out)
        self._backend = b

    def _adapted(self, b, ref: str, suffix: str, task: str, outputs: list[str] | None):
        """``b`` behind the adapter of its file for ``task``, or BadInput saying why the file does not fit."""
        from harness.backends.adapters import AdaptedBackend
        from harness.imports.importer import adapter_for
        from models.registry import get_model
        adapter = adapter_for(Path(ref), suffix[1:], get_model(task))
        lacking = [o for o in adapter.get("missing", []) if outputs is None or o in outputs]
        if lacking:
            raise BadInput(f"{ref}: has no {', '.join(lacking)} output, which the pipeline's {task} stage needs")
        self.adapter = adapter.get("name")
        return AdaptedBackend(b, adapter)

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        if self._lean is not None:
            return self._lean(x)
        out = self._names.back(self._backend.run(self._names.feed({self._in: np.ascontiguousarray(x, np.float32)})))
        return [out[n] for n in self._outs]


def _litert_present() -> bool:
    import importlib.util
    return importlib.util.find_spec("ai_edge_litert") is not None


def landmark_pass(stage: Stage, x: np.ndarray, mirror: bool = False) -> np.ndarray:
    """(478, 3) crop-pixel landmarks of one (1, 256, 256, 3) crop through a landmark ``stage``; ``mirror``: the mean
    of the crop's and its mirror image's (``models.landmarks.mirror``: two runs of the stage)."""
    from models.landmarks.mirror import mirror_average

    def run(batch: np.ndarray) -> np.ndarray:
        return np.asarray(stage(batch)[0], np.float32).reshape(len(batch), 478, 3)
    return (mirror_average(run, x) if mirror else run(np.asarray(x, np.float32)))[0]
