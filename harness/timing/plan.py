"""How much work the bench does per backend: what keeps a full nightly within minutes (pure helpers).

* Slow engines (the OpenCL ones on PoCL: 25-230 ms per landmark inference) time a bounded number
  of runs (``latency_protocol`` on the backend class) instead of the fast engines' 50 runs and
  0.5 s: a worker of theirs stops after ``max_s`` of timed runs.
* An engine that loads for seconds per worker (tinygrad: ONNX import, compile, JIT capture) runs
  ``max_repeats`` interleaved repeats (class attribute) instead of the bench's three.
* Per-op profiles (``op_profile_job``) run once per variant x backend at the first thread count, each in
  a worker of its own after the latency repeats, and are kept beside the manifest (``op_profiles.json``):
  a nightly re-measures a profile when the file or the runtime version changed or it is a week old.
* The bare-loop overhead measurement runs in the first repeat of the first thread count's row only (it
  doubles a worker's timed work and is a per-file figure, not a latency that the regression check compares).
* Accuracy: every row runs the held-out sets in its first repeat's worker, after its timing (no
  extra worker; ``harness.gate.row_checks``); slow engines evaluate ``eval_n`` samples per set (a backend
  class attribute: their accuracy is a check that the engine computes the same function, not a
  statistic to a tenth of a percent). Nothing is run twice: the sets and the reference's outputs are
  made once per process (``harness.gate.eval_cache``), a 1-thread row on a validation runtime takes
  validate's outputs, and another thread count runs 8 samples per set unless its numbers differ.
  Validate's workers run two at a time (accuracy is never timed).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping


def latency_config(cfg: Mapping, backend, user_protocol: Mapping | None, rep: int, first_threads: bool = True) -> dict:
    """The worker's latency settings for ``backend`` in repeat ``rep``: the bench protocol, the
    backend's own bounds (``latency_protocol``) unless the caller set a protocol, bare loop in the
    first repeat of the first thread count's row only (the harness's own overhead per file and runtime)."""
    own = {} if user_protocol else dict(getattr(backend, "latency_protocol", None) or {})
    return {**cfg, **own, "bare": rep == 0 and first_threads}


def pass_plan(todo: list, threads, at_once: bool = True) -> list[tuple[int, list]]:
    """One round-robin pass as [(slots, rows)] per thread count, the first thread count first (another thread
    count's row checks its outputs against them): rows of ``t`` threads are timed ``cpu_count // t`` at a
    time (2 one-thread rows on 2 cores, each taking the next row when it is done; a 2-thread row alone),
    one at a time when ``at_once`` is off. Pure but for ``os.cpu_count``."""
    import os
    cores = os.cpu_count() or 1
    out = []
    for t in [threads[0], *[x for x in dict.fromkeys(threads) if x != threads[0]]]:
        rows = [c for c in todo if c.row["threads"] == t]
        if rows:
            out.append((max(1, cores // max(1, int(t))) if at_once else 1, rows))
    return out


PROFILE_CACHE = "op_profiles.json"     # beside the manifest: the profiles of these very files
PROFILE_MAX_AGE_DAYS = 7.0


def _profile_key(v, backend, threads: int) -> str:
    version = backend.version() if callable(getattr(backend, "version", None)) else "?"
    # a runtime setting that changes which kernels run (LiteRT's int8: VNNI or AMX) makes another profile
    kernels = backend.kernels() if callable(getattr(backend, "kernels", None)) else ""
    return f"{v.sha256 or v.path}|{backend.name}|{version}{'|' + kernels if kernels else ''}|t{threads}"


def load_op_profiles(artifact_dir) -> dict:
    """The profiles kept beside the manifest ({} when none or unreadable)."""
    import json
    try:
        store = json.loads((Path(artifact_dir) / PROFILE_CACHE).read_text())
    except (OSError, ValueError):
        return {}
    return store if isinstance(store, dict) else {}


def cached_op_profile(store: dict, v, backend, threads: int, now: float | None = None) -> dict | None:
    """The profile in ``store`` (:func:`load_op_profiles`) of this file x runtime version x threads if younger
    than ``PROFILE_MAX_AGE_DAYS`` (a per-op profile says where the time goes, not a figure the gate compares: a
    nightly re-measures it when the file or the runtime changes, or once a week), else None."""
    import time
    hit = store.get(_profile_key(v, backend, threads))
    now = time.time() if now is None else now
    if not isinstance(hit, dict) or now - float(hit.get("measured_unix", 0)) > PROFILE_MAX_AGE_DAYS * 86400:
        return None
    return hit


def store_op_profiles(artifact_dir, profiled: list) -> None:
    """Keep the fresh profiles (``[(v, backend, threads, profile)]``) for the next nightlies (atomic)."""
    import json

    from models.atomic import atomic_write
    path = Path(artifact_dir) / PROFILE_CACHE
    store = load_op_profiles(artifact_dir)
    for v, b, t, prof in profiled:
        if prof and not prof.get("error"):
            store[_profile_key(v, b, t)] = prof
    try:
        atomic_write(path, json.dumps(store))
    except OSError:
        pass


def op_profile_job(backend, v, threads: int, feed, timeout: float, workdir) -> dict:
    """Per-op profile of one variant x backend in a worker of its own (``harness.backends.op_profile``): a runtime
    that crashes on a cut model costs the profile, never a latency row. ``{"error": reason}`` when none."""
    import time
    from datetime import datetime, timezone

    from harness.workers.runner import run_worker
    job = {"artifact": v.path, "threads": threads, "inputs": v.inputs, "outputs": v.outputs,
           "adapter": getattr(v, "adapter", None), "op_profile": True,
           "latency": {"feed": str(feed), "warmup_runs": 3, "warmup_s": 0.0, "min_runs": 1, "min_s": 0.0, "max_s": 0.1,
                       "bare": False}}
    res = run_worker(backend, job, timeout=timeout, workdir=workdir)
    if res.get("op_profile"):
        now = time.time()
        return {**res["op_profile"], "measured_unix": now,
                "measured": datetime.fromtimestamp(now, timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
    return {"error": res.get("reason") or "the runtime gave no per-op profile"}


def run_op_profiles(profiled: list, artifact_dir, feeds: dict, timeout: float, work, step) -> None:
    """Per-op times once per variant x backend, fewest threads, in a worker of its own (kept ones reused); each
    row's ``op_profile_s`` says what its profile cost tonight."""
    import time
    fresh, kept_profiles = [], load_op_profiles(artifact_dir)
    for job in profiled:
        row, v, b = job.row, job.v, job.b
        if row["status"] == "ok":
            kept = cached_op_profile(kept_profiles, v, b, row["threads"])
            step(f"{v.name} {b.name} t={row['threads']} per-op profile" + (" (kept)" if kept else ""))
            t0 = time.perf_counter()
            row["op_profile"] = kept or op_profile_job(b, v, row["threads"], feeds[v.model], timeout, work)
            row["op_profile_s"] = round(time.perf_counter() - t0, 2)     # the nightly's rotation estimates from it
            if not kept:
                fresh.append((v, b, row["threads"], row["op_profile"]))
    store_op_profiles(artifact_dir, fresh)
