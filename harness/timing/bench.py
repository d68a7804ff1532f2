"""``blendbench bench``: latency and accuracy per model variant × backend × threads.

:func:`run_bench` is the library entry point (report / history / nightly build
on it). Protocol: every (variant × backend × threads) runs in its
own worker subprocess with a timeout; repeats are interleaved round-robin over
all configurations so that drift hits all alike; each worker measures load
time, warms up, times runs until both a minimum count and a minimum time are
reached, and times a bare engine-call loop on the same loaded file, in
alternating blocks (the harness overhead). Every row's own outputs (this backend,
this thread count) are checked on the held-out sets in the first repeat's worker,
after its timing (``harness.gate.row_checks``): a row of the same file, runtime, thread
count and samples as a check ``validate`` ran in this process takes that worker's
outputs (``harness.gate.eval_cache``); a row at another thread count than the first runs
the first ``SUBSET_N`` samples per set, and only if its numbers differ from the
first thread count's there, the whole sets.
"""
from __future__ import annotations

import os
import statistics
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

from models.errors import BadInput

from harness.gate import eval_cache

from harness.gate import kept_outputs
from harness.gate.accuracy import (PARALLEL_WORKERS, Artifact, Models, eval_sets, measure,
                              reference_key, select_models, write_eval_npz)
from harness.backends import BACKENDS, backends_for, resolve_backend
from harness.backends.base import samples_for
from harness.backends.xnnpack_amx import int8_kernels
from harness.timing.plan import latency_config, pass_plan, run_op_profiles
from harness.timing.rows import TIMING_PROTOCOL, bench_variants, empty_row, merge_latency
from harness.machine import machine_info
from harness.workers.runner import run_worker
from harness.progress import Steps
from harness.gate.row_checks import (SUBSET_N, RowJob, device_proof, first_k, identical, read_outputs,
                                      references, subset_feed)

# rows_at_once: rows of t threads are timed cpu_count // t at a time (harness.timing.plan.pass_plan): on 2
# cores two 1-thread rows side by side, a 2-thread row alone; False times one row at a time
QUICK = {"warmup_runs": 3, "warmup_s": 0.05, "min_runs": 20, "min_s": 0.1, "max_s": 10.0, "block": 10,
         "slow_runs": 5, "slow_s": 0.3, "rows_at_once": True}
FULL = {"warmup_runs": 10, "warmup_s": 0.2, "min_runs": 50, "min_s": 0.3, "max_s": 5.0, "block": 20,
        "slow_runs": 10, "slow_s": 1.0, "rows_at_once": True}


