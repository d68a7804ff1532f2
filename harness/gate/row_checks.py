"""What a bench row must prove besides its latency: its outputs, its device, and the engine's known limits.

* :func:`accuracy` puts the per-output metrics of the row's own outputs (this backend, this thread
  count) into the row and fails it (``failed``, reason ``accuracy (<metric> <value> > <bound>)``) when a
  bound of ``thresholds.toml`` is missed: a failed row is out of the budget's pass list and in the exit
  code. A row whose outputs are bit-identical to the 1-thread row of the same file and backend says so
  (``accuracy_note``) and reuses its metrics; a row at another thread count shows that on the first
  ``SUBSET_N`` samples per set (``subset_feed``) and runs the whole sets only when they differ.
* :func:`device_proof` copies an OpenCL engine's proof of device (``profile()``: platform, device,
  ``ran_on_opencl``, layer targets, CPU-fallback layer counts) into ``row["opencl"]``; a net the engine
  moved to its CPU target gets status ``fallback``, one with some layers on the CPU ``partial`` ("partial:
  K of N layers on the CPU"): neither is an OpenCL latency result, and both are gated on their numbers.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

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
    output_error: str = ""          # why its own outputs are missing, when they are


CHECKED = ("ok", "fallback", "partial")     # rows that ran to the end: their numbers are gated
SUBSET_N = 32      # samples per set a row checks first against outputs it may reuse (bench: ``subset_feed``)
FULL_CHECK_EVERY = 7    # every row checks its whole sets at least once in this many nightlies (bench: full_slot)


def full_check_night(key: str, slot: int | None) -> bool:
    """Does the check named ``key`` run its whole sets tonight, the nightly's ``slot`` (None: no night is)? Each
    key has one night in ``FULL_CHECK_EVERY``, by its crc32, so the checks' full runs spread over the week."""
    import zlib
    return slot is not None and zlib.crc32(key.encode()) % FULL_CHECK_EVERY == slot % FULL_CHECK_EVERY


def subset_index(n: int, k: int, seed: int) -> np.ndarray:
    """``k`` of ``n`` sample indices, drawn with the night's ``seed`` (sorted): every night other inputs."""
    return np.sort(np.random.default_rng(seed).choice(n, size=min(k, n), replace=False))


def subset_feed(ref: dict, idx: np.ndarray, work: Path) -> dict[str, Path]:
    """The samples ``idx`` per set of ``ref``'s held-out inputs, as npz files (written once per reference and
    index set). A row that may reuse other outputs (the first thread count's, or kept ones) runs these first;
    bit-identical to those outputs there, they stand, else the row runs the whole sets (``bench``)."""
    key = hash(idx.tobytes())
    if key not in ref.setdefault("subset_npz", {}):
        paths = {}
        for s, p in ref["npz"].items():
            dst = Path(work) / f"{Path(p).stem}.subset{len(idx)}-{abs(key) % 10**8}.npz"
            with np.load(p) as z:
                np.savez(dst, **{name: z[name][idx] for name in z.files})
            paths[s] = dst
        ref["subset_npz"][key] = paths
    return ref["subset_npz"][key]


def pick(out: dict, idx: np.ndarray) -> dict:
    """{set: {output: array}} cut to the samples ``idx`` of every set (pure)."""
    return {s: {name: a[idx] for name, a in o.items()} for s, o in out.items()}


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
        if ref is None or row["status"] not in CHECKED:
            continue
        row["reference"], row["accuracy_n"] = ref["label"], ref["n"]
        out = job.outputs
        if out is not None and (v.reference or {}).get("parity") is False:    # an import without a reference
            task_metrics_only(row, registry.spec(v.model), ref["sets"], out, v.compare_outputs)
            continue
        if ref["out"] is None or out is None:
            why = f"reference failed: {ref['reason']}" if ref["out"] is None else (job.output_error
                                                                                  or "outputs unreadable")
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


