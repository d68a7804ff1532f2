"""``blendbench validate``: every exported variant on its validation runtimes, vs torch fp32.

Runtimes (``harness.backends.VALIDATION_RUNTIMES``): ONNX on onnxruntime;
TFLite on litert (ai-edge-litert) and tflite-runtime. The OpenCL engines are
bench-only.

Pass / fail rule (one verdict per variant × runtime, the run's exit code from them):

* the numbers are off (any threshold of ``thresholds.toml`` missed, NaN) on a
  runtime that loaded and ran the file → FAIL, and the run fails, whichever
  runtime it is (tflite-runtime's silently wrong int8 included);
* the primary runtime of the format (``PRIMARY``: onnxruntime, litert) cannot
  load or run the file → FAIL, and the run fails;
* a secondary runtime (tflite-runtime) cannot load or run the file (e.g. 2.14:
  "Type INT8 is unsupported by op Sqrt") → FAIL on that runtime with the
  reason, reported in the table as "FAIL (secondary: cannot run)", but the
  run does not fail for it;
* a runtime missing on this machine → skip (never fails).

:func:`validate_dir` is the library entry point (nightly builds on it);
:func:`check_bounds` applies the thresholds and :func:`format_table` renders the
result — both pure.
"""
from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import Mapping, Sequence

from models.atomic import atomic_write
from models.errors import BadInput
from models.jsonsafe import json_clean

from harness.gate.accuracy import Models, bounds_for, evaluate_variants, manifest_variants, reference_key
from harness.backends import validation_runtimes
from harness.cells import cell_spec
from harness.gate.output_metrics import METRICS, metrics_for
from harness.progress import Steps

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


def failure_text(c: dict, task: dict | None = None) -> str:
    """``coef_p99 0.082 > 0.05 (eyeBlinkLeft)`` / ``rot_p99_deg 3.1° > 2°`` for one failed check."""
    from harness.gate.output_metrics import describe
    unit = METRICS.get(c["metric"], ("", ""))[1]
    text = describe(c["metric"], c["value"], task)
    head, _, who = text.partition(" (")
    op = "<" if c["op"] == ">=" else ">"
    return f"{head} {op} {c['threshold']:g}{unit}" + (f" ({who}" if who else "")


def _check_entry(row: dict, thresholds: dict, outputs_spec=()) -> dict:
    m = row.get("metrics") or {}
    e = {"name": row["name"], "model": row["model"], "format": row["format"], "precision": row["precision"],
         "runtime": row["backend"], "runtime_version": row.get("backend_version"), "bytes": row.get("bytes"),
         "status": row["status"], "reason": row["reason"],
         "max_abs": m.get("max_abs"), "mean_abs": m.get("mean_abs"), "cosine": m.get("cosine"),
         "cosine_min": m.get("cosine_min"),
         "mne_clean": m.get("mne_avg"), "mne_noisy": m.get("mne_avg_noisy"),
         "mne_lips": m.get("mne_lips"), "mne_eyes": m.get("mne_eyes"),
         "ref_mne_clean": m.get("ref_mne_avg"), "ref_mne_noisy": m.get("ref_mne_avg_noisy"),
         "dmne_clean": m.get("dmne"), "dmne_noisy": m.get("dmne_noisy"),
         "per_output": m.get("per_output"), "task": m.get("task"), "checks": [], "limiting": None,
         **{k: m.get(k) for k in METRICS if k in m},
         "release": row.get("release", "ours"), "reference": row.get("reference"),
         "compared_outputs": row.get("compared_outputs"), "adapter": row.get("adapter"),
         "n": row.get("n")}     # a slow engine's fewer held-out samples per set (its eval_n); None: validate's n
    if row["status"] == "ok":
        bounds = bounds_for(thresholds, row["model"], row["precision"])
        if bounds is None:
            e["status"], e["reason"] = "failed", f"no thresholds for precision {row['precision']!r}"
            e["passed"] = False
        else:
            e["checks"] = check_bounds({**m, "dmne_clean": m.get("dmne")}, applicable(bounds, outputs_spec))
            e["limiting"] = limiting(e["checks"], m.get("task"))
            e["passed"] = all(c["passed"] for c in e["checks"])
            if not e["passed"]:
                e["reason"] = "accuracy: " + "; ".join(failure_text(c, m.get("task"))
                                                       for c in e["checks"] if not c["passed"])
    else:
        e["passed"] = None if row["status"] == "skipped" else False
    # wrong numbers fail the run on any runtime; "cannot run" only on the primary one
    e["primary"] = _is_primary(row["format"], row["backend"])
    e["gating"] = e["passed"] is False and (e["primary"] or row["status"] == "ok")
    return e