def run_bench(artifact_dir: str | Path, backends: Sequence | None = None, threads: Sequence[int] = (1, 2),
              quick: bool = False, repeats: int | None = None, progress: bool = True, *,
              models: Mapping | None = None, timeout: float | None = None, n_eval: int | None = None,
              seed: int = 7, accuracy: bool = True, protocol: Mapping | None = None,
              op_profiles: bool | None = None, config: str | Path | None = None,
              only_models: Sequence[str] | None = None, eval_images: str | Path | None = None,
              eval_data: str | Path | None = None, checkpoint: str | Path | None = None,
              known_limits: str | Path | None = None) -> dict:
    """Benchmark every variant of ``artifact_dir/manifest.json`` (plus the torch
    fp32 reference of each model) on every selected backend that loads it.

    ``backends``: names in ``BACKENDS``, classes, or ``"module:Class"`` refs
    (default: all); ``threads``: thread counts; ``quick``: short protocol
    (``QUICK``, 1 repeat, 32 eval samples) vs ``FULL`` (3 repeats, 256);
    ``repeats``: interleaved repeats per configuration; ``models``: {name:
    ModelSpec} instead of the registry; ``timeout``: seconds per worker;
    ``n_eval``/``seed``: accuracy set; ``accuracy=False`` skips MNE;
    ``protocol``: overrides of the latency settings (keys of ``FULL``);
    ``op_profiles``: per-op times (``harness.backends.op_profile``) of each variant x backend at the first
    thread count, each in a worker of its own after the repeats (default: not with ``quick``);
    ``config``: a thresholds TOML (``harness.gate.validate.load_thresholds``) for the rows' accuracy bounds;
    ``checkpoint``: where the variants' source checkpoint is, if not at the recorded path
    (``harness.gate.reference``); ``known_limits``: engine-limits file (default ``harness/gate/known_limits.toml``);
    ``only_models``: bench only the
    manifest's variants of these models (globs); ``eval_images`` / ``eval_data``: labelled data of the
    landmark / blendshape task, scored per row beside the synthetic MNE (``harness.gate.labelled``).

    Returns ``{"rows": [row], "machine": machine_info() + loadavg_end,
    "versions": {backend: version|None}, "overhead": {"median_pct", "rows":
    [{variant, backend, threads, p50_ms, bare_p50_ms, overhead_pct}]},
    "protocol": {...}}``. A row has every key of the CONTRACTS.md row schema
    (``ROW_KEYS``; ``gflops`` is None here) plus "bytes", "sha256" (the artifact's), "reference",
    "repeats", "runs_per_repeat", "repeat_p50_ms", "repeat_mean_ms", "repeat_p10_ms", "timing_protocol",
    "bare_p50_ms", "overhead_pct",
    "backend_version", "bench_s" (wall seconds of its latency workers), "op_profile" (where the runtime
    gives one), the accuracy and per-output metrics of its own outputs (``harness.gate.row_checks``; slow
    engines, a backend class's ``eval_n``, on fewer samples per set) and "device" (OpenCL rows: the
    proof of device). Statuses: "ok"; "failed" (crash, hang, load error, or ``accuracy (<metric>
    <value> > <bound>)``, its latency kept); "skipped" (backend missing, or the engine says
    "unsupported: ..."); "fallback" (an OpenCL engine ran the net on its CPU target); "unsupported"
    (a known engine limit, ``harness/gate/known_limits.toml``; with ``quick`` such a row is not run at all).
    The run goes on.
    """
    run = _settings(artifact_dir, threads, quick, repeats, models, timeout, n_eval, seed, accuracy, protocol,
                    op_profiles, checkpoint, known_limits)
    from harness.gate import labelled
    real_sets = labelled.load_sets(eval_images, eval_data) if accuracy else []
    run.variants, run.problems = bench_variants(run.artifact_dir)
    if only_models:
        run.variants = select_models(run.variants, only_models, run.artifact_dir)
    _engines(run, backends)
    with tempfile.TemporaryDirectory(prefix="bb-bench-") as tmp:
        run.work = Path(tmp)
        _plan_rows(run, _references_to_time(run), quick)
        _latency_feeds(run)
        firsts = [j for j in run.jobs if j.row["threads"] == run.threads[0]] if accuracy else []
        profiled = [j for j in run.jobs if j.row["threads"] == run.threads[0]
                    and callable(getattr(j.b, "op_profile", None))]
        want = {(reference_key(j.v, run.registry), j.n) for j in run.jobs} if accuracy else set()
        n_lat = sum(min(run.repeats, getattr(j.b, "max_repeats", None) or run.repeats) for j in run.jobs)
        total = len(want) + len(firsts) + n_lat + (len(profiled) if run.op_profiles else 0)
        with Steps(progress, total, "bench") as step:
            run.step = step
            t_acc = time.perf_counter()
            run.refs_out = references([(j.row, j.v, j.b) for j in run.jobs], want, run.registry, run.seed,
                                      run.work, run.timeout, step)
            with ThreadPoolExecutor(PARALLEL_WORKERS) as pool:
                list(pool.map(lambda j: _own_outputs(run, j), firsts))
            run.accuracy_s = time.perf_counter() - t_acc
            _timing_passes(run)
            if run.op_profiles:
                run_op_profiles(profiled, run.artifact_dir, run.feeds, run.timeout, run.work, step)
            ok_variants = [v for v in run.variants if v.name not in run.problems]
            real = labelled.evaluate(ok_variants, [c for c in run.selected if c is not BACKENDS["torch"]], real_sets,
                                     run.registry, run.work, run.timeout, on_step=step,
                                     include_reference=run.want_torch) if real_sets and ok_variants else {}
    _finish_rows(run, real, config)
    return _bench_result(run)


