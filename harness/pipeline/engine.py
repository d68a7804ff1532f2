"""A shipped TFLite file on LiteRT's interpreter (its default XNNPACK delegate), in this process, lean.

``blendbench run``'s default path runs the deployment files through this class instead of a harness backend
(``harness.pipeline.stage.Stage``): importing ``harness.backends`` loads every engine's module (about a second of a
CLI call's start). The exported files have a fixed batch of one (re-sizing the interpreter to a batch of two fails
in XNNPACK's reshape), so a batch is one call per item. Inputs and outputs are taken in the file's
``serving_default`` signature order (litert-torch names them ``args_0``..., ``output_0``... in the torch forward's
order): by the task's output names when the signature has them, else by position (as the bench worker's
``NameMap`` does). Quantized input/output tensors are converted with their scale and zero point, as ``harness.backends._tflite`` does.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from models.errors import BadInput


def _natural(name: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


class LiteEngine:
    """``__call__(x)``: the file's outputs (a list, signature order) for the batch ``x`` of its one input."""

    def __init__(self, path: str | Path, threads: int = 1, outputs: list[str] | None = None):
        self.path = Path(path)
        if not self.path.is_file():
            raise BadInput(f"{self.path}: model file not found")
        self.threads = int(threads)
        it, ins, outs = self._interpreter()
        if len(ins) != 1:
            raise BadInput(f"{self.path}: a pipeline stage takes one input, the file has {len(ins)}")
        if outputs is not None:
            names = {o["_sig"]: o for o in outs}
            if set(names) == set(outputs):
                outs = [names[n] for n in outputs]          # the signature names the task's outputs
            elif len(outs) != len(outputs):
                raise BadInput(f"{self.path}: {len(outs)} outputs {sorted(names)}, the task has {list(outputs)}")
        self.input_shape = tuple(int(s) for s in ins[0]["shape"])
        self._it, self._in, self._outs = it, ins[0], outs

    def _interpreter(self):
        from ai_edge_litert.interpreter import Interpreter
        it = Interpreter(model_path=str(self.path), num_threads=self.threads)
        it.allocate_tensors()
        ins = {int(d["index"]): d for d in it.get_input_details()}
        outs = {int(d["index"]): d for d in it.get_output_details()}
        sigs = it._get_full_signature_list() if hasattr(it, "_get_full_signature_list") else {}
        if sigs:
            runner_sig = sigs["serving_default" if "serving_default" in sigs else sorted(sigs)[0]]
            ins_l = [{**ins[int(i)], "_sig": n} for n, i in sorted(runner_sig["inputs"].items(),
                                                                   key=lambda kv: _natural(kv[0]))]
            outs_l = [{**outs[int(i)], "_sig": n} for n, i in sorted(runner_sig["outputs"].items(),
                                                                    key=lambda kv: _natural(kv[0]))]
        else:
            ins_l = [{**d, "_sig": d["name"]} for d in ins.values()]
            outs_l = [{**d, "_sig": d["name"]} for d in outs.values()]
        return it, ins_l, outs_l

    def __call__(self, x: np.ndarray) -> list[np.ndarray]:
        """Outputs for a batch ``x`` (N, ...) of the input: one invocation per item, stacked."""
        x = np.asarray(x, np.float32)
        it, inp, outs = self._it, int(self._in["index"]), self._outs
        got = []
        for item in x:
            it.set_tensor(inp, _to_input(np.ascontiguousarray(item[None]), self._in))
            it.invoke()
            got.append([_from_output(it.get_tensor(int(o["index"])), o) for o in outs])
        return got[0] if len(got) == 1 else [np.concatenate(parts) for parts in zip(*got)]


def _to_input(x: np.ndarray, d: dict) -> np.ndarray:
    dtype = np.dtype(d["dtype"])
    scale, zp = d.get("quantization", (0.0, 0))
    if dtype.kind not in "iu" or not scale:
        return x.astype(dtype, copy=False)
    info = np.iinfo(dtype)
    return np.clip(np.round(x / scale) + zp, info.min, info.max).astype(dtype)


def _from_output(y: np.ndarray, d: dict) -> np.ndarray:
    scale, zp = d.get("quantization", (0.0, 0))
    if np.dtype(d["dtype"]).kind not in "iu" or not scale:
        return y
    return ((y.astype(np.float32) - zp) * scale).astype(np.float32)