def _is_primary(fmt: str, runtime: str) -> bool:
    """The format's primary runtime, or a runtime outside the registry (test-only backends)."""
    from harness.backends import BACKENDS, PRIMARY
    return runtime == PRIMARY.get(fmt) or runtime not in BACKENDS


def verdict(e: dict) -> str:
    """PASS / FAIL / "FAIL (secondary: cannot run)" / skip for one entry (pure)."""
    if e["passed"] is None:
        return "skip"
    if e["passed"]:
        return "PASS"
    return "FAIL" if e.get("gating", True) else "FAIL (secondary: cannot run)"


def validate_dir(artifact_dir: str | Path, *, n: int = 256, seed: int = 7, config: str | Path | None = None,
                 backends: Sequence | None = None, models: Mapping | None = None, timeout: float = 300.0,
                 progress: bool = False, report_dir: str | Path | None = None,
                 only_models: Sequence[str] | None = None, checkpoint: str | Path | None = None) -> dict:
    """Validate every variant of ``artifact_dir/manifest.json`` on its format's validation runtimes.

    ``n`` held-out samples per set (clean and noisy, ``spec.eval_set(n, seed, noisy)``);
    ``config`` a thresholds TOML overriding ``harness/gate/thresholds.toml``;
    ``backends`` names/classes to restrict to (default: ``VALIDATION_RUNTIMES``; registered
    runtimes outside it, the OpenCL engines, are dropped; test-only classes are kept);
    ``models`` {model name: ModelSpec} to use instead of the registry (tests);
    ``timeout`` seconds per worker; ``report_dir``: also write validation.md / .json there;
    ``only_models``: validate only the variants of these models (globs);
    ``checkpoint``: a file to look at first for the variants' source checkpoint (the reference is
    the checkpoint whose sha256 the manifest records, ``harness.gate.reference``).

    Returns ``{"passed": bool, "n": n, "seed": seed, "thresholds": {...},
    "variants": [{"name", "model", "format", "precision", "runtime", "runtime_version", "bytes",
    "status" (ok/failed/skipped), "reason", "max_abs", "mean_abs", "cosine", "cosine_min",
    "mne_clean", "mne_noisy", "ref_mne_clean", "ref_mne_noisy", "dmne_clean", "dmne_noisy",
    "passed" (bool; None when skipped), "primary" (the format's primary runtime), "gating" (this
    failure fails the run), "checks": [{metric, value, threshold, op, passed}], ...}]}``.
    ``passed`` is False if any entry is gating (see the module docstring for the rule).
    Raises BadInput for a bad manifest / thresholds file / model I/O mismatch.
    """
    from quantization.manifest import load_manifest
    artifact_dir = Path(artifact_dir)
    thresholds = load_thresholds(config)
    manifest = load_manifest(artifact_dir)
    registry = Models(models, checkpoint)
    variants = manifest_variants(manifest, artifact_dir)
    if only_models:
        from harness.gate.accuracy import select_models
        variants = select_models(variants, only_models, artifact_dir)
    for v in variants:
        _check_io(v, registry)
        reference_key(v, registry)  # an exported variant's missing or different checkpoint: bad input, before any work
    with tempfile.TemporaryDirectory(prefix="bb-validate-") as tmp:
        total = sum(1 + len(_runtimes(v, backends)) for v in variants)
        with Steps(progress, total, "validate") as step:
            rows = evaluate_variants(variants, backends, registry, n, seed, Path(tmp), timeout, on_step=step,
                            runtimes_for=validation_runtimes)
    entries = [_check_entry(r, thresholds, compared(registry.spec(r["model"]).outputs, r.get("compared_outputs")))
               for r in rows]
    result = {"passed": not any(e["gating"] for e in entries), "n": n, "seed": seed,
              "thresholds": thresholds, "variants": entries}
    if report_dir is not None:
        write_validation_report(result, report_dir)
    return result


def _runtimes(v, backends):
    return validation_runtimes(v.format, backends)


def _check_io(v, registry: Models) -> None:
    try:
        spec = registry.spec(v.model)
    except KeyError as e:
        raise BadInput(f"manifest.json: variant {v.name}: {e.args[0]}") from None
    want_in, want_out = [t.name for t in spec.inputs], [t.name for t in spec.outputs]
    if v.inputs is not None and v.inputs != want_in:
        raise BadInput(f"manifest.json: variant {v.name} has inputs {v.inputs}, model {v.model} expects {want_in}")
    # an imported file may lack outputs (its adapter lists them), never the scored one
    partial = v.adapter is not None and v.outputs and set(v.outputs) <= set(want_out) and want_out[0] in v.outputs
    if v.outputs is not None and v.outputs != want_out and not partial:
        raise BadInput(f"manifest.json: variant {v.name} has outputs {v.outputs}, "
                       f"model {v.model} expects {want_out}")