@dataclass
class _Run:
    """One bench run's settings and state, passed from step to step."""
    artifact_dir: Path
    cfg: dict
    repeats: int
    n_eval: int
    timeout: float
    threads: list[int]
    seed: int
    accuracy: bool
    protocol: Mapping | None
    op_profiles: bool
    registry: Models
    limits: list
    machine: dict
    variants: list = field(default_factory=list)
    problems: dict = field(default_factory=dict)
    selected: list = field(default_factory=list)
    instances: dict = field(default_factory=dict)
    versions: dict = field(default_factory=dict)
    want_torch: bool = False
    work: Path | None = None
    rows: list = field(default_factory=list)
    jobs: list = field(default_factory=list)
    feeds: dict = field(default_factory=dict)
    refs_out: dict = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    step: Callable = print
    accuracy_s: float = 0.0

    def ref_of(self, job: RowJob) -> dict | None:
        return self.refs_out.get((reference_key(job.v, self.registry), job.n))

    def first_job(self, job: RowJob) -> RowJob | None:
        """The row of the same file and backend at the first thread count."""
        return next((j for j in self.jobs if j.v.name == job.v.name and j.b.name == job.b.name
                     and j.row["threads"] == self.threads[0]), None)


def _settings(artifact_dir, threads, quick, repeats, models, timeout, n_eval, seed, accuracy, protocol,
              op_profiles, checkpoint, known_limits) -> _Run:
    """The run's protocol from the arguments (``QUICK`` or ``FULL``, overridden)."""
    from harness.gate.row_checks import load_known_limits
    threads = [int(t) for t in threads]
    if not threads or any(t < 1 for t in threads):
        raise BadInput(f"--threads {threads}: thread counts must be positive integers")
    return _Run(artifact_dir=Path(artifact_dir), cfg={**(QUICK if quick else FULL), **(protocol or {})},
                repeats=repeats if repeats is not None else (1 if quick else 3),
                n_eval=n_eval if n_eval is not None else (32 if quick else 256),
                timeout=timeout if timeout is not None else (60.0 if quick else 180.0), threads=threads,
                seed=seed, accuracy=accuracy, protocol=protocol,
                op_profiles=(not quick) if op_profiles is None else op_profiles,
                registry=Models(models, checkpoint), limits=load_known_limits(known_limits), machine=machine_info())


def _engines(run: _Run, backends) -> None:
    """The selected backend classes, one instance each, and their engine versions (None: not installed)."""
    try:
        run.selected = [resolve_backend(b) for b in backends] if backends is not None else list(BACKENDS.values())
    except (KeyError, ImportError, AttributeError) as e:
        raise BadInput(f"--backend: {e.args[0] if e.args else e}") from None
    run.want_torch = any(c is BACKENDS["torch"] for c in run.selected)
    run.instances = {c: c() for c in run.selected}
    for b in run.instances.values():
        ok, _ = b.available()
        run.versions[b.name] = b.version() if ok else None


def _references_to_time(run: _Run) -> list[Artifact]:
    """The torch rows: the reference of each model's exported variants (their source checkpoint)."""
    try:
        for m in dict.fromkeys(v.model for v in run.variants):
            run.registry.spec(m)
        first: dict = {}
        for v in run.variants:
            if v.name not in run.problems and reference_key(v, run.registry)[1] == "task":
                first.setdefault(v.model, v)
        return [run.registry.reference(m, run.work, of=v) for m, v in first.items()] if run.want_torch else []
    except KeyError as e:
        raise BadInput(f"{run.artifact_dir / 'manifest.json'}: {e.args[0]}") from None


def _plan_rows(run: _Run, refs: list[Artifact], quick: bool) -> None:
    """One row per variant x backend x threads; the runnable ones become jobs."""
    from harness.gate.row_checks import known_limit
    for v in refs + run.variants:
        for cls in backends_for(v.format, run.selected):
            b = run.instances[cls]
            ok, why = b.available()
            for t in run.threads:
                if v.name in run.problems:
                    run.rows.append(empty_row(v, b.name, t, "failed", run.problems[v.name]))
                elif not ok:
                    run.rows.append(empty_row(v, b.name, t, "skipped", f"skipped: {why}"))
                elif quick and (lim := known_limit(run.limits, {"backend": b.name, "variant": v.name},
                                                   run.versions[b.name])):
                    # a smoke run does not spend workers on what this engine version is known not to run;
                    # the full nightly still runs it (and flags a limit that no longer holds)
                    run.rows.append(empty_row(v, b.name, t, "unsupported",
                                              f"unsupported (known: {lim['why']}; not run by --quick)"))
                else:
                    row = empty_row(v, b.name, t)
                    run.rows.append(row)
                    run.jobs.append(RowJob(row, v, b, samples_for(b, run.n_eval)))


