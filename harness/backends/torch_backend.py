"""PyTorch eager on CPU: the reference every variant is compared with.

Its "artifact" is a registered model name (``models.registry.load_model``,
shipped weights) or a ``.pt`` file written by :func:`write_reference` (a whole
pickled module plus its I/O names: the harness's reference, built from the
checkpoint a variant was exported from, ``harness.gate.reference``). torch is imported in ``load`` only.
"""
from __future__ import annotations

import importlib.metadata
import importlib.util
from pathlib import Path
from typing import Callable

import numpy as np


class TorchBackend:
    name = "torch"
    formats = ("torch",)
    python = None
    warm_imports = ("numpy", "torch")    # harness.workers.worker_server

    def __init__(self, checkpoint: str | None = None):
        self.checkpoint = checkpoint        # for a registered name: weights other than the shipped ones
        self._module = None
        self._inputs: list[tuple[str, tuple[int, ...], str]] = []
        self._outputs: list[str] = []

    def version(self) -> str:
        return importlib.metadata.version("torch")

    def available(self) -> tuple[bool, str]:
        if importlib.util.find_spec("torch") is None:
            return False, "torch not installed"
        return True, ""

    def load(self, path: Path | str, threads: int) -> None:
        import torch
        torch.set_num_threads(threads)
        ref = str(path)
        if ref.endswith(".pt"):
            if not Path(ref).is_file():
                raise FileNotFoundError(f"{ref}: reference module file not found")
            blob = torch.load(ref, map_location="cpu", weights_only=False)
            module, inputs, outputs = blob["module"], blob["inputs"], blob["outputs"]
        else:
            from models.registry import get_model, load_model
            spec = get_model(ref)
            module = load_model(ref, self.checkpoint)
            inputs = [(t.name, tuple(t.shape), t.dtype) for t in spec.inputs]
            outputs = [t.name for t in spec.outputs]
        self._module = module.eval()
        self._inputs = [(n, tuple(s), d) for n, s, d in inputs]
        self._outputs = list(outputs)

    def input_meta(self) -> list[tuple[str, tuple[int, ...], str]]:
        return list(self._inputs)

    def output_names(self) -> list[str]:
        return list(self._outputs)

    def _tensors(self, inputs: dict[str, np.ndarray]):
        import torch
        return [torch.from_numpy(np.ascontiguousarray(inputs[n], dtype=d)) for n, _, d in self._inputs]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        import torch
        with torch.inference_mode():
            outs = self._module(*self._tensors(inputs))
        if not isinstance(outs, (tuple, list)):
            outs = (outs,)
        return {n: o.numpy() for n, o in zip(self._outputs, outs)}

    def bare(self, inputs: dict[str, np.ndarray]) -> Callable[[], object]:
        import torch
        module, tensors = self._module, self._tensors(inputs)

        def call():
            with torch.inference_mode():
                return module(*tensors)
        return call

    def op_profile(self, inputs: dict[str, np.ndarray], budget_s: float = 1.0) -> dict:
        from harness.backends.op_profile import torch_profile
        return torch_profile(self.bare(inputs), budget_s)

    def profile(self) -> dict | None:
        return None


def write_reference(spec, path: Path, checkpoint: Path | None = None) -> Path:
    """Pickle ``spec``'s eval-mode module with ``checkpoint``'s weights (None: the spec's own build)
    and its I/O names, for the torch backend to load in a worker. Returns ``path``."""
    import torch
    from models.registry import load_checkpoint_module
    module = load_checkpoint_module(checkpoint, spec.build) if checkpoint else spec.build()
    blob = {"module": module.eval(), "model": spec.name,
            "inputs": [(t.name, tuple(t.shape), t.dtype) for t in spec.inputs],
            "outputs": [t.name for t in spec.outputs]}
    from models.atomic import atomic_open
    with atomic_open(path) as f:
        torch.save(blob, f)
    return Path(path)
