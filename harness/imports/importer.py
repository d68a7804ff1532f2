"""``blendbench import``: bring any ONNX / TFLite file of a task into an artifact folder.

The file's inputs and outputs are checked against the task's contract
(``models.registry``: ``blendshapes`` or ``landmarks``) by shape, and an adapter is
recorded when the layout differs (``harness.backends.adapters``: size-1 dimensions, an image
input in NCHW transposed to the task's NHWC or the reverse, MediaPipe's known layouts: its landmark
model gives (1, 1, 1, 1434) + a face flag, its blendshape model 52 scores and no rotation); any
other shape is refused with one line naming the expected and found shapes. The file is copied to
``DIR/imported/<name>.<ext>`` and listed in ``DIR/manifest.json`` beside (or instead of) exported
variants, with the fields every entry has plus::

    "task": "landmarks", "release": "mediapipe", "imported": {"source", "source_sha256"},
    "adapter": {...} (harness.backends.adapters), "compare_outputs": ["blendshapes"],
    "notes": ["input 'x' is NCHW ...: transposed"],                 # what the adapter does, in words
    "reference": {"kind": "self", "parity": false, "name": "none (no reference given)"}
                                                                    # no --reference: task metrics only
               | {"kind": "task"}                                   # --reference task: blendbench's own torch fp32
               | {"kind": "checkpoint", "path": "imported/x.pt", "sha256", "bytes"}   # torch, these weights
               | {"kind": "file", "path": "imported/x.tflite", "format", "sha256", "bytes", "adapter"}
               | {"kind": "self"},                                 # the file itself on its primary runtime
    "licence": str | null

so validate, bench, report and nightly run it like an exported variant and
each row can say what it was compared with. Without ``--reference`` a file has no parity reference:
a foreign file compared with blendbench's own model says nothing about its conversion. Its rows carry
the task metrics on the held-out sets (MNE, ``spec.score``; NME / MAE where labelled data is given)
and say "none (no reference given)"; no parity bound applies to them (validate: "task metrics only").
The manifest format knows the reference kinds task / self / checkpoint / file, so this is recorded as
kind "self" with ``"parity": false``: the file runs on its primary runtime only as the metrics' input,
nothing is judged against it.
"""
from __future__ import annotations

import re
from datetime import datetime, timezone
from pathlib import Path

from models.errors import BadInput

from harness.backends.adapters import NO_REFERENCE, detect

FORMAT_OF = {".onnx": "onnx", ".tflite": "tflite"}
REFERENCE_KINDS = ("task", "self")
NO_REFERENCE_NOTE = ("no reference given: task metrics only (MNE on the held-out sets), no parity bounds; "
                     "give --reference (the float original: .pt, .onnx or .tflite; or self / task) for parity")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


def file_format(path: Path) -> str:
    fmt = FORMAT_OF.get(path.suffix.lower())
    if fmt is None:
        raise BadInput(f"{path}: not an .onnx or .tflite file")
    return fmt


def file_io(path: Path, fmt: str) -> tuple[list[tuple[str, tuple]], list[tuple[str, tuple]]]:
    """([(name, shape)] inputs, [(name, shape)] outputs) as the format's primary runtime presents them
    (the names the worker will see)."""
    if fmt == "tflite":
        from harness.backends.litert import LiteRTBackend
        b = LiteRTBackend()
        b.load(path, 1)
        return [(n, tuple(s)) for n, s, _ in b.input_meta()], [(t.name, t.shape) for t in b._out]
    from harness.backends.onnxruntime_backend import OnnxRuntimeBackend
    b = OnnxRuntimeBackend()
    b.load(path, 1)
    dims = lambda s: tuple(d if isinstance(d, int) else 1 for d in s)  # noqa: E731  (a symbolic batch dim is 1)
    return ([(i.name, dims(i.shape)) for i in b._sess.get_inputs()],
            [(o.name, dims(o.shape)) for o in b._sess.get_outputs()])


def detect_precision(data: bytes, fmt: str, op_counts: dict[str, int]) -> str:
    """fp32 / fp16 / int8-dynamic / int8-static from the file's ops and weight types."""
    keys = list(op_counts)
    if fmt == "tflite":
        compute = [k for k in keys if not k.startswith(("QUANTIZE", "DEQUANTIZE"))]
        if any(k.endswith("[int8]") or k.endswith("[int16,int8]") for k in compute):
            return "int8-static"
        if any("int8" in k for k in compute):
            return "int8-dynamic"
        if any("float16" in k for k in keys):
            return "fp16"
        return "fp32"
    base = {k.split(".")[-1] for k in keys}
    if base & {"DynamicQuantizeLinear", "MatMulInteger", "ConvInteger"}:
        return "int8-dynamic"
    if base & {"QuantizeLinear", "QLinearConv", "QLinearMatMul"}:
        return "int8-static"
    import onnx
    model = onnx.load_from_string(data)
    if any(t.data_type == onnx.TensorProto.FLOAT16 for t in model.graph.initializer):
        return "fp16"
    return "fp32"


def _task_io(spec) -> tuple[list, list, str]:
    return ([(t.name, tuple(t.shape)) for t in spec.inputs], [(t.name, tuple(t.shape)) for t in spec.outputs],
            spec.outputs[0].name)