def _latency_feeds(run: _Run) -> None:
    """One held-out input per model, the sample every timed run feeds."""
    for model in dict.fromkeys(j.v.model for j in run.jobs):
        sets = eval_sets(run.registry.spec(model), 1, run.seed)
        run.feeds[model] = write_eval_npz({"clean": sets["clean"]}, run.work, f"{model}-latency")["clean"]


def _own_outputs(run: _Run, job: RowJob) -> None:
    """A first-thread-count row's outputs: validate's (same file, runtime, threads, samples), kept ones (slow
    engines), else a worker's, before any row is timed (no timed row beside accuracy jobs)."""
    row, v, b = job.row, job.v, job.b
    ref = run.ref_of(job)
    if ref is None:
        return
    done = eval_cache.measured_outputs(v, b.name, row["threads"], run.registry.spec(v.model), job.n, run.seed)
    if done is not None:
        job.outputs, job.source = done, "validate"
        return
    keep = kept_outputs.Keep(run.artifact_dir, v, b, run.versions.get(b.name), row["threads"], ref, run.lock)
    if (kept := keep.lookup()) is not None:
        job.pending = (keep, kept)      # checked in the row's first timing worker, after its timing
        with run.lock:
            run.step(f"{v.name} {b.name} t={row['threads']} outputs kept (first {SUBSET_N} rerun after its timing)")
        return
    with run.lock:
        run.step(f"{v.name} {b.name} t={row['threads']} outputs")
    res, out = measure(v, b, ref["npz"], run.work, run.timeout, row["threads"])
    if res.get("unsupported"):
        row.update(status="skipped", reason=f"skipped: {res['unsupported']}")
    elif out is None:
        row.update(status="failed", reason=res.get("reason", "failed"))
    else:
        keep.store(out)
    job.outputs = out


def _timing_passes(run: _Run) -> None:
    """The interleaved repeats: each pass times every ok row (first-thread-count rows first)."""
    for rep in range(run.repeats):
        todo = [j for j in run.jobs if j.row["status"] == "ok" and rep < (getattr(j.b, "max_repeats", None)
                                                                          or run.repeats)]
        for slots, jobs in pass_plan(todo, run.threads, run.cfg.get("rows_at_once", True)):
            with ThreadPoolExecutor(min(slots, len(jobs))) as pool:
                list(pool.map(lambda j: _time_row(run, j, rep), jobs))


def _output_check(run: _Run, job: RowJob, rep: int) -> tuple[dict | None, dict | None, int | None]:
    """What the row's first timing worker also computes after its timing: (reference, base outputs to compare
    with, samples per set to run). First-thread rows with kept outputs check those; other thread counts check
    theirs against the first-thread row's, on the first ``SUBSET_N`` samples per set."""
    if rep != 0 or not (job.row["threads"] != run.threads[0] or job.pending):
        return None, None, None
    ref = run.ref_of(job)
    if not ref:
        return None, None, None
    first = run.first_job(job)
    base = job.pending[1][0] if job.pending else (first.outputs if first is not None else None)
    k = SUBSET_N if base is not None and SUBSET_N < job.n else None
    return ref, base, k


