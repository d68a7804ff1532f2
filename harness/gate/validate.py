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

:func:`validate_dir` is the library entry point (nightly builds on it); the verdict per entry is
``harness.gate.bounds.judge`` (the one accuracy check) and :func:`format_table` renders the result (pure).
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

from harness.gate.accuracy import Models, evaluate_variants, manifest_variants, reference_key
from harness.backends import validation_runtimes
from harness.backends.adapters import NO_REFERENCE
from harness.cells import cell_spec
from harness.gate.bounds import compared, failure_text, judge, load_thresholds, reason_text
from harness.gate.output_metrics import METRICS
from harness.progress import Steps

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
         "per_output": m.get("per_output"), "task": m.get("task"), "checks": [], "limiting": None, "failures": [],
         **{k: m.get(k) for k in METRICS if k in m},
         "release": row.get("release", "ours"), "reference": row.get("reference"),
         "compared_outputs": row.get("compared_outputs"), "adapter": row.get("adapter"),
         "n": row.get("n"),     # a slow engine's fewer held-out samples per set (its eval_n); None: validate's n
         "accuracy_note": row.get("accuracy_note")}     # outputs kept from an earlier night (kept_outputs)
    if row["status"] == "ok" and row.get("reference") == NO_REFERENCE:
        _no_reference(e)
    elif row["status"] == "ok":
        verdict = judge(m, thresholds, row["model"], row["precision"], outputs_spec)
        if verdict is None:
            e["status"], e["reason"] = "failed", f"no thresholds for precision {row['precision']!r}"
            e["passed"] = False
        else:
            e.update(checks=verdict["checks"], limiting=verdict["limiting"], failures=verdict["failures"],
                     passed=verdict["passed"])
            if not e["passed"]:
                e["reason"] = reason_text(verdict["failures"])
    else:
        e["passed"] = None if row["status"] == "skipped" else False
    # wrong numbers fail the run on any runtime; "cannot run" only on the primary one
    e["primary"] = _is_primary(row["format"], row["backend"])
    e["gating"] = e["passed"] is False and (e["primary"] or row["status"] == "ok")
    return e


def _no_reference(e: dict) -> None:
    """An import without a reference: its task metrics (``spec.score``'s MNE) stand alone, no parity bound
    applies (its outputs were compared with nothing); non-finite outputs still fail."""
    e.update({k: None for k in _PARITY_FIELDS if k in e}, reference_kind="none", passed=None,
             reason="task metrics only: no reference given, no parity bounds applied")
    if not all(isinstance(e[k], float) and math.isfinite(e[k]) for k in ("mne_clean", "mne_noisy")):
        e.update(passed=False, reason=f"outputs not finite (MNE clean {e['mne_clean']}, noisy {e['mne_noisy']})")


_PARITY_FIELDS = ("max_abs", "mean_abs", "cosine", "cosine_min", "ref_mne_clean", "ref_mne_noisy", "dmne_clean",
                  "dmne_noisy", "per_output", "task", *METRICS)


def _is_primary(fmt: str, runtime: str) -> bool:
    """The format's primary runtime, or a runtime outside the registry (test-only backends)."""
    from harness.backends import BACKENDS, PRIMARY
    return runtime == PRIMARY.get(fmt) or runtime not in BACKENDS


def verdict(e: dict) -> str:
    """PASS / FAIL / "FAIL (secondary: cannot run)" / skip / "task metrics only" for one entry (pure)."""
    if e.get("reference_kind") == "none" and e["passed"] is None:
        return "task metrics only"
    if e["passed"] is None:
        return "skip"
    if e["passed"]:
        return "PASS"
    return "FAIL" if e.get("gating", True) else "FAIL (secondary: cannot run)"


def validate_dir(artifact_dir: str | Path, *, n: int = 256, seed: int = 7, config: str | Path | None = None,
                 backends: Sequence | None = None, models: Mapping | None = None, timeout: float = 300.0,
                 progress: bool = False, report_dir: str | Path | None = None,
                 only_models: Sequence[str] | None = None, checkpoint: str | Path | None = None,
                 keep: dict | None = None) -> dict:
    """Validate every variant of ``artifact_dir/manifest.json`` on its format's validation runtimes.

    ``n`` held-out samples per set (clean and noisy, ``spec.eval_set(n, seed, noisy)``);
    ``config`` a thresholds TOML overriding ``harness/gate/thresholds.toml``;
    ``backends`` names/classes to restrict to (default: ``VALIDATION_RUNTIMES``; registered
    runtimes outside it, the OpenCL engines, are dropped; test-only classes are kept);
    ``models`` {model name: ModelSpec} to use instead of the registry (tests);
    ``timeout`` seconds per worker; ``report_dir``: also write validation.md / .json there;
    ``only_models``: validate only the variants of these models (globs);
    ``checkpoint``: a file to look at first for the variants' source checkpoint (the reference is
    the checkpoint whose sha256 the manifest records, ``harness.gate.reference``);
    ``keep`` ({"seed", "slot"}, the nightly's): outputs kept beside the manifest from earlier nights stand when
    a subset drawn with ``seed`` reruns bit-identical (:func:`kept_run`).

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
                            runtimes_for=validation_runtimes, run_check=_kept_checks(keep, artifact_dir))
    entries = [_check_entry(r, thresholds, compared(registry.spec(r["model"]).outputs, r.get("compared_outputs")))
               for r in rows]
    result = {"passed": not any(e["gating"] for e in entries), "n": n, "seed": seed,
              "thresholds": thresholds, "variants": entries}
    if report_dir is not None:
        write_validation_report(result, report_dir)
    return result


def _kept_checks(keep: dict | None, artifact_dir: Path):
    """``evaluate_variants``' ``run_check`` with kept outputs (:func:`kept_run`), or None without ``keep``."""
    if keep is None:
        return None
    import threading
    keep, lock = {**keep, "dir": artifact_dir}, threading.Lock()

    def run_check(row, v, b, npz, m, workdir, timeout, step):
        res, out, kept = kept_run(keep, v, b, row.get("backend_version"), npz, m, workdir, timeout, step, lock)
        if kept:
            row["accuracy_note"] = kept
        return res, out
    return run_check