def adapter_for(path: Path, fmt: str, spec, input_range: tuple[float, float] = (0.0, 1.0)) -> dict:
    """The adapter of ``path`` for ``spec``'s task, or BadInput naming the mismatch."""
    try:
        fin, fout = file_io(path, fmt)
    except BadInput:
        raise
    except Exception as e:   # the runtime refuses the file
        raise BadInput(f"{path}: the {fmt} runtime cannot load it ({type(e).__name__}: "
                       f"{str(e).strip().splitlines()[0][:200] if str(e).strip() else ''})") from None
    lo, hi = input_range
    tin, tout, primary = _task_io(spec)
    try:
        # the task's inputs are in [0, 1] (image) or pixels (landmarks); a file wanting [lo, hi] gets x*(hi-lo)+lo
        return detect(spec.name, tin, tout, primary, fin, fout, input_scale=hi - lo, input_offset=lo)
    except ValueError as e:
        raise BadInput(f"{path}: does not fit the {spec.name} task: {e}") from None


def _copy_in(src: Path, root: Path, stem: str) -> tuple[str, str, int]:
    from models.atomic import atomic_write
    from quantization.manifest import sha256_bytes
    data = src.read_bytes()
    rel = f"imported/{stem}{src.suffix.lower()}"
    atomic_write(root / rel, data)
    return rel, sha256_bytes(data), len(data)


def _reference(ref: str | None, spec, root: Path, name: str) -> dict:
    if ref is None:
        return {"kind": "self", "parity": False, "name": NO_REFERENCE, "note": NO_REFERENCE_NOTE}
    if ref == "task":
        return {"kind": "task", "name": f"{spec.name}.torch.fp32 (blendbench's own model of the task)"}
    if ref == "self":
        return {"kind": "self", "name": f"{name} on its format's primary runtime"}
    path = Path(ref)
    if not path.is_file():
        raise BadInput(f"--reference {ref}: no such file (give a .pt checkpoint, an .onnx/.tflite file, "
                       f"'task' or 'self')")
    if path.suffix.lower() in (".pt", ".ckpt"):
        from models.registry import load_checkpoint_module
        try:
            load_checkpoint_module(path, spec.build)
        except ValueError as e:
            raise BadInput(f"--reference {ref}: {e}") from None
        rel, sha, size = _copy_in(path, root, f"{name}.reference")
        return {"kind": "checkpoint", "path": rel, "sha256": sha, "bytes": size, "name": f"{spec.name}.torch.fp32 ({path.name})"}
    fmt = file_format(path)
    _check_parses(path, fmt)
    adapter = adapter_for(path, fmt, spec)
    rel, sha, size = _copy_in(path, root, f"{name}.reference")
    return {"kind": "file", "path": rel, "format": fmt, "sha256": sha, "bytes": size, "adapter": adapter,
            "name": f"{path.name} ({fmt})"}


def _check_parses(path: Path, fmt: str) -> bytes:
    from quantization.manifest import check_artifact_bytes
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BadInput(f"{path}: cannot read ({e.strerror or type(e).__name__})") from None
    check_artifact_bytes(path, fmt, data)
    return data


def import_file(file: str | Path, task: str, name: str, into: str | Path, *, reference: str | None = None,
                release: str | None = None, input_range: tuple[float, float] = (0.0, 1.0),
                precision: str | None = None, licence: str | None = None) -> dict:
    """Check ``file`` against ``task``, copy it into ``into`` and list it in the manifest; returns the entry.
    An entry of the same name is replaced; the manifest's other entries are kept."""
    from models.registry import get_model
    from quantization import export_onnx, export_tflite
    from quantization.manifest import MANIFEST, SCHEMA, load_manifest, write_manifest
    from quantization.variants import PRECISIONS

    src, root = Path(file), Path(into)
    if not src.is_file():
        raise BadInput(f"{src}: no such model file")
    if not _NAME.match(name):
        raise BadInput(f"--name {name!r}: use letters, digits, '.', '_' or '-' (up to 100 characters)")
    try:
        spec = get_model(task)
    except KeyError as e:
        raise BadInput(f"--task {task}: {e.args[0]}") from None
    fmt = file_format(src)
    data = _check_parses(src, fmt)
    adapter = adapter_for(src, fmt, spec, input_range)
    ops = (export_onnx if fmt == "onnx" else export_tflite).op_counts(data)
    found = detect_precision(data, fmt, ops)
    if precision is not None and precision not in PRECISIONS:
        raise BadInput(f"--precision {precision}: not one of {', '.join(PRECISIONS)}")
    manifest = {"schema": SCHEMA, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "git_sha": None, "variants": []}
    if (root / MANIFEST).is_file():
        manifest = load_manifest(root)
    root.mkdir(parents=True, exist_ok=True)
    ref = _reference(reference, spec, root, name)
    rel, sha, size = _copy_in(src, root, name)
    present = {o["task"] for o in adapter["outputs"]}
    entry = {"name": name, "model": spec.name, "format": fmt, "precision": precision or found, "path": rel,
             "sha256": sha, "bytes": size, "op_counts": ops, "converter": {}, "source_checkpoint_sha256": None,
             "calibration": None,
             "inputs": [{"name": t.name, "shape": list(t.shape), "dtype": t.dtype} for t in spec.inputs],
             "outputs": [{"name": t.name, "shape": list(t.shape), "dtype": t.dtype}
                         for t in spec.outputs if t.name in present],
             "task": spec.name, "release": release or "imported", "detected_precision": found,
             "imported": {"source": str(src), "source_sha256": sha}, "adapter": adapter,
             "compare_outputs": [t.name for t in spec.outputs if t.name in present], "reference": ref,
             "notes": adapter["notes"] + ([NO_REFERENCE_NOTE] if ref.get("parity") is False else []),
             "licence": licence}
    manifest["variants"] = [e for e in manifest["variants"] if e["name"] != name] + [entry]
    write_manifest(root, manifest)
    load_manifest(root)   # what the harness will read: fails loudly here, not in the nightly
    return entry