def _time_row(run: _Run, job: RowJob, rep: int) -> None:
    """One repeat of one row in a worker; in the first repeat, its device proof and its output check."""
    row, v, b = job.row, job.v, job.b
    with run.lock:
        run.step(f"{v.name} {b.name} t={row['threads']} [{rep + 1}/{run.repeats}]")
    job_spec = {"artifact": v.path, "threads": row["threads"], "inputs": v.inputs, "outputs": v.outputs,
                "adapter": v.adapter,
                "latency": {**latency_config(run.cfg, b, run.protocol, rep, row["threads"] == run.threads[0]),
                            "feed": str(run.feeds[v.model])}}
    ref, base, k = _output_check(run, job, rep)
    dsts = {}
    if ref:
        with run.lock:
            feed_npz = subset_feed(ref, k, run.work) if k else ref["npz"]
        dsts = {s: run.work / f"out-{id(row)}-{s}.npz" for s in ref["npz"]}
        job_spec["run"] = [[str(feed_npz[s]), str(dsts[s])] for s in ref["npz"]]
    res = run_worker(b, job_spec, timeout=run.timeout, workdir=run.work)
    row["bench_s"] = round((row.get("bench_s") or 0.0) + res.get("wall_s", 0.0), 2)
    load = {"loadavg_before": res.get("loadavg_before"), "loadavg_after": res.get("loadavg_after")}
    if res.get("unsupported"):
        row.update(status="skipped", reason=f"skipped: {res['unsupported']}", **load)
        return
    if res.get("status") != "ok":
        row.update(status="failed", reason=res.get("reason", "failed"), **load)
        return
    job.results.append(res)
    if rep == 0:
        device_proof(row, res.get("profile"))
        if res.get("setup"):        # what the worker set before loading (LiteRT: "AMX denied")
            row["worker_setup"] = res["setup"]
        if ref:
            _settle_outputs(run, job, ref, base, k, read_outputs(dsts))


def _settle_outputs(run: _Run, job: RowJob, ref: dict, base, k, got) -> None:
    """The row's outputs after its check: the base ones when bit-identical on the subset, else the whole sets."""
    if k and got is not None and identical(first_k(base, k), got):
        job.outputs = base                  # the kept outputs, or the first-thread row's
        if job.pending:
            job.source, job.kept_at = "kept", job.pending[1][1]
        else:
            job.source = "subset"
        return
    # other numbers (or sets too small to cut): the whole sets, to be scored (and kept)
    job.outputs = measure(job.v, job.b, ref["npz"], run.work, run.timeout, job.row["threads"])[1] if k else got
    if job.pending and job.outputs is not None:
        job.pending[0].store(job.outputs)


def _finish_rows(run: _Run, real: dict, config) -> None:
    """Latency pooled into the rows, labelled scores, the accuracy checks and notes, the known limits."""
    from harness.gate.bounds import load_thresholds
    from harness.gate.row_checks import apply_known_limits, check_rows
    results = {id(j.row): j.results for j in run.jobs}
    for row in run.rows:
        reps = results.get(id(row))
        if row["status"] in ("ok", "fallback") and reps:
            merge_latency(row, reps)
        if row["status"] != "skipped":
            row.update(real.get((row["variant"], row["backend"]), {}))
    if run.accuracy:
        check_rows(run.jobs, run.refs_out, run.registry, load_thresholds(config))
        for job in run.jobs:
            if job.source == "validate":
                job.row["accuracy_note"] = ("outputs from validate's worker (same file, runtime, thread count and "
                                            "samples)")
            elif job.source == "kept":
                job.row["accuracy_note"] = kept_outputs.note(job.kept_at)
            elif job.source == "subset":
                job.row["accuracy_note"] = (f"outputs on the first {SUBSET_N} samples per set bit-identical to the "
                                            f"{run.threads[0]}-thread row's: its metrics reused")
    apply_known_limits(run.rows, run.limits, run.versions)


def _bench_result(run: _Run) -> dict:
    """The bench's result (``run_bench``'s docstring)."""
    ovh = [{"variant": r["variant"], "backend": r["backend"], "threads": r["threads"], "p50_ms": r["p50_ms"],
            "bare_p50_ms": r.get("bare_p50_ms"), "overhead_pct": r.get("overhead_pct")}
           for r in run.rows if r["status"] == "ok" and r.get("overhead_pct") is not None]
    run.machine["loadavg_end"] = list(os.getloadavg())
    return {"rows": run.rows, "machine": run.machine, "versions": run.versions,
            "overhead": {"median_pct": statistics.median(o["overhead_pct"] for o in ovh) if ovh else None,
                         "rows": ovh},
            "protocol": {**run.cfg, "repeats": run.repeats, "threads": run.threads, "n_eval": run.n_eval,
                         "seed": run.seed, "timeout_s": run.timeout,
                         "latency_pooling": "equal runs per repeat (the first n of each)",
                         "timing_protocol": TIMING_PROTOCOL, "regression_statistic": "p10 per repeat",
                         "litert_int8_kernels": int8_kernels()},
            "timing": {"accuracy_s": round(run.accuracy_s, 2)}}
