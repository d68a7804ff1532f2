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
* Accuracy: every row runs the held-out sets in its first repeat's worker, after its timing (no
  extra worker; ``harness.row_checks``); slow engines evaluate ``eval_n`` samples per set (a backend
  class attribute: their accuracy is a check that the engine computes the same function, not a
  statistic to a tenth of a percent). Nothing is run twice: the sets and the reference's outputs are
  made once per process (``harness.eval_cache``), a 1-thread row on a validation runtime takes
  validate's outputs, and another thread count runs 16 samples per set unless its numbers differ.
  Validate's workers run two at a time (accuracy is never timed).
"""
from __future__ import annotations

from typing import Mapping


def latency_config(cfg: Mapping, backend, user_protocol: Mapping | None, rep: int) -> dict:
    """The worker's latency settings for ``backend`` in repeat ``rep``: the bench protocol, the
    backend's own bounds (``latency_protocol``) unless the caller set a protocol, bare loop in the
    first repeat only."""
    own = {} if user_protocol else dict(getattr(backend, "latency_protocol", None) or {})
    return {**cfg, **own, "bare": rep == 0}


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
