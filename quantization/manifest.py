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
import os
import re
import tempfile
from pathlib import Path, PurePosixPath

from models.errors import BadInput

SCHEMA = 1
MANIFEST = "manifest.json"
_HEX64 = re.compile(r"^[0-9a-f]{64}$")

_ENTRY_FIELDS = {
    "name": str, "model": str, "format": str, "precision": str, "path": str, "sha256": str,
    "bytes": int, "op_counts": dict, "converter": dict, "source_checkpoint_sha256": (str, type(None)),
    "calibration": (dict, type(None)), "inputs": list, "outputs": list,
}


def atomic_write(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
    return m


def _check_artifact(root: Path, e: dict, where: str) -> None:
    rel = PurePosixPath(e["path"])
    if rel.is_absolute() or e["path"].startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", e["path"]):
        raise BadInput(f"{where}: path {e['path']!r} is absolute; it must be relative to {root}")
    if ".." in rel.parts or "\\" in e["path"]:
        raise BadInput(f"{where}: path {e['path']!r} leaves {root}")
    path = root / rel
    if not path.resolve().is_relative_to(root.resolve()):
        raise BadInput(f"{where}: path {e['path']!r} leaves {root} (symlink)")
    if not path.is_file():
        raise BadInput(f"{path}: artifact missing (listed in {root / MANIFEST})")
    size = path.stat().st_size
    if size != e["bytes"]:
        raise BadInput(f"{path}: {size} bytes, manifest says {e['bytes']} (truncated or replaced)")
    digest = sha256_file(path)
    if digest != e["sha256"]:
        raise BadInput(f"{path}: sha256 {digest[:12]}… does not match the manifest's {e['sha256'][:12]}…")
    check_artifact_bytes(path, e["format"], path.read_bytes())


def check_artifact_bytes(path: Path, fmt: str, data: bytes) -> None:
    """The file parses as its format (catches a corrupt file whose manifest was regenerated)."""
    if fmt == "tflite":
        if len(data) < 8 or data[4:8] != b"TFL3":
            raise BadInput(f"{path}: not a TFLite flatbuffer (no TFL3 identifier)")
        from ai_edge_litert import schema_py_generated as s
        try:
            m = s.Model.GetRootAs(data, 0)
            ok = m.SubgraphsLength() > 0 and m.Subgraphs(0).OperatorsLength() > 0
        except Exception as err:  # flatbuffers raises struct/index errors on garbage offsets
            raise BadInput(f"{path}: corrupt TFLite flatbuffer ({type(err).__name__})") from None
        if not ok:
            raise BadInput(f"{path}: TFLite model has no operators")
    else:
        import onnx
        from google.protobuf.message import DecodeError
        try:
            model = onnx.load_from_string(data)
        except (DecodeError, ValueError, RuntimeError) as err:
            raise BadInput(f"{path}: not a readable ONNX model ({type(err).__name__})") from None
        if not model.graph.node:
            raise BadInput(f"{path}: ONNX model has an empty graph")
