"""What a bench row must prove besides its latency: its outputs, its device, and the engine's known limits.

* :func:`accuracy` puts the per-output metrics of the row's own outputs (this backend, this thread
  count) into the row and fails it (``failed``, reason ``accuracy (<metric> <value> > <bound>)``) when a
  bound of ``thresholds.toml`` is missed: a failed row is out of the budget's pass list and in the exit
  code. A row whose outputs are bit-identical to the 1-thread row of the same file and backend says so
  (``accuracy_note``) and reuses its metrics; a row at another thread count shows that on the first
  ``SUBSET_N`` samples per set (``subset_feed``) and runs the whole sets only when they differ.
* :func:`device_proof` copies an OpenCL engine's proof of device (``profile()``: platform, device,
  ``ran_on_opencl``, layer targets, CPU-fallback layer counts) into ``row["opencl"]`` (``row["device"]``
  is the device profile the row was measured on); a net the engine
  moved to its CPU target gets status ``fallback`` (reason ``fallback: ran on CPU ...``), never counted
  as an OpenCL result.
* :func:`apply_known_limits` turns a failed/unsupported row that matches ``harness/gate/known_limits.toml``
  (same backend, engine version, variant, reason) into status ``unsupported`` with reason
  ``unsupported (known: <why>)``; an ok row a known limit names is flagged ``known_limit_fixed``.
"""
from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from models.errors import BadInput

KNOWN_LIMITS = Path(__file__).with_name("known_limits.toml")
ACCURACY_FIELDS = ("max_abs", "mean_abs", "cosine", "cosine_min", "mne_lips", "mne_eyes", "mne_avg",
                   "mne_avg_noisy", "dmne", "dmne_noisy")


def references(configs, want: set, registry, seed: int, work: Path, timeout: float, step) -> dict:
    """{(reference_key, n): {"sets", "npz", "out", "reason", "label"}}: the held-out sets of n samples
    per set and the reference's outputs on them, for every (reference, n) in ``want``."""
    from harness.gate.accuracy import _measure_reference, eval_sets, reference_key, reference_label, write_eval_npz
    from harness.backends import BACKENDS, PRIMARY
    out: dict = {}
    sets_of: dict = {}
    for _row, v, _b in configs:
        for n in sorted({n for (k, n) in want if k == reference_key(v, registry)}):
            key = (reference_key(v, registry), n)
            if key in out:
                continue
            if (v.model, n) not in sets_of:
                sets = eval_sets(registry.spec(v.model), n, seed)
                sets_of[(v.model, n)] = (sets, write_eval_npz(sets, work, f"{v.model}-n{n}"))
            sets, npz = sets_of[(v.model, n)]
            ref_v = registry.reference(v.model, work, of=v)
            step(f"{ref_v.name} reference outputs ({n} per set)")
            backend = BACKENDS["torch" if ref_v.format == "torch" else PRIMARY[ref_v.format]]()
            res, ref_out = _measure_reference(ref_v, backend, npz, work, timeout, (registry.spec(v.model), n, seed))
            out[key] = {"sets": sets, "npz": npz, "out": ref_out, "reason": res.get("reason", ""),
                        "label": reference_label(v, registry), "n": n}
    return out


@dataclass(eq=False)
class RowJob:
    """A bench row being measured: the row, its variant and backend, the samples per set it is checked on, and
    what it gathered (timing results, its own outputs and where they came from)."""
    row: dict
    v: Any                      # harness.gate.accuracy.Artifact
    b: Any                      # a backend instance
    n: int
    results: list = field(default_factory=list)
    outputs: dict | None = None
    source: str = ""            # "validate" | "kept" | "subset": outputs not from a worker of its own
    kept_at: float | None = None
    pending: tuple | None = None    # (Keep, (kept outputs, stored when)): kept outputs to check after timing


SUBSET_N = 8       # samples per set a row at another thread count runs first (bench: ``subset_feed``)


def subset_feed(ref: dict, k: int, work: Path) -> dict[str, Path]:
    """The first ``k`` samples per set of ``ref``'s held-out inputs, as npz files (written once per reference).
    A row at another thread count than the first runs these; bit-identical to the first-thread row's outputs
    on them, that row's metrics stand, else the row runs the whole sets (``bench``)."""
    if k not in ref.setdefault("subset_npz", {}):
        paths = {}
        for s, p in ref["npz"].items():
            dst = Path(work) / f"{Path(p).stem}.first{k}.npz"
            with np.load(p) as z:
                np.savez(dst, **{name: z[name][:k] for name in z.files})
            paths[s] = dst
        ref["subset_npz"][k] = paths
    return ref["subset_npz"][k]


def first_k(out: dict, k: int) -> dict:
    """{set: {output: array}} cut to the first ``k`` samples of every set (pure)."""
    return {s: {name: a[:k] for name, a in o.items()} for s, o in out.items()}


def read_outputs(dsts: dict) -> dict | None:
    """{set: {output: array}} a worker wrote (the files are removed), None when unreadable."""
    try:
        out = {}
        for s, p in dsts.items():
            with np.load(p) as z:
                out[s] = {k: z[k] for k in z.files}
            Path(p).unlink()
        return out
    except (OSError, ValueError):
        return None


