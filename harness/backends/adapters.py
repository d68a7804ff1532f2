"""I/O adapters: run a model file whose layout differs from its task's contract.

An imported file (``blendbench import``) keeps its own tensor names and shapes;
the adapter recorded in its manifest entry maps them onto the task's contract:

    {"name": "mediapipe-landmarks" | "mediapipe-blendshapes" | "reshape" | "none",
     "inputs":  [{"task": "image", "file": "input_12", "shape": [1, 256, 256, 3],
                  "task_shape": [1, 256, 256, 3], "scale": 1.0, "offset": 0.0}],         # file value = task value * scale + offset
     "outputs": [{"task": "landmarks", "file": "Identity", "shape": [1, 478, 3]}],
     "dropped": [{"file": "Identity_1", "shape": [1, 1, 1, 1], "why": "face flag"}],
     "missing": ["rotation6d"],                           # task outputs the file does not have
     "file_inputs": [names], "file_outputs": [names]}     # the file's own I/O, in model order

:func:`detect` builds that record from the file's I/O (element counts decide
which file tensor feeds which task tensor; the known layouts get their name).
:class:`AdaptedBackend` wraps a loaded backend in the worker so the harness
sees the task's names and shapes. numpy only: the worker imports this module
in side venvs (tflite-runtime) too.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

# Known layouts: (task, file input shapes, file output shapes) -> adapter name and what the extra outputs are.
KNOWN = {
    "mediapipe-landmarks": ("landmarks", [(1, 256, 256, 3)], [(1, 1, 1, 1434), (1, 1, 1, 1), (1, 1)],
                            {1: "face flag (presence logit)", 2: "second flag output, not part of the task"}),
    "mediapipe-blendshapes": ("blendshapes", [(1, 146, 2)], [(52,)], {}),
}


def _count(shape) -> int:
    return int(np.prod([d for d in shape if d > 0])) if shape else 1


def detect(task: str, task_inputs: list[tuple[str, tuple]], task_outputs: list[tuple[str, tuple]], primary: str,
           file_inputs: list[tuple[str, tuple]], file_outputs: list[tuple[str, tuple]],
           input_scale: float = 1.0, input_offset: float = 0.0) -> dict:
    """The adapter record for a file, or ValueError saying why the file does not fit the task.

    Inputs: one file input per task input with the same element count (in order). Outputs: each
    task output takes the first unused file output with its element count; ``primary`` (the task's
    scored output) must be found; the other task outputs may be missing (listed in ``missing``)."""
    if len(file_inputs) != len(task_inputs):
        raise ValueError(f"has {len(file_inputs)} inputs {[n for n, _ in file_inputs]}, "
                         f"the task takes {len(task_inputs)} {[n for n, _ in task_inputs]}")
    ins = []
    for (tn, ts), (fn, fs) in zip(task_inputs, file_inputs):
        if _count(ts) != _count(fs):
            raise ValueError(f"input {fn!r} has shape {list(fs)}, the task's {tn!r} is {list(ts)}")
        ins.append({"task": tn, "file": fn, "shape": [int(d) for d in fs], "task_shape": [int(d) for d in ts],
                    "scale": float(input_scale),
                    "offset": float(input_offset)})
    used, outs, missing = set(), [], []
    for tn, ts in task_outputs:
        hit = next((i for i, (_, fs) in enumerate(file_outputs) if i not in used and _count(fs) == _count(ts)), None)
        if hit is None:
            missing.append(tn)
            continue
        used.add(hit)
        outs.append({"task": tn, "file": file_outputs[hit][0], "shape": [int(d) for d in ts]})
    if primary in missing:
        shapes = [list(s) for _, s in file_outputs]
        want = dict(task_outputs)[primary]
        raise ValueError(f"no output with {_count(want)} values for the task's {primary!r} {list(want)} "
                         f"(outputs: {shapes})")
    shapes_in = [tuple(int(d) for d in s) for _, s in file_inputs]
    shapes_out = [tuple(int(d) for d in s) for _, s in file_outputs]
    known = next(((k, notes) for k, (ktask, kin, kout, notes) in KNOWN.items()
                  if (task == ktask or task.startswith(ktask + "-")) and shapes_in == kin and shapes_out == kout),
                 None)
    identity = (not missing and len(outs) == len(file_outputs) and input_scale == 1.0 and input_offset == 0.0
                and all(i["task"] == i["file"] and i["shape"] == list(ts) for i, (_, ts) in zip(ins, task_inputs))
                and all(o["task"] == o["file"] and o["shape"] == list(shapes_out[k])
                        for k, o in enumerate(outs)))
    name, known_notes = known if known else ("none" if identity else "reshape", {})
    dropped = [{"file": n, "shape": [int(d) for d in s], "why": known_notes.get(i, "not part of the task")}
               for i, (n, s) in enumerate(file_outputs) if i not in used]
    return {"name": name, "inputs": ins, "outputs": outs, "dropped": dropped, "missing": missing,
            "file_inputs": [n for n, _ in file_inputs], "file_outputs": [n for n, _ in file_outputs]}


def _own_name(name: str, own: list[str], k: int) -> str:
    """``name`` if the runtime has it, else the runtime's ``k``-th name (same position in the file)."""
    return name if name in own or k >= len(own) else own[k]


