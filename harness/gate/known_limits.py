"""Known engine limits: a row an engine cannot run is excused only by a limit as specific as its failure.

A ``[[limit]]`` of ``known_limits.toml`` names

* ``backend`` and ``version`` (a glob of the engine's version),
* ``variants`` (globs of variant names) and ``feature``: what in the file the engine cannot take, checked on the
  file itself (:func:`file_features`): ``op:ConvInteger`` (an op type; TFLite ops by their builtin name, e.g.
  ``op:DEQUANTIZE``, or with the types of their non-fp32 inputs, ``op:CONV_2D[float32,int8]``), ``domain:ai.onnx.preview`` (an ONNX opset domain), or ``sha256:<hex>`` (this very file,
  where no such feature is known); a list means every one must hold,
* ``error``: the exact signature of the engine's failure (``harness.workers.worker.engine_error``): the
  exception's type and source location, ``cv2.error at convolution_layer.cpp in getMemoryShapes``, or
  ``signal SIGSEGV``, ``timeout``; never a prefix, never an accuracy or numeric reason (the loader refuses one:
  a number that is off is a failed row, whatever the engine),
* ``why``: what a reader is told.

Every limit is consulted (:func:`apply_known_limits`). A failed row that a limit names and whose signature it
matches is ``unsupported (known: <why>)``; a row a limit names that fails with another signature is failed
("the engine's error changed"); a row a limit names that runs ok is flagged ``known_limit_fixed`` (the limit
no longer reproduces); an engine that cannot run a file no limit names is a failed row.
"""
from __future__ import annotations

import fnmatch
import re
from pathlib import Path
from typing import Callable, Mapping

from models.errors import BadInput

KNOWN_LIMITS = Path(__file__).with_name("known_limits.toml")
FIELDS = ("backend", "version", "variants", "feature", "error", "why")
# the forms an engine failure's signature takes; anything else (a metric, a number, a message prefix) is refused
SIGNATURE = re.compile(r"^(signal SIG[A-Z0-9]+|timeout|[A-Za-z_][\w.]* at [\w.+-]+ in [\w.<>~:-]+)$")
FEATURE = re.compile(r"^(op|domain):[\w.\[\],-]+$|^sha256:[0-9a-f]{64}$")
ACCURACY_WORDS = ("accuracy", "coef_", "rot_", "point_", "value_", "dmne", "mne", "max_abs", "mean_abs", "cosine")


def signature(error: Mapping | None) -> str | None:
    """``cv2.error at convolution_layer.cpp in getMemoryShapes`` / ``signal SIGSEGV`` / ``timeout`` from a
    worker's ``error`` {"type", "where"} (None: the row failed without an engine error, e.g. on accuracy)."""
    if not error:
        return None
    kind, where = error.get("type") or "?", error.get("where") or ""
    if kind == "signal":
        return f"signal {where}"
    if kind == "timeout":
        return "timeout"
    return f"{kind} at {where}"


def load_known_limits(path: str | Path | None = None) -> list[dict]:
    """The limits of ``path`` (default: the shipped file), each checked; BadInput names the entry and the fault."""
    from harness.toml_files import read_toml
    path = Path(path or KNOWN_LIMITS)
    data = read_toml(path, "known-limits file")
    out = []
    for i, lim in enumerate(data.get("limit", [])):
        where = f"{path}: [[limit]] #{i + 1}"
        if "reason" in lim:
            raise BadInput(f"{where}: 'reason' (a message pattern) is not accepted: give 'feature' (what in the "
                           f"file the engine cannot take) and 'error' (the exact signature of its failure)")
        missing = set(FIELDS) - set(lim)
        if missing:
            raise BadInput(f"{where} misses {', '.join(sorted(missing))}")
        err = str(lim["error"])
        if any(w in err.lower() for w in ACCURACY_WORDS) or not SIGNATURE.match(err):
            raise BadInput(f"{where}: error {err!r} is no engine failure signature ('<exception type> at <file> in "
                           f"<function>', 'signal SIGSEGV' or 'timeout'); numbers that are off are never excused")
        feats = [lim["feature"]] if isinstance(lim["feature"], str) else list(lim["feature"])
        bad = [f for f in feats if not FEATURE.match(str(f))]
        if not feats or bad:
            raise BadInput(f"{where}: feature {bad or feats!r} must be op:<type>, domain:<name> or sha256:<hex>")
        out.append({**lim, "feature": feats})
    return out


def file_features(path: str | Path, fmt: str) -> set[str]:
    """What a file contains that a limit can name: ``op:<type>`` per op type, ``domain:<d>`` per ONNX opset
    domain, and ``sha256:<hex>``. An unreadable file has only what could be read."""
    from quantization.manifest import sha256_file
    path = Path(path)
    out: set[str] = set()
    try:
        out.add(f"sha256:{sha256_file(path)}")
        if fmt == "onnx":
            import onnx
            model = onnx.load(str(path), load_external_data=False)
            out |= {f"domain:{o.domain or 'ai.onnx'}" for o in model.opset_import}
            out |= {f"op:{n.op_type}" for g in [model.graph] for n in g.node}
        elif fmt == "tflite":
            from quantization.export_tflite import op_counts
            names = op_counts(path.read_bytes())         # CONV_2D, CONV_2D[float32,int8] (inputs not fp32)
            out |= {f"op:{name.split('[')[0]}" for name in names} | {f"op:{name}" for name in names}
    except Exception:       # noqa: BLE001 (a file the engine could not read may not parse here either)
        pass
    return out


def _names(lim: dict, row: dict, version: str | None, features: Callable[[dict], set[str]]) -> bool:
    return (row.get("backend") == lim["backend"] and fnmatch.fnmatch(version or "", lim["version"])
            and any(fnmatch.fnmatch(row.get("variant") or "", v) for v in lim["variants"])
            and set(lim["feature"]) <= features(row))


def apply_known_limits(rows: list[dict], limits: list[dict], versions: Mapping,
                       features: Callable[[dict], set[str]]) -> None:
    """Every row against every limit (module docstring); ``versions`` {backend: engine version},
    ``features(row)`` the features of the row's file (:func:`file_features`)."""
    for row in rows:
        if row["status"] not in ("failed", "ok") or row.get("failures"):
            continue        # skipped (engine missing), or failed on its numbers: never excused
        version = row.get("backend_version") or versions.get(row.get("backend"))
        named = [lim for lim in limits if _names(lim, row, version, features)]
        if not named:
            continue
        if row["status"] == "ok":
            row["known_limit_fixed"] = named[0]["why"]
            continue
        sig = row.get("engine_error")
        hit = next((lim for lim in named if lim["error"] == sig), None)
        if hit is not None:
            row.update(status="unsupported", reason=f"unsupported (known: {hit['why']})",
                       engine_reason=row.get("reason"),
                       known_limit={"error": hit["error"], "feature": hit["feature"], "why": hit["why"]})
        else:
            row.update(reason=f"the engine's error changed on a known-limited row: the limit expects "
                              f"{named[0]['error']!r}, the engine gave {sig or 'no engine error'!r}: "
                              f"{row.get('reason') or ''}"[:600], known_limit_changed=named[0]["error"])