def _task_cell(e: dict, metric: str, spec: str = ".3g") -> str:
    v = e.get(metric)
    if v is None:
        return "-"
    who = ((e.get("task") or {}).get(metric) or {}).get("worst")
    return cell_spec(v, spec, none="-") + (f" ({who})" if who else "")


def limiting_text(e: dict) -> str:
    """``coef_p99 0.021 / 0.05 (blendshapes: jawOpen)``: the metric closest to its bound."""
    lim = e.get("limiting")
    if not lim:
        return "-"
    where = ": ".join(x for x in (lim.get("output"), lim.get("worst")) if x)
    return f"{lim['metric']} {cell_spec(lim['value'], '.3g', none='-')} / {lim['threshold']:g}" + (f" ({where})" if where else "")


def format_table(result: dict) -> str:
    """Markdown: one row per variant × runtime with the per-output task metrics, the metric closest to
    its bound and the reference, then every failed check (variant, runtime, metric in its units, value,
    bound). Pure."""
    def num(v, spec=".3g"):
        return cell_spec(v, spec, none="-")

    head = ("| variant | runtime | bytes | max abs | coef p99 (worst) | rot p99 (°) | point p99 (px) "
            "| ΔMNE clean (pp) | ΔMNE noisy (pp) | closest to its bound (value / bound) "
            "| reference (compared outputs) | result |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for e in result["variants"]:
        ref = e.get("reference") or f"{e['model']}.torch.fp32"
        if e.get("compared_outputs"):
            ref += f" ({', '.join(e['compared_outputs'])})"
        lines.append(f"| {e['name']} | {e['runtime']} | {num(e['bytes'], 'd')} | {num(e['max_abs'])} "
                     f"| {_task_cell(e, 'coef_p99')} | {_task_cell(e, 'rot_p99_deg')} "
                     f"| {_task_cell(e, 'point_p99_px')} | {num(e['dmne_clean'], '+.4f')} "
                     f"| {num(e['dmne_noisy'], '+.4f')} | {limiting_text(e)} | {ref} | {verdict(e)} |")
    fails = [e for e in result["variants"] if e["passed"] is False and e.get("gating", True)]
    secondary = [e for e in result["variants"] if e["passed"] is False and not e.get("gating", True)]
    skips = [e for e in result["variants"] if e["passed"] is None]
    if fails:
        lines += ["", "Failures (these fail the run: wrong numbers, or the primary runtime cannot run it):"]
        lines += _failure_lines(fails)
    if secondary:
        lines += ["", "Fails on a secondary runtime that cannot run the file (reported; does not fail the run):"]
        lines += _failure_lines(secondary)
    if skips:
        lines += ["", "Skipped:"] + [f"- {e['name']} on {e['runtime']}: {e['reason']}" for e in skips]
    lines += ["", f"{'PASSED' if result['passed'] else 'FAILED'}: "
                  f"{sum(e['passed'] is True for e in result['variants'])} passed, {len(fails)} failed, "
                  f"{len(secondary)} failed on a secondary runtime (not gating), "
                  f"{len(skips)} skipped (n = {result['n']} per set, seed {result['seed']})"]
    return "\n".join(lines)


def _failure_lines(entries: list[dict]) -> list[str]:
    lines = []
    for e in entries:
        bad = [c for c in e["checks"] if not c["passed"]]
        if bad:
            for c in bad:
                lines.append(f"- {e['name']} on {e['runtime']}: {failure_text(c, e.get('task'))}")
        else:
            reason = e["reason"] if len(e["reason"]) <= 240 else e["reason"][:237] + "..."
            lines.append(f"- {e['name']} on {e['runtime']}: {e['status']}: {reason}")
    return lines


def json_summary(result: dict) -> dict:
    """The ``--json`` document: {"passed", "variants": [...]} without per-output detail."""
    keep = ("name", "model", "format", "precision", "runtime", "runtime_version", "bytes", "status", "reason",
            "max_abs", "mean_abs", "cosine", "cosine_min", "mne_clean", "mne_noisy", "dmne_clean", "dmne_noisy",
            *METRICS, "task", "limiting", "passed", "primary", "gating", "checks", "release", "reference",
            "compared_outputs", "adapter")
    return {"passed": result["passed"], "n": result["n"], "seed": result["seed"],
            "variants": [{k: e.get(k) for k in keep} for e in result["variants"]]}


def write_validation_report(result: dict, report_dir: str | Path) -> tuple[Path, Path]:
    """reports/validation.md and validation.json (each written to a temp file, then renamed)."""
    d = Path(report_dir)
    d.mkdir(parents=True, exist_ok=True)
    md, js = d / "validation.md", d / "validation.json"
    atomic_write(md, "# Validation vs torch fp32\n\n" + format_table(result) + "\n")
    atomic_write(js, json.dumps(json_clean(json_summary(result)), indent=2) + "\n")
    return md, js
