"""I/O adapters: run a model file whose layout differs from its task's contract.

An imported file (``blendbench import``) keeps its own tensor names and shapes;
the adapter recorded in its manifest entry maps them onto the task's contract:

    {"name": "mediapipe-landmarks" | "mediapipe-blendshapes" | "transpose" | "reshape" | "none",
     "inputs":  [{"task": "image", "file": "input_12", "shape": [1, 256, 256, 3],
                  "task_shape": [1, 256, 256, 3],
                  "scale": 1.0, "offset": 0.0,                     # file value = task value * scale + offset
                  "transpose": [0, 3, 1, 2]}],     # only for an image in the other layout: numpy axes taking the
                                                   # task's tensor (NHWC) to the file's (NCHW), or the reverse
     "outputs": [{"task": "landmarks", "file": "Identity", "shape": [1, 478, 3], "file_shape": [1, 1, 1, 1434]}],
     "dropped": [{"file": "Identity_1", "shape": [1, 1, 1, 1], "why": "face flag"}],
     "missing": ["rotation6d"],                           # task outputs the file does not have
     "notes": ["input 'x' is NCHW [1, 3, 256, 256]: ..."],   # what the adapter does, in words
     "file_inputs": [names], "file_outputs": [names]}     # the file's own I/O, in model order

:func:`detect` builds that record from the file's I/O by SHAPE: a file tensor serves a task tensor when
their shapes are equal apart from size-1 dimensions; an image input (rank 4, 1, 3 or 4 channels) in NCHW
where the task's is NHWC (or the reverse) is transposed; a known layout (``KNOWN``: MediaPipe's files, by
their exact shapes) maps its outputs as listed there. Anything else is a ValueError naming the expected and
the found shapes. :class:`AdaptedBackend` wraps a loaded backend in the worker so the harness sees the
task's names and shapes. numpy only: the worker imports this module in side venvs (tflite-runtime) too.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

# Known layouts, matched on the file's exact shapes: task, file input shapes, file output shapes, the task
# output each file output serves (None: not part of the task) and why the others are dropped.
KNOWN = {
    "mediapipe-landmarks": ("landmarks", [(1, 256, 256, 3)], [(1, 1, 1, 1434), (1, 1, 1, 1), (1, 1)],
                            ["landmarks", None, None],
                            {1: "face flag (presence logit)", 2: "second flag output, not part of the task"}),
    "mediapipe-blendshapes": ("blendshapes", [(1, 146, 2)], [(52,)], ["blendshapes"], {}),
}
# what a row says its reference is when the import named none (``harness.imports.importer``)
NO_REFERENCE = "none (no reference given)"
# numpy axes from one image layout to the other, applied to the task's tensor
_TRANSPOSES = {(0, 3, 1, 2): ("NHWC", "NCHW"), (0, 2, 3, 1): ("NCHW", "NHWC")}


def _dims(shape) -> list[int]:
    return [int(d) for d in shape]


def same_shape(a, b) -> bool:
    """Equal apart from size-1 dimensions ((52,) is (1, 52); (1, 1434) is not (1, 478, 3))."""
    return [d for d in _dims(a) if d != 1] == [d for d in _dims(b) if d != 1]


def image_transpose(task_shape, file_shape) -> list[int] | None:
    """The axes taking a rank-4 image of ``task_shape`` to ``file_shape`` (NHWC <-> NCHW, 1, 3 or 4
    channels), or None when the file's shape is not the task's in the other layout."""
    if len(task_shape) != 4 or same_shape(task_shape, file_shape):
        return None
    for axes in _TRANSPOSES:
        moved = [int(task_shape[a]) for a in axes]
        channels = moved[1] if axes == (0, 3, 1, 2) else moved[3]
        if channels in (1, 3, 4) and same_shape(moved, file_shape):
            return list(axes)
    return None


def _match_inputs(task_inputs, file_inputs, scale: float, offset: float) -> tuple[list, list]:
    """(input records, notes): file inputs by name when the names agree, else in order; by shape."""
    if len(file_inputs) != len(task_inputs):
        raise ValueError(f"has {len(file_inputs)} inputs {[n for n, _ in file_inputs]}, "
                         f"the task takes {len(task_inputs)} {[n for n, _ in task_inputs]}")
    names = dict(file_inputs)
    by_name = {n for n, _ in task_inputs} == set(names)
    ins, notes = [], []
    for (tn, ts), (fn, fs) in zip(task_inputs, file_inputs):
        if by_name:
            fn, fs = tn, names[tn]
        rec = {"task": tn, "file": fn, "shape": _dims(fs), "task_shape": _dims(ts), "scale": float(scale),
               "offset": float(offset)}
        if not same_shape(ts, fs):
            axes = image_transpose(ts, fs)
            if axes is None:
                raise ValueError(f"input {fn!r} has shape {_dims(fs)}, the task's {tn!r} is {_dims(ts)} (shapes "
                                 f"must be equal apart from size-1 dimensions, or the image in NCHW / NHWC)")
            rec["transpose"] = axes
            src, dst = _TRANSPOSES[tuple(axes)]
            notes.append(f"input {fn!r} is {dst} {_dims(fs)}: the task's {tn!r} {src} {_dims(ts)} is transposed "
                         f"(axes {axes})")
        ins.append(rec)
    return ins, notes


def _known_layout(task: str, file_inputs, file_outputs):
    shapes_in = [tuple(_dims(s)) for _, s in file_inputs]
    shapes_out = [tuple(_dims(s)) for _, s in file_outputs]
    return next(((k, serves, notes) for k, (ktask, kin, kout, serves, notes) in KNOWN.items()
                 if (task == ktask or task.startswith(ktask + "-")) and shapes_in == kin and shapes_out == kout),
                None)


def _match_outputs(task_outputs, primary: str, file_outputs, serves=None) -> tuple[list, list, set]:
    """(output records, missing task outputs, used file output indices). ``serves``: a known layout's
    list of the task output each file output gives; else by shape, a same-named file output first."""
    outs, missing, used = [], [], set()
    # a file output named after a task output serves that one only
    reserved = {i for i, (fn, _) in enumerate(file_outputs) if fn in {n for n, _ in task_outputs}}
    for tn, ts in task_outputs:
        if serves is not None:
            hit = next((i for i, s in enumerate(serves) if s == tn), None)
        else:
            named = next((i for i, (fn, _) in enumerate(file_outputs) if fn == tn), None)
            if named is not None and not same_shape(file_outputs[named][1], ts):
                raise ValueError(f"output {tn!r} has shape {_dims(file_outputs[named][1])}, the task's is "
                                 f"{_dims(ts)} (shapes must be equal apart from size-1 dimensions)")
            hit = named if named is not None else next(
                (i for i, (_, fs) in enumerate(file_outputs)
                 if i not in used | reserved and same_shape(fs, ts)), None)
        if hit is None:
            if tn == primary:
                found = ", ".join(f"{n!r} {_dims(s)}" for n, s in file_outputs) or "none"
                raise ValueError(f"no output of shape {_dims(ts)} (apart from size-1 dimensions) for the task's "
                                 f"{tn!r}; the file's outputs: {found}")
            missing.append(tn)
            continue
        used.add(hit)
        fn, fs = file_outputs[hit]
        outs.append({"task": tn, "file": fn, "shape": _dims(ts), "file_shape": _dims(fs)})
    return outs, missing, used


def detect(task: str, task_inputs: list[tuple[str, tuple]], task_outputs: list[tuple[str, tuple]], primary: str,
           file_inputs: list[tuple[str, tuple]], file_outputs: list[tuple[str, tuple]],
           input_scale: float = 1.0, input_offset: float = 0.0) -> dict:
    """The adapter record for a file (module docstring), or ValueError naming the expected and found shapes.
    ``primary`` (the task's scored output) must be found; the other task outputs may be missing."""
    ins, notes = _match_inputs(task_inputs, file_inputs, input_scale, input_offset)
    known = _known_layout(task, file_inputs, file_outputs)
    outs, missing, used = _match_outputs(task_outputs, primary, file_outputs, known[1] if known else None)
    if known:
        notes += [f"output {o['file']!r} {o['file_shape']} is the task's {o['task']!r} {o['shape']} "
                  f"({known[0]} layout)" for o in outs if not same_shape(o["file_shape"], o["shape"])]
    identity = (not missing and len(outs) == len(file_outputs) and input_scale == 1.0 and input_offset == 0.0
                and all(i["task"] == i["file"] and i["shape"] == i["task_shape"] for i in ins)
                and all(o["task"] == o["file"] and o["shape"] == o["file_shape"] for o in outs))
    if known:
        name = known[0]
    else:
        name = "none" if identity else "transpose" if any("transpose" in i for i in ins) else "reshape"
    why = known[2] if known else {}
    dropped = [{"file": n, "shape": _dims(s), "why": why.get(i, "not part of the task")}
               for i, (n, s) in enumerate(file_outputs) if i not in used]
    return {"name": name, "inputs": ins, "outputs": outs, "dropped": dropped, "missing": missing, "notes": notes,
            "file_inputs": [n for n, _ in file_inputs], "file_outputs": [n for n, _ in file_outputs]}


def _own_name(name: str, own: list[str], k: int) -> str:
    """``name`` if the runtime has it, else the runtime's ``k``-th name (same position in the file)."""
    return name if name in own or k >= len(own) else own[k]


class AdaptedBackend:
    """A loaded backend seen through an adapter: task names and shapes in, task names and shapes out."""

    def __init__(self, backend, adapter: dict):
        self._b = backend
        self._a = adapter
        for i in adapter["inputs"]:     # an element-count reshape (older imports) would scramble the input
            ts = i.get("task_shape") or i["shape"]
            if not (same_shape(ts, i["shape"]) or i.get("transpose")):
                raise ValueError(f"adapter maps the task's {i['task']!r} {list(ts)} onto {i['file']!r} "
                                 f"{list(i['shape'])} by reshaping: re-import the file (blendbench import)")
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
            if i.get("transpose"):      # an image in the other layout (NHWC <-> NCHW)
                x = x.reshape(i.get("task_shape") or x.shape).transpose(i["transpose"])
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
