"""``DIR/manifest.json``: what ``blendbench export`` wrote (schema in docs/CONTRACTS.md).

Every file is written to a temp file in the same directory and renamed, so a
crash leaves the old file or the new one, never half of one.
``load_manifest`` trusts nothing: fields and types, paths inside DIR, size,
sha256 and the artifact's own header; any problem is one ``BadInput`` line
naming the file.
"""
from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path, PurePosixPath

from models.atomic import atomic_write
from models.errors import BadInput

SCHEMA = 1
MANIFEST = "manifest.json"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")

_ENTRY_FIELDS = {
    "name": str, "model": str, "format": str, "precision": str, "path": str, "sha256": str,
    "bytes": int, "op_counts": dict, "converter": dict, "source_checkpoint_sha256": (str, type(None)),
    "calibration": (dict, type(None)), "inputs": list, "outputs": list,
}


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_manifest(out_dir: Path, manifest: dict) -> Path:
    path = Path(out_dir) / MANIFEST
    atomic_write(path, (json.dumps(manifest, indent=2, sort_keys=False) + "\n").encode())
    return path


def load_manifest(out_dir: str | Path) -> dict:
    """The checked manifest of ``out_dir``; raises BadInput naming the file and the problem."""
    from .variants import FORMATS, PRECISIONS

    root = Path(out_dir)
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise BadInput(f"{mpath}: manifest not found (run `blendbench export --out {root}`)")
    try:
        m = json.loads(mpath.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadInput(f"{mpath}: not valid JSON ({e})") from None
    except RecursionError:
        raise BadInput(f"{mpath}: not valid JSON (nested too deeply)") from None
    except OSError as e:
        raise BadInput(f"{mpath}: cannot read ({e.strerror or type(e).__name__})") from None
    if not isinstance(m, dict):
        raise BadInput(f"{mpath}: top level must be an object")
    if m.get("schema") != SCHEMA:
        raise BadInput(f"{mpath}: schema {m.get('schema')!r}, expected {SCHEMA}")
    variants = m.get("variants")
    if not isinstance(variants, list):
        raise BadInput(f"{mpath}: 'variants' must be a list")
    seen = set()
    for i, e in enumerate(variants):
        where = f"{mpath}: variants[{i}]"
        if not isinstance(e, dict):
            raise BadInput(f"{where}: must be an object")
        where = f"{mpath}: variant {e.get('name', i)!r}"
        for key, typ in _ENTRY_FIELDS.items():
            if key not in e:
                raise BadInput(f"{where}: missing field {key!r}")
            if not isinstance(e[key], typ) or (typ is int and isinstance(e[key], bool)):
                raise BadInput(f"{where}: field {key!r} has type {type(e[key]).__name__}")
        if not isinstance(e.get("source_checkpoint"), (str, type(None))):
            raise BadInput(f"{where}: field 'source_checkpoint' has type {type(e['source_checkpoint']).__name__}")
        if e["name"] in seen:
            raise BadInput(f"{where}: duplicate name")
        seen.add(e["name"])
        if e["format"] not in FORMATS:
            raise BadInput(f"{where}: format {e['format']!r} not one of {FORMATS}")
        if e["precision"] not in PRECISIONS:
            raise BadInput(f"{where}: precision {e['precision']!r} not one of {PRECISIONS}")
        if not _HEX64.match(e["sha256"]):
            raise BadInput(f"{where}: sha256 is not 64 lowercase hex digits")
        for io in ("inputs", "outputs"):
            for t in e[io]:
                if not (isinstance(t, dict) and isinstance(t.get("name"), str) and isinstance(t.get("shape"), list)
                        and all(isinstance(d, int) for d in t["shape"]) and isinstance(t.get("dtype"), str)):
                    raise BadInput(f"{where}: {io} entries need name (str), shape (list of int), dtype (str)")
        _check_artifact(root, e, where)
        if "adapter" in e or "reference" in e:
            _check_imported(root, e, where)
    return m


REFERENCE_KINDS = ("task", "self", "checkpoint", "file")


def _check_imported(root: Path, e: dict, where: str) -> None:
    """The extra fields of an entry ``blendbench import`` wrote: adapter, reference, compare_outputs."""
    a = e.get("adapter")
    if a is not None and not (isinstance(a, dict) and all(isinstance(a.get(k), list) for k in
                                                           ("inputs", "outputs", "file_inputs", "file_outputs"))):
        raise BadInput(f"{where}: adapter needs inputs, outputs, file_inputs, file_outputs (lists)")
    outs = {t["name"] for t in e["outputs"]}
    co = e.get("compare_outputs")
    if co is not None and not (isinstance(co, list) and set(co) <= outs and co):
        raise BadInput(f"{where}: compare_outputs must be a non-empty list of the entry's outputs {sorted(outs)}")
    ref = e.get("reference")
    if ref is None:
        return
    if not isinstance(ref, dict) or ref.get("kind") not in REFERENCE_KINDS:
        raise BadInput(f"{where}: reference.kind must be one of {', '.join(REFERENCE_KINDS)}")
    if ref["kind"] in ("checkpoint", "file"):
        if ref["kind"] == "file" and ref.get("format") not in ("onnx", "tflite"):
            raise BadInput(f"{where}: a file reference needs format onnx or tflite")
        if not (isinstance(ref.get("path"), str) and isinstance(ref.get("bytes"), int)
                and isinstance(ref.get("sha256"), str) and _HEX64.match(ref["sha256"])):
            raise BadInput(f"{where}: a {ref['kind']} reference needs path (str), bytes (int) and sha256 (hex)")
        _check_artifact(root, ref, f"{where}: reference", parse=ref["kind"] == "file")


def _check_artifact(root: Path, e: dict, where: str, parse: bool = True) -> None:
    rel = PurePosixPath(e["path"])
    if rel.is_absolute() or e["path"].startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", e["path"]):
        raise BadInput(f"{where}: path {e['path']!r} is absolute; it must be relative to {root}")
    if ".." in rel.parts or "\\" in e["path"]:
        raise BadInput(f"{where}: path {e['path']!r} leaves {root}")
    if any(not c.isprintable() for c in e["path"]):
        raise BadInput(f"{where}: path {e['path']!r} has control characters")
    path = root / rel
    try:
        if not path.resolve().is_relative_to(root.resolve()):
            raise BadInput(f"{where}: path {e['path']!r} leaves {root} (symlink)")
        if not path.is_file():
            raise BadInput(f"{path}: artifact missing (listed in {root / MANIFEST})")
        size = path.stat().st_size
        if size != e["bytes"]:
            raise BadInput(f"{path}: {size} bytes, manifest says {e['bytes']} (truncated or replaced)")
        digest = sha256_file(path)
        data = path.read_bytes()
    except OSError as err:
        raise BadInput(f"{where}: path {e['path']!r}: cannot read ({err.strerror or type(err).__name__})") from None
    if digest != e["sha256"]:
        raise BadInput(f"{path}: sha256 {digest[:12]}… does not match the manifest's {e['sha256'][:12]}…")
    if parse:
        check_artifact_bytes(path, e["format"], data, e)


def check_artifact_bytes(path: Path, fmt: str, data: bytes, entry: dict | None = None) -> None:
    """The file parses as its format and every part of it lies inside the file (catches a
    corrupt or truncated file whose manifest was regenerated); with the manifest ``entry``,
    its input/output counts (and ONNX names) must match the entry's."""
    want_io = None
    adapter = entry.get("adapter") if entry is not None else None
    if isinstance(adapter, dict):   # an imported file keeps its own I/O; the adapter lists it
        fi, fo = adapter.get("file_inputs"), adapter.get("file_outputs")
        if isinstance(fi, list) and isinstance(fo, list):
            want_io = (fi, fo)
    elif entry is not None and isinstance(entry.get("inputs"), list) and isinstance(entry.get("outputs"), list):
        want_io = ([t.get("name") for t in entry["inputs"] if isinstance(t, dict)],
                   [t.get("name") for t in entry["outputs"] if isinstance(t, dict)])
    if fmt == "tflite":
        got_io = _check_tflite(path, data)
        if want_io is not None and tuple(map(len, got_io)) != tuple(map(len, want_io)):
            raise BadInput(f"{path}: TFLite model has {len(got_io[0])} inputs / {len(got_io[1])} outputs, "
                           f"the manifest lists {len(want_io[0])} / {len(want_io[1])}")
    else:
        import onnx
        from google.protobuf.message import DecodeError
        try:
            model = onnx.load_from_string(data)
        except (DecodeError, ValueError, RuntimeError) as err:
            raise BadInput(f"{path}: not a readable ONNX model ({type(err).__name__})") from None
        if not model.graph.node:
            raise BadInput(f"{path}: ONNX model has an empty graph")
        try:
            onnx.checker.check_model(model)
        except (onnx.checker.ValidationError, ValueError, RuntimeError) as err:
            first = " ".join(str(err).split())[:200]
            raise BadInput(f"{path}: ONNX model fails onnx.checker ({first})") from None
        inits = {i.name for i in model.graph.initializer}
        got_io = ([i.name for i in model.graph.input if i.name not in inits], [o.name for o in model.graph.output])
        if want_io is not None and got_io != want_io:
            raise BadInput(f"{path}: ONNX model has inputs {got_io[0]} / outputs {got_io[1]}, "
                           f"the manifest lists {want_io[0]} / {want_io[1]}")


def _check_tflite(path: Path, data: bytes) -> tuple[list[int], list[int]]:
    """Walk the flatbuffer (subgraphs, tensors, operators, buffers); ([inputs], [outputs]) of subgraph 0."""
    if len(data) < 8 or data[4:8] != b"TFL3":
        raise BadInput(f"{path}: not a TFLite flatbuffer (no TFL3 identifier)")
    from ai_edge_litert import schema_py_generated as s
    n = len(data)
    try:
        m = s.Model.GetRootAs(data, 0)
        if m.SubgraphsLength() == 0 or m.Subgraphs(0).OperatorsLength() == 0:
            raise BadInput(f"{path}: TFLite model has no operators")
        for i in range(m.SubgraphsLength()):
            g = m.Subgraphs(i)
            for j in range(g.TensorsLength()):
                t = g.Tensors(j)
                if not 0 <= t.Buffer() < max(1, m.BuffersLength()):
                    raise BadInput(f"{path}: tensor {j} points at buffer {t.Buffer()} of {m.BuffersLength()}")
            for j in range(g.OperatorsLength()):
                op = g.Operators(j)
                if not 0 <= op.OpcodeIndex() < m.OperatorCodesLength():
                    raise BadInput(f"{path}: operator {j} has opcode {op.OpcodeIndex()} "
                                   f"of {m.OperatorCodesLength()}")
                for k in list(op.InputsAsNumpy() if op.InputsLength() else []) + \
                        list(op.OutputsAsNumpy() if op.OutputsLength() else []):
                    if not -1 <= int(k) < g.TensorsLength():
                        raise BadInput(f"{path}: operator {j} uses tensor {int(k)} of {g.TensorsLength()}")
        for b in range(m.BuffersLength()):
            buf = m.Buffers(b)
            if buf.DataLength():
                buf.DataAsNumpy()
            if buf.Offset() > 1 and buf.Offset() + buf.Size() > n:
                raise BadInput(f"{path}: buffer {b} ends at byte {buf.Offset() + buf.Size()} of {n} (truncated)")
        g0 = m.Subgraphs(0)
        ins = [int(x) for x in (g0.InputsAsNumpy() if g0.InputsLength() else [])]
        outs = [int(x) for x in (g0.OutputsAsNumpy() if g0.OutputsLength() else [])]
    except BadInput:
        raise
    except Exception as err:  # flatbuffers raises struct/index/value errors on garbage offsets
        raise BadInput(f"{path}: corrupt TFLite flatbuffer ({type(err).__name__})") from None
    return ins, outs