class AdaptedBackend:
    """A loaded backend seen through an adapter: task names and shapes in, task names and shapes out."""

    def __init__(self, backend, adapter: dict):
        self._b = backend
        self._a = adapter
        order = [n for n, _s, _d in backend.input_meta()] if hasattr(backend, "input_meta") else []
        meta = {n: (tuple(s), d) for n, s, d in backend.input_meta()} if hasattr(backend, "input_meta") else {}
        self._meta = meta
        self.name = backend.name
        # the adapter names the file's tensors as the importing runtime saw them; another runtime may name
        # them otherwise (OpenCV's TFLite importer: no "serving_default_...:0"), so by position then
        self._in = {i["file"]: _own_name(i["file"], order, k) for k, i in enumerate(adapter["inputs"])}
        outs = list(backend.output_names()) if hasattr(backend, "output_names") else []
        files = adapter.get("file_outputs") or [o["file"] for o in adapter["outputs"]]
        self._out = {f: _own_name(f, outs, k) for k, f in enumerate(files)}

    def version(self) -> str:
        return self._b.version()

    def input_meta(self) -> list[tuple[str, tuple[int, ...], str]]:
        out = []
        for i in self._a["inputs"]:
            dtype = self._meta.get(i["file"], (None, "float32"))[1]
            out.append((i["task"], tuple(i.get("task_shape") or i["shape"]), dtype))
        return out

    def output_names(self) -> list[str]:
        return [o["task"] for o in self._a["outputs"]]

    def _feed(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feed = {}
        for i in self._a["inputs"]:
            x = np.asarray(inputs[i["task"]], dtype=np.float32)
            if i.get("scale", 1.0) != 1.0 or i.get("offset", 0.0) != 0.0:
                x = x * np.float32(i["scale"]) + np.float32(i["offset"])
            feed[self._in[i["file"]]] = np.ascontiguousarray(x.reshape(i["shape"]), dtype=np.float32)
        return feed

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        res = self._b.run(self._feed(inputs))
        return {o["task"]: np.asarray(res[self._out.get(o["file"], o["file"])]).reshape(o["shape"])
                for o in self._a["outputs"]}

    def bare(self, inputs: dict[str, np.ndarray]) -> Callable[[], object] | None:
        return self._b.bare(self._feed(inputs)) if hasattr(self._b, "bare") else None

    def op_profile(self, inputs: dict[str, np.ndarray]) -> dict | None:
        return self._b.op_profile(self._feed(inputs)) if callable(getattr(self._b, "op_profile", None)) else None

    def profile(self) -> dict | None:
        prof = self._b.profile()
        return {**(prof or {}), "adapter": self._a.get("name")}