def check_rows(jobs: list[RowJob], refs: dict, registry, thresholds: Mapping) -> None:
    """Every measured row's own outputs against its reference and bounds (:func:`accuracy`); a row whose
    outputs equal, bit for bit, those of the same file and backend at another thread count reuses them."""
    from harness.gate.accuracy import reference_key
    from harness.gate.output_metrics import output_metrics
    from harness.gate.bounds import compared
    seen: dict = {}
    for job in jobs:
        row, v = job.row, job.v
        ref = refs.get((reference_key(v, registry), job.n))
        if ref is None or row["status"] not in ("ok", "fallback"):
            continue
        row["reference"], row["accuracy_n"] = ref["label"], ref["n"]
        out = job.outputs
        if ref["out"] is None or out is None:
            why = f"reference failed: {ref['reason']}" if ref["out"] is None else "outputs unreadable"
            row.update(status="failed", reason=f"accuracy: no outputs to compare ({why})")
            continue
        key = (v.name, row["backend"])
        same = seen.get(key)
        if same is not None and identical(same[0], out):
            metrics, note = same[1], f"outputs bit-identical to the {same[2]}-thread row: metrics reused"
        else:
            try:
                metrics, note = output_metrics(registry.spec(v.model), ref["sets"], ref["out"], out, v.compare_outputs), ""
            except (KeyError, ValueError) as e:
                row.update(status="failed", reason=f"accuracy: the outputs do not match the model's ({e})")
                continue
        seen.setdefault(key, (out, metrics, row["threads"]))
        accuracy(row, metrics, thresholds, compared(registry.spec(v.model).outputs, v.compare_outputs), note)


def identical(a: dict, b: dict) -> bool:
    """Two {set: {output: array}} results with the same bits."""
    return a.keys() == b.keys() and all(a[s].keys() == b[s].keys() and
                                        all(np.array_equal(a[s][k], b[s][k]) for k in a[s]) for s in a)


def accuracy(row: dict, metrics: dict | None, thresholds: Mapping, outputs_spec, note: str = "") -> None:
    """Metrics into the row; a missed bound fails it (``harness.gate.bounds.judge``, module docstring)."""
    from harness.gate.bounds import judge, reason_text
    from harness.gate.output_metrics import METRICS
    if metrics is None:
        return
    row.update({k: metrics.get(k) for k in ACCURACY_FIELDS})
    row.update({k: metrics[k] for k in METRICS if k in metrics})
    row["task"] = metrics.get("task")
    if note:
        row["accuracy_note"] = note
    verdict = judge(metrics, thresholds, row.get("model") or "", row["precision"], outputs_spec)
    if verdict is None:
        return
    row["limiting"] = verdict["limiting"]
    if verdict["failures"] and row["status"] == "ok":
        row.update(status="failed", reason=reason_text(verdict["failures"]), failures=verdict["failures"])


def device_proof(row: dict, profile: dict | None) -> None:
    """An OpenCL engine's proof of device into the row; CPU-target fallback -> status "fallback"."""
    if not profile or "ran_on_opencl" not in profile:
        return
    ev = profile.get("evidence") or {}
    dev = {k: profile.get(k) for k in ("platform", "device", "device_type", "opencl_version", "driver_version",
                                       "ran_on_opencl", "target", "precision")}
    dev.update({k: ev[k] for k in ("layers", "layer_targets", "cpu_fallback_layers", "cpu_fallback_layer_types",
                                   "failed_opencl_programs", "opencv_opened_device", "tinygrad_opened_device",
                                   "jit_captured_kernels", "jit_kernel_devices") if k in ev})
    row["opencl"] = dev
    if not dev["ran_on_opencl"] and row["status"] == "ok":
        targets = ev.get("layer_targets") or {}
        where = ", ".join(f"{n} layers on {t}" for t, n in targets.items()) or "outputs not on the OpenCL device"
        row.update(status="fallback", reason=f"fallback: ran on CPU ({where}; device {dev.get('device')})")


def load_known_limits(path: str | Path | None = None) -> list[dict]:
    """``[[limit]]`` tables: backend, version (glob), variants (globs), reason (regex), why."""
    path = Path(path or KNOWN_LIMITS)
    from harness.toml_files import read_toml
    data = read_toml(path, "known-limits file")
    out = []
    for i, lim in enumerate(data.get("limit", [])):
        missing = {"backend", "version", "variants", "reason", "why"} - set(lim)
        if missing:
            raise BadInput(f"{path}: [[limit]] #{i + 1} misses {', '.join(sorted(missing))}")
        try:
            re.compile(lim["reason"])
        except re.error as e:
            raise BadInput(f"{path}: [[limit]] #{i + 1} reason is not a regex ({e})") from None
        out.append(lim)
    return out


def _matches(lim: dict, row: dict, version: str | None) -> bool:
    return (row.get("backend") == lim["backend"] and fnmatch.fnmatch(version or "", lim["version"])
            and any(fnmatch.fnmatch(row.get("variant") or "", v) for v in lim["variants"]))


def known_limit(limits: list[dict], row: dict, version: str | None) -> dict | None:
    """The first limit naming ``row``'s backend, engine version and variant (whatever the reason), else None."""
    return next((lim for lim in limits if _matches(lim, row, version)), None)


def apply_known_limits(rows: list[dict], limits: list[dict], versions: Mapping) -> None:
    """Known engine limits (module docstring); ``versions`` {backend: engine version}."""
    for row in rows:
        version = row.get("backend_version") or versions.get(row.get("backend"))
        for lim in limits:
            if not _matches(lim, row, version):
                continue
            if row["status"] in ("failed", "skipped") and re.search(lim["reason"], row.get("reason") or ""):
                row.update(status="unsupported", reason=f"unsupported (known: {lim['why']})",
                           engine_reason=row.get("reason"))
            elif row["status"] == "ok":
                row["known_limit_fixed"] = lim["why"]
            break
