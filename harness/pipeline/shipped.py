"""What ``blendbench run`` ships by default: the deployment file of each model, exported and cached on first use.

Which variant: per model (detector, landmarks, blendshapes) the fastest TFLite variant within its bounds of the
last stored run (``reports/history.sqlite``, or ``$BLENDBENCH_HISTORY``): among that run's rows of the model on
LiteRT, 1 thread, status ``ok`` (a row that failed its bounds is ``failed``), the least ``p90_ms``; with no stored
run, or none of its rows fit, ``tflite.fp32``. The choice and why are part of the record a run prints.

Where: ``.cache/shipped/`` (``$BLENDBENCH_SHIPPED_DIR``), an artifact folder written by the harness's own export
(``quantization.export.export_all``, ``reuse=True``) with its ``manifest.json``. A cached file is used as it is when
its manifest entry's sha256 is the file's, the checkpoint it was exported from still has the sha256 the entry
records, and the entry's ``run_key`` (the source of ``quantization/`` and of the model's own package
``models/<model>/``, and the converter versions) is today's; else it is exported again (torch and the converters
are imported only then). Runtime: LiteRT (XNNPACK) when ``ai_edge_litert`` is importable, else ONNX Runtime on the
``onnx`` file of the same precision; neither is a BadInput naming both.
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from models.errors import BadInput
from quantization.manifest import sha256_file

REPO_ROOT = Path(__file__).resolve().parents[2]
MODELS = ("detector", "landmarks", "blendshapes")
DEFAULT_VARIANT = "fp32"
CONVERTERS = ("torch", "litert-torch", "ai-edge-quantizer", "onnx", "onnxruntime")


def shipped_dir() -> Path:
    return Path(os.environ.get("BLENDBENCH_SHIPPED_DIR") or REPO_ROOT / ".cache" / "shipped")


def history_db() -> Path:
    return Path(os.environ.get("BLENDBENCH_HISTORY") or REPO_ROOT / "reports" / "history.sqlite")


@dataclass(frozen=True)
class ShippedFile:
    model: str
    format: str            # tflite | onnx
    precision: str         # fp32, fp16, int8-dynamic, ...
    path: Path
    sha256: str
    runtime: str           # litert | onnxruntime
    why: str               # how the variant was chosen
    inputs: tuple = ()     # the task's input / output names, as the manifest records them
    outputs: tuple = ()

    def to_json(self) -> dict:
        return {"model": self.model, "variant": f"{self.format}.{self.precision}", "path": str(self.path),
                "sha256": self.sha256, "runtime": self.runtime, "chosen": self.why}


def runtime(backend: str | None = None) -> tuple[str, str]:
    """(runtime, file format): ``backend`` when given (its format: onnx for onnxruntime, else tflite), else the
    best runtime present, LiteRT XNNPACK first, then ONNX Runtime."""
    if backend is not None:
        return backend, "onnx" if backend == "onnxruntime" else "tflite"
    if importlib.util.find_spec("ai_edge_litert") is not None:
        return "litert", "tflite"
    if importlib.util.find_spec("onnxruntime") is not None:
        return "onnxruntime", "onnx"
    raise BadInput("no runtime for the shipped files: neither ai-edge-litert nor onnxruntime is installed "
                   "(scripts/install.sh; or run the torch models with --backend torch)")


def recommended(db: Path | None = None) -> dict[str, tuple[str, str]]:
    """{model: (precision, why)} from the last stored run (module docstring); fp32 where it says nothing."""
    db = history_db() if db is None else db
    out = {m: (DEFAULT_VARIANT, "default (no stored run)") for m in MODELS}
    if not db.is_file():
        return out
    from harness.history.store import History
    with History(db, create=False) as h:
        last = h.recent(1)
    if not last:
        return out
    run = last[0]
    for m in MODELS:
        ok = [r for r in run["rows"] if r.get("model") == m and r.get("backend") == "litert"
              and int(r.get("threads", 0)) == 1 and r.get("format") == "tflite" and r.get("status") == "ok"
              and r.get("p90_ms") is not None and not r.get("release") and r.get("precision")]
        if ok:
            best = min(ok, key=lambda r: float(r["p90_ms"]))
            out[m] = (best["precision"], f"fastest within bounds in stored run {run['run_id']} "
                                         f"(litert, 1 thread, p90 {float(best['p90_ms']):.2f} ms)")
        else:
            out[m] = (DEFAULT_VARIANT, f"default (stored run {run['run_id']} has no ok litert 1-thread tflite row)")
    return out


def run_key(model: str) -> str:
    """What a cached file's bytes depend on besides its checkpoint: the export code, the model's own code and
    the converter versions (cheap: no torch import)."""
    from models.provenance import source_sha
    versions = {}
    for dist in CONVERTERS:
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = None
    doc = {"code": source_sha("quantization", f"models/{model}"), "converters": versions}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _cached(folder: Path, name: str, key: str) -> dict | None:
    m = folder / "manifest.json"
    if not m.is_file():
        return None
    try:
        entries = {e["name"]: e for e in json.loads(m.read_text())["variants"]}
    except (ValueError, KeyError, TypeError):
        return None
    e = entries.get(name)
    if not e or e.get("run_key") != key:
        return None
    path, ckpt = folder / e["path"], e.get("source_checkpoint")
    if not path.is_file() or sha256_file(path) != e.get("sha256"):
        return None
    if not ckpt or not Path(ckpt).is_file() or sha256_file(Path(ckpt)) != e.get("source_checkpoint_sha256"):
        return None
    return e


def _export(folder: Path, model: str, fmt: str, precision: str, key: str, log) -> dict:
    from quantization.export import export_all
    from quantization.manifest import load_manifest, write_manifest
    log(f"exporting {model} {fmt}.{precision} into {folder} (first use; cached for the next runs)")
    with contextlib.redirect_stdout(sys.stderr):     # the converters' progress lines: stdout is run's JSON
        manifest = export_all(folder, [model], variants=f"{fmt}.{precision}", progress=False, reuse=True)
    name = f"{model}.{fmt}.{precision}"
    entry = next((e for e in manifest["variants"] if e["name"] == name), None)
    if entry is None:
        raise BadInput(f"{name}: the export wrote no such variant")
    stored = load_manifest(folder)
    for e in stored["variants"]:
        if e["name"] == name:
            e["run_key"] = key
    write_manifest(folder, stored)
    return {**entry, "run_key": key}


def shipped_files(models=MODELS, backend: str | None = None, log=None, db: Path | None = None
                  ) -> dict[str, ShippedFile]:
    """{model: ShippedFile} of the deployment files, exported into :func:`shipped_dir` when not cached."""
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    rt, fmt = runtime(backend)
    choice = recommended(db)
    folder = shipped_dir()
    out = {}
    for model in models:
        precision, why = choice.get(model, (DEFAULT_VARIANT, "default"))
        key = run_key(model)
        e = _cached(folder, f"{model}.{fmt}.{precision}", key) or _export(folder, model, fmt, precision, key, log)
        names = lambda key: tuple(t["name"] for t in e.get(key, []))  # noqa: E731
        out[model] = ShippedFile(model, fmt, precision, folder / e["path"], e["sha256"], rt, why,
                                 names("inputs"), names("outputs"))
    return out
