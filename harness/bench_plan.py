"""How much work the bench does per backend: what keeps a full nightly within minutes (pure helpers).

* Slow engines (the OpenCL ones on PoCL: 25-230 ms per landmark inference) time a bounded number
  of runs (``latency_protocol`` on the backend class) instead of the fast engines' 50 runs and
  0.5 s: a worker of theirs stops after ``max_s`` of timed runs.
* An engine that loads for seconds per worker (tinygrad: ONNX import, compile, JIT capture) runs
  ``max_repeats`` interleaved repeats (class attribute) instead of the bench's three.
* Per-op profiles (``op_profile_job``) run once per variant x backend at the first thread count, each in
  a worker of its own after the latency repeats.
* The bare-loop overhead measurement runs in the first repeat only (it doubles a worker's timed
  work and is a per-row figure, not a latency that the regression check compares).
* Accuracy: a (variant, runtime) that ``validate`` already ran on the same held-out sets takes its
  metrics from the validation (the same files, samples and reference), so the bench does not run
  them a second time; slow engines evaluate ``eval_n`` samples per set (their accuracy is a check
  that the engine computes the same function, not a statistic to a tenth of a percent).
"""
from __future__ import annotations

from typing import Mapping


def latency_config(cfg: Mapping, backend, user_protocol: Mapping | None, rep: int) -> dict:
    """The worker's latency settings for ``backend`` in repeat ``rep``: the bench protocol, the
    backend's own bounds (``latency_protocol``) unless the caller set a protocol, bare loop in the
    first repeat only."""
    own = {} if user_protocol else dict(getattr(backend, "latency_protocol", None) or {})
    return {**cfg, **own, "bare": rep == 0}


def accuracy_groups(backends: list[type], n_eval: int, skip: set[str]) -> dict[int, list[type]]:
    """{samples per set: [backend classes]} of the backends still to evaluate (not in ``skip``)."""
    out: dict[int, list[type]] = {}
    for cls in backends:
        if getattr(cls, "name", None) in skip:
            continue
        n = min(n_eval, int(getattr(cls, "eval_n", None) or n_eval))
        out.setdefault(n, []).append(cls)
    return out


def from_validation(validation: Mapping | None) -> tuple[dict[tuple[str, str], dict], set[str]]:
    """Accuracy rows ``{(variant, runtime): {"status", "reason", "metrics"}}`` from a ``validate_dir``
    result, and the runtimes it covered (empty when there is no validation)."""
    if not validation:
        return {}, set()
    rows: dict[tuple[str, str], dict] = {}
    n = validation.get("n")
    for e in validation.get("variants", []):
        if e.get("status") == "skipped":
            continue
        metrics = None
        if e.get("status") == "ok":
            metrics = {"mne_lips": e.get("mne_lips"), "mne_eyes": e.get("mne_eyes"), "mne_avg": e.get("mne_clean"),
                       "mne_avg_noisy": e.get("mne_noisy"), "dmne": e.get("dmne_clean"),
                       "dmne_noisy": e.get("dmne_noisy"), "max_abs": e.get("max_abs"),
                       "mean_abs": e.get("mean_abs"), "cosine": e.get("cosine"), "cosine_min": e.get("cosine_min"),
                       "per_output": e.get("per_output")}
        rows[(e["name"], e["runtime"])] = {"status": e["status"] if metrics else "failed",
                                           "reason": e.get("reason", ""), "metrics": metrics, "from": "validate",
                                           "n": n}
    return rows, {runtime for _name, runtime in rows}


def op_profile_job(backend, v, threads: int, feed, timeout: float, workdir) -> dict:
    """Per-op profile of one variant x backend in a worker of its own (``harness.op_profile``): a runtime
    that crashes on a cut model costs the profile, never a latency row. ``{"error": reason}`` when none."""
    from harness.runner import run_worker
    job = {"artifact": v.path, "threads": threads, "inputs": v.inputs, "outputs": v.outputs,
           "adapter": getattr(v, "adapter", None), "op_profile": True,
           "latency": {"feed": str(feed), "warmup_runs": 3, "warmup_s": 0.0, "min_runs": 1, "min_s": 0.0, "max_s": 0.1,
                       "bare": False}}
    res = run_worker(backend, job, timeout=timeout, workdir=workdir)
    if res.get("op_profile"):
        return res["op_profile"]
    return {"error": res.get("reason") or "the runtime gave no per-op profile"}