def task_metrics_only(row: dict, spec, sets: dict, out: dict, outputs=None) -> None:
    """A row of an import without a reference: the task metrics of its own outputs (``spec.score``'s MNE per
    held-out set) and no parity bound, since its outputs are compared with nothing; non-finite outputs fail."""
    from harness.gate.output_metrics import EVAL_SETS
    row.update(reference_kind="none", accuracy_note="no reference given: task metrics only, no parity bounds")
    for s in EVAL_SETS:
        o = {k: out[s][k] for k in (outputs or out[s])}
        if not all(np.isfinite(a).all() for a in o.values()):
            row.update(status="failed", reason=f"accuracy: outputs not finite ({s} set)")
            return
        mne = spec.score(o, sets[s])
        if s == "clean":
            row.update({f"mne_{p}": float(mne[p]) if p in mne else None for p in ("lips", "eyes", "avg")})
        else:
            row["mne_avg_noisy"] = float(mne["avg"])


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
    if verdict["failures"] and row["status"] in CHECKED:
        if row.get("advisory_accuracy"):        # reported against the bounds, not gating (the backend says why)
            row.update(advisory_failures=verdict["failures"],
                       reason=f"{reason_text(verdict['failures'])}, not gating: {row['advisory_accuracy']}")
            return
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
    if row["status"] != "ok":
        return
    if not dev["ran_on_opencl"]:
        targets = ev.get("layer_targets") or {}
        where = ", ".join(f"{n} layers on {t}" for t, n in targets.items()) or "outputs not on the OpenCL device"
        row.update(status="fallback", reason=f"fallback: ran on CPU ({where}; device {dev.get('device')})")
    elif ev.get("cpu_fallback_layers"):
        # part of the graph on the CPU: no OpenCL latency result, but its numbers are gated like any row's
        types = ", ".join(f"{k} x{n}" for k, n in (ev.get("cpu_fallback_layer_types") or {}).items())
        row.update(status="partial", reason=f"partial: {ev['cpu_fallback_layers']} of {ev.get('layers', '?')} "
                                            f"layers on the CPU" + (f" ({types})" if types else ""))


def gpu_proof(row: dict, profile: dict | None, rules: dict | None = None) -> None:
    """A GPU delegate's proof of device (``profile()["gpu_delegate"]``, ``harness.backends.litert_gpu``) into
    ``row["gpu"]``. A file the delegate did not take whole gets status "partial: K of N ops on the CPU
    (<types>)", or "failed" where ``gpu_rules.toml`` requires the model to be fully delegated; on a software
    adapter (Mesa's llvmpipe) the latency is labelled (``latency_label``): no phone's GPU latency."""
    d = (profile or {}).get("gpu_delegate")
    if not d:
        return
    from harness.backends.gpu_graph import cpu_summary
    from harness.gate.gpu_rules import load_gpu_rules, required_by
    row["gpu"] = {k: d.get(k) for k in ("fully_delegated", "compiled_for", "ops", "gpu_ops", "cpu_ops",
                                        "cpu_op_types", "refused_ops", "refused_op_types", "partitions",
                                        "counts_match", "device", "adapter_type", "graphics_api", "driver", "icd",
                                        "emulated", "precision", "arithmetic", "compile_ms")}
    if d.get("emulated"):
        row["latency_label"] = f"CPU-emulated GPU device ({(d.get('device') or 'software').split(' (')[0]})"
    if row["status"] != "ok" or d.get("fully_delegated"):
        return
    what = f"{d.get('cpu_ops', '?')} of {d.get('ops', '?')} ops on the CPU ({cpu_summary(d)})"
    rule = required_by(row, load_gpu_rules() if rules is None else rules)
    if rule:
        row.update(status="failed", reason=f"gpu: not fully delegated ({rule}): {what}")
    else:
        row.update(status="partial", reason=f"partial: {what}")
