"""The one accuracy check: a variant's metrics against the bounds of ``thresholds.toml`` -> a verdict.

:func:`judge` serves validate (``harness.gate.validate``), the bench rows (``harness.gate.row_checks``),
``blendbench compare`` and the regression check: each reads the same structured result, ``{"checks",
"limiting", "failures", "passed"}``, where a failure is data (metric, value, bound, op, output, worst
coefficient or point). Text is made only at the edges: :func:`failure_text` for one failure and
:func:`reason_text` for a row's reason (``accuracy (<metric> <value> > <bound> (<output>); ...)``); nothing
parses it back.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

from models.errors import BadInput

from harness.gate.output_metrics import METRICS, metrics_for

DEFAULT_THRESHOLDS = Path(__file__).with_name("thresholds.toml")
GENERIC = ("max_abs", "mean_abs", "dmne_clean", "dmne_noisy")  # any model
UPPER = GENERIC + tuple(METRICS)                               # value <= bound
LOWER = ("cosine_min",)                                        # value >= bound
_KEYS = set(UPPER) | set(LOWER) | {"dmne"}


def _read_toml(path: Path) -> dict:
    """{precision: bounds} and {"<model>.<precision>": bounds} (a ``[<model>.<precision>]`` table
    overrides the precision's bounds for that model only: the landmark model's outputs are pixels)."""
    from models.registry import list_models
    from quantization.variants import PRECISIONS
    from harness.toml_files import read_toml
    data = read_toml(path, "thresholds file")
    tables = []
    for key, table in data.items():
        if key in PRECISIONS:
            tables.append((key, key, table))
        elif key in list_models() and isinstance(table, dict):
            for prec, sub in table.items():
                if prec not in PRECISIONS:
                    raise BadInput(f"{path}: unknown precision table [{key}.{prec}] (known: {', '.join(PRECISIONS)})")
                tables.append((f"{key}.{prec}", f"{key}.{prec}", sub))
        else:
            raise BadInput(f"{path}: unknown table [{key!r}] (known: {', '.join(PRECISIONS)}, "
                           f"or <model>.<precision> for a model of the registry)")
    out = {}
    for name, label, table in tables:
        if not isinstance(table, dict):
            raise BadInput(f"{path}: [{label}] must be a table of metric = bound")
        for k, v in table.items():
            if k not in _KEYS:
                raise BadInput(f"{path}: [{label}] unknown metric {k!r} (known: {', '.join(sorted(_KEYS))})")
            if not _finite_number(v):
                raise BadInput(f"{path}: [{label}] {k} must be a finite number, got {str(v)[:40]!r}")
        out[name] = {m: float(b) for k, b in table.items()
                     for m in (("dmne_clean", "dmne_noisy") if k == "dmne" else (k,))}
    return out


def _finite_number(v) -> bool:
    """A TOML int or float that is a finite double (bools and huge ints are not)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def load_thresholds(path: str | Path | None = None) -> dict[str, dict[str, float]]:
    """{precision: {metric: bound}}: the shipped defaults, overridden key by key by ``path``."""
    th = _read_toml(DEFAULT_THRESHOLDS)
    if path is not None:
        for prec, table in _read_toml(Path(path)).items():
            th.setdefault(prec, {}).update(table)
    return th


def check_bounds(metrics: Mapping[str, float], bounds: Mapping[str, float]) -> list[dict]:
    """[{metric, value, threshold, op, passed, ratio}] for every bound. NaN fails. ``ratio`` is how
    close the value is to its bound (1 = on it; for a lower bound, of 1 - value to 1 - bound). Pure."""
    out = []
    for metric, bound in bounds.items():
        value = metrics.get(metric)
        lower = metric in LOWER
        ok = value is not None and math.isfinite(value) and (value >= bound if lower else value <= bound)
        if value is None or not math.isfinite(value):
            ratio = math.inf
        elif lower:
            ratio = (1.0 - value) / max(1.0 - bound, 1e-12)
        else:
            ratio = value / bound if bound > 0 else (0.0 if value <= 0 else math.inf)
        out.append({"metric": metric, "value": value, "threshold": bound, "op": ">=" if lower else "<=",
                    "passed": bool(ok), "ratio": ratio})
    return out


def compared(outputs_spec, names) -> tuple:
    """The outputs a row is compared on (an imported file may lack some: bounds on those do not apply)."""
    return tuple(t for t in outputs_spec if not names or t.name in names)


def applicable(bounds: Mapping[str, float], outputs_spec) -> dict[str, float]:
    """The bounds whose metric this model produces (a coefficient bound means nothing to a landmark model)."""
    own = metrics_for(outputs_spec) | set(GENERIC) | set(LOWER)
    return {k: v for k, v in bounds.items() if k in own}


def limiting(checks: list[dict], task: dict | None) -> dict | None:
    """The check closest to (or furthest past) its bound, with the output (and coefficient) behind it."""
    if not checks:
        return None
    c = max(checks, key=lambda c: c["ratio"])
    w = (task or {}).get(c["metric"]) or {}
    return {"metric": c["metric"], "value": c["value"], "threshold": c["threshold"], "op": c["op"],
            "ratio": c["ratio"], "passed": c["passed"], "output": w.get("output"), "worst": w.get("worst")}


def failure_text(f: dict) -> str:
    """``coef_p99 0.082 > 0.05 (eyeBlinkLeft)`` / ``rot_p99_deg 3.1° > 2°`` for one failure (:func:`failure`)."""
    unit = METRICS.get(f["metric"], ("", ""))[1]
    value = f["value"]
    v = "nan" if value is None or value != value else f"{value:.4g}"
    who = f.get("worst") or f.get("output")
    named = who and f["metric"].startswith(("coef", "point", "value"))
    op = "<" if f["op"] == ">=" else ">"
    return f"{f['metric']} {v}{unit} {op} {f['bound']:g}{unit}" + (f" ({who})" if named else "")


def bounds_for(thresholds: dict, model: str, precision: str) -> dict | None:
    """The precision's bounds with the model's own overrides applied (None: no bounds at all)."""
    base, own = thresholds.get(precision), thresholds.get(f"{model}.{precision}")
    if base is None and own is None:
        return None
    return {**(base or {}), **(own or {})}


def failure(check: dict, task: dict | None = None) -> dict:
    """One failed check as data: metric, value, bound, op, and the output (and coefficient) behind it."""
    w = (task or {}).get(check["metric"]) or {}
    return {"metric": check["metric"], "value": check["value"], "bound": check["threshold"], "op": check["op"],
            "output": w.get("output"), "worst": w.get("worst")}


def judge(metrics: Mapping, thresholds: Mapping, model: str, precision: str, outputs_spec) -> dict | None:
    """``metrics`` (``harness.gate.accuracy.output_metrics``) against the model's bounds at ``precision``:
    ``{"checks": [...], "limiting": {...}, "failures": [failure, ...], "passed": bool}``; None when the
    thresholds have no bounds for that precision."""
    bounds = bounds_for(thresholds, model, precision)
    if bounds is None:
        return None
    task = metrics.get("task")
    checks = check_bounds({**metrics, "dmne_clean": metrics.get("dmne")}, applicable(bounds, outputs_spec))
    failures = [failure(c, task) for c in checks if not c["passed"]]
    return {"checks": checks, "limiting": limiting(checks, task), "failures": failures, "passed": not failures}


def reason_text(failures: list[dict]) -> str:
    """A row's reason for its failed bounds: ``accuracy (coef_p99 0.12 > 0.05 (jawOpen); ...)``."""
    return "accuracy (" + "; ".join(failure_text(f) for f in failures) + ")"