def kept_run(keep: dict, v, b, version: str | None, npz: dict, n: int, workdir: Path, timeout: float, step,
             lock) -> tuple[dict, dict | None, str | None]:
    """One validate check's outputs in a nightly, with kept outputs (``keep``: {"dir", "seed", "slot"}): the kept
    outputs of this file, runtime version and inputs when ``SUBSET_N`` samples per set drawn with the night's
    ``seed`` rerun bit-identical, else the whole sets (kept for the next nights). A check whose key falls in
    tonight's ``slot`` of ``FULL_CHECK_EVERY`` runs its whole sets whatever is kept, so the entries are renewed
    on staggered nights and none is older than a week. Returns (worker result, outputs, note or None)."""
    from harness.gate.accuracy import measure
    from harness.gate.kept_outputs import Keep, note
    from harness.gate.row_checks import SUBSET_N, full_check_night, identical, pick, subset_feed, subset_index
    with lock:      # one per held-out input set: its arrays are hashed once a run
        ref = keep.setdefault("refs", {}).setdefault(tuple(sorted((k, str(p)) for k, p in npz.items())), {"npz": npz})
    entry = Keep(keep["dir"], v, b, version, 1, ref, lock, any_engine=True)
    full = full_check_night(f"{v.name}/{b.name}", keep["slot"])
    kept = None if full or n <= SUBSET_N else entry.lookup()
    if kept is not None:
        idx = subset_index(n, SUBSET_N, keep["seed"])
        with lock:
            feed = subset_feed(ref, idx, workdir)
        step(f"{v.name} on {b.name}: outputs kept, {SUBSET_N} per set rerun")
        res, got = measure(v, b, feed, workdir, timeout)
        if got is not None and identical(pick(kept[0], idx), got):
            return res, kept[0], note(kept[1])
    step(f"{v.name} on {b.name}")
    res, out = measure(v, b, npz, workdir, timeout)
    if out is not None:
        entry.store(out)
    return res, out, None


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
    task_only = [e for e in result["variants"] if e["passed"] is None and e.get("reference_kind") == "none"]
    skips = [e for e in result["variants"] if e["passed"] is None and e.get("reference_kind") != "none"]
    if fails:
        lines += ["", "Failures (these fail the run: wrong numbers, or the primary runtime cannot run it):"]
        lines += _failure_lines(fails)
    if secondary:
        lines += ["", "Fails on a secondary runtime that cannot run the file (reported; does not fail the run):"]
        lines += _failure_lines(secondary)
    if task_only:
        lines += ["", "Task metrics only (no reference given: no parity bounds applied; import with --reference "
                      "for parity):"]
        lines += [f"- {e['name']} on {e['runtime']}: MNE clean {num(e['mne_clean'], '.4g')} %, noisy "
                  f"{num(e['mne_noisy'], '.4g')} %" for e in task_only]
    if skips:
        lines += ["", "Skipped:"] + [f"- {e['name']} on {e['runtime']}: {e['reason']}" for e in skips]
    lines += ["", f"{'PASSED' if result['passed'] else 'FAILED'}: "
                  f"{sum(e['passed'] is True for e in result['variants'])} passed, {len(fails)} failed, "
                  f"{len(secondary)} failed on a secondary runtime (not gating), "
                  + (f"{len(task_only)} with task metrics only (no reference given), " if task_only else "")
                  + f"{len(skips)} skipped (n = {result['n']} per set, seed {result['seed']})"]
    return "\n".join(lines)


def _failure_lines(entries: list[dict]) -> list[str]:
    lines = []
    for e in entries:
        if e.get("failures"):
            for f in e["failures"]:
                lines.append(f"- {e['name']} on {e['runtime']}: {failure_text(f)}")
        else:
            reason = e["reason"] if len(e["reason"]) <= 240 else e["reason"][:237] + "..."
            lines.append(f"- {e['name']} on {e['runtime']}: {e['status']}: {reason}")
    return lines


def json_summary(result: dict) -> dict:
    """The ``--json`` document: {"passed", "variants": [...]} without per-output detail."""
    keep = ("name", "model", "format", "precision", "runtime", "runtime_version", "bytes", "status", "reason",
            "max_abs", "mean_abs", "cosine", "cosine_min", "mne_clean", "mne_noisy", "dmne_clean", "dmne_noisy",
            *METRICS, "task", "limiting", "passed", "primary", "gating", "checks", "failures", "release", "reference",
            "compared_outputs", "adapter", "reference_kind")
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
