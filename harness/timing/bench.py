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

The result: ``{"rows": [row], "machine": machine_info() + loadavg_end,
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
<value> > <bound>)``, its latency kept; or the engine cannot run the file, "unsupported: ..."); "skipped"
(the backend is not installed here); "fallback" (an OpenCL engine ran the net on its CPU target);
"partial" (part of the graph ran on the CPU); "unsupported" (a failure that a known engine limit names
exactly, ``harness.gate.known_limits``). The run goes on; ``result["coverage"]`` says how many of the
planned rows were measured and why the others were not (:func:`coverage`).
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

import numpy as np

from models.errors import BadInput


from harness.gate.accuracy import (PARALLEL_WORKERS, Artifact, Models, eval_sets,
                              reference_key, select_models, write_eval_npz)
from harness.backends import BACKENDS, backends_for, resolve_backend
from harness.backends.base import samples_for
from harness.backends.xnnpack_amx import int8_kernels
from harness.timing.plan import latency_config, pass_plan, run_op_profiles
from harness.timing.rows import TIMING_PROTOCOL, bench_variants, empty_row, merge_latency
from harness.machine import machine_info
from harness.workers.runner import run_worker
from harness.progress import Steps
from harness.timing.outputs import accuracy_note, engine_failed, output_check, own_outputs, settle_outputs
from harness.gate.coverage import coverage
from harness.timing import arm64, rotating_rows
from harness.gate.row_checks import (SUBSET_N, RowJob, device_proof, full_check_night, read_outputs, references,
                                      subset_feed, subset_index, gpu_proof)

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
              known_limits: str | Path | None = None, check_seed: int | None = None,
              full_slot: int | None = None) -> dict:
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
    landmark / blendshape task, scored per row beside the synthetic MNE (``harness.gate.labelled``);
    ``check_seed``: the seed of tonight's subsets (a row that may reuse outputs checks ``SUBSET_N`` samples per
    set drawn with it; default: drawn now, recorded in each row); ``full_slot``: rows whose key falls in this
    slot of ``FULL_CHECK_EVERY`` check their whole sets tonight whatever they could reuse (the nightly turns
    the slot night by night; None: no row is forced).

    Returns the rows and what they were measured on (module docstring, "The result").
    """
    run = _settings(artifact_dir, threads, quick, repeats, models, timeout, n_eval, seed, accuracy, protocol,
                    op_profiles, checkpoint, known_limits)
    run.check_seed = int(check_seed) if check_seed is not None else int.from_bytes(os.urandom(4), "little") >> 1
    run.full_slot = full_slot
    from harness.gate import labelled
    real_sets = labelled.load_sets(eval_images, eval_data) if accuracy else []
    run.variants, run.problems = bench_variants(run.artifact_dir)
    run.seen = rotating_rows.load_seen(run.artifact_dir)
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
                list(pool.map(lambda j: own_outputs(run, j), firsts))
            run.accuracy_s = time.perf_counter() - t_acc
            _timing_passes(run)
            arm64.x86_differences(run)
            if run.op_profiles:
                run_op_profiles(profiled, run.artifact_dir, run.feeds, run.timeout, run.work, step)
            ok_variants = [v for v in run.variants if v.name not in run.problems]
            real = labelled.evaluate(ok_variants, [c for c in run.selected if c is not BACKENDS["torch"]], real_sets,
                                     run.registry, run.work, run.timeout, on_step=step,
                                     include_reference=run.want_torch) if real_sets and ok_variants else {}
    _finish_rows(run, real, config)
    rotating_rows.record_seen(run)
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
    check_seed: int = 0
    full_slot: int | None = None
    seen: dict = field(default_factory=dict)        # harness.timing.rotating_rows.SEEN

    def ref_of(self, job: RowJob) -> dict | None:
        return self.refs_out.get((reference_key(job.v, self.registry), job.n))

    def full_check(self, job: RowJob) -> bool:
        """Tonight this row checks its whole sets (the rotation: each row once in ``FULL_CHECK_EVERY`` nights)."""
        return full_check_night(f"{job.v.name}/{job.b.name}/{job.row['threads']}", self.full_slot)

    def subset(self, job: RowJob) -> np.ndarray:
        return subset_index(job.n, SUBSET_N, self.check_seed)

    def first_job(self, job: RowJob) -> RowJob | None:
        """The row of the same file and backend at the first thread count."""
        return next((j for j in self.jobs if j.v.name == job.v.name and j.b.name == job.b.name
                     and j.row["threads"] == self.threads[0]), None)


def _settings(artifact_dir, threads, quick, repeats, models, timeout, n_eval, seed, accuracy, protocol,
              op_profiles, checkpoint, known_limits) -> _Run:
    """The run's protocol from the arguments (``QUICK`` or ``FULL``, overridden)."""
    from harness.gate.known_limits import load_known_limits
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
    for v in refs + run.variants:
        for cls in backends_for(v.format, run.selected):
            b = run.instances[cls]
            ok, why = b.available()
            for t in run.threads:
                plan = rotating_rows.planned(run, v, cls, t)   # emulated devices: one thread count, a rotation
                if plan is False:
                    continue
                if v.name in run.problems:
                    run.rows.append(empty_row(v, b.name, t, "failed", run.problems[v.name]))
                elif not ok:
                    run.rows.append(empty_row(v, b.name, t, "skipped", f"skipped: {why}"))
                elif plan is not True:
                    run.rows.append({**empty_row(v, b.name, t, "skipped", plan), "rotated": True})
                else:
                    row = empty_row(v, b.name, t)
                    last = rotating_rows.last_run(run, v, cls)
                    if last:
                        row["rotation_last"] = last     # the history compares its status with this one
                    if getattr(b, "advisory_accuracy", None):
                        row["advisory_accuracy"] = b.advisory_accuracy
                    run.rows.append(row)
                    run.jobs.append(RowJob(row, v, b, samples_for(b, run.n_eval)))


def _latency_feeds(run: _Run) -> None:
    """One held-out input per model, the sample every timed run feeds."""
    for model in dict.fromkeys(j.v.model for j in run.jobs):
        sets = eval_sets(run.registry.spec(model), 1, run.seed)
        run.feeds[model] = write_eval_npz({"clean": sets["clean"]}, run.work, f"{model}-latency")["clean"]


def _timing_passes(run: _Run) -> None:
    """The interleaved repeats: each pass times every ok row (first-thread-count rows first)."""
    for rep in range(run.repeats):
        todo = [j for j in run.jobs if j.row["status"] == "ok" and rep < (getattr(j.b, "max_repeats", None)
                                                                          or run.repeats)]
        for slots, jobs in pass_plan(todo, run.threads, run.cfg.get("rows_at_once", True)):
            with ThreadPoolExecutor(min(slots, len(jobs))) as pool:
                list(pool.map(lambda j: _time_row(run, j, rep), jobs))


def _time_row(run: _Run, job: RowJob, rep: int) -> None:
    """One repeat of one row in a worker; in the first repeat, its device proof and its output check."""
    row, v, b = job.row, job.v, job.b
    with run.lock:
        run.step(f"{v.name} {b.name} t={row['threads']} [{rep + 1}/{run.repeats}]")
    job_spec = {"artifact": v.path, "threads": row["threads"], "inputs": v.inputs, "outputs": v.outputs,
                "adapter": v.adapter,
                "latency": {**latency_config(run.cfg, b, run.protocol, rep, row["threads"] == run.threads[0]),
                            "feed": str(run.feeds[v.model])}}
    ref, base, k = output_check(run, job, rep)
    dsts = {}
    if ref:
        with run.lock:
            feed_npz = subset_feed(ref, k, run.work) if k is not None else ref["npz"]
        dsts = {s: run.work / f"out-{id(row)}-{s}.npz" for s in ref["npz"]}
        job_spec["run"] = [[str(feed_npz[s]), str(dsts[s])] for s in ref["npz"]]
    res = run_worker(b, job_spec, timeout=rotating_rows.timeout_for(run, v, b), workdir=run.work)
    row["bench_s"] = round((row.get("bench_s") or 0.0) + res.get("wall_s", 0.0), 2)
    if res.get("status") != "ok":
        engine_failed(row, res)
        row.update(loadavg_before=res.get("loadavg_before"), loadavg_after=res.get("loadavg_after"))
        return
    job.results.append(res)
    if rep == 0:
        device_proof(row, res.get("profile"))
        gpu_proof(row, res.get("profile"))
        if res.get("setup"):        # what the worker set before loading (LiteRT: "AMX denied")
            row["worker_setup"] = res["setup"]
        if ref:
            settle_outputs(run, job, ref, base, k, read_outputs(dsts))


def _finish_rows(run: _Run, real: dict, config) -> None:
    """Latency pooled into the rows, labelled scores, the accuracy checks and notes, the known limits."""
    from harness.gate.bounds import load_thresholds
    from harness.gate.known_limits import apply_known_limits, file_features
    from harness.gate.row_checks import check_rows
    results = {id(j.row): j.results for j in run.jobs}
    for row in run.rows:
        reps = results.get(id(row))
        if row["status"] in ("ok", "fallback", "partial") and reps:
            merge_latency(row, reps)
        if row["status"] != "skipped":
            row.update(real.get((row["variant"], row["backend"]), {}))
    arm64.label_rows(run)
    if run.accuracy:
        check_rows(run.jobs, run.refs_out, run.registry, load_thresholds(config))
        for job in run.jobs:
            accuracy_note(run, job)
    paths = {v.name: (v.path, v.format) for v in run.variants}
    feats: dict = {}

    def features(row: dict) -> set[str]:
        if row["variant"] not in feats:
            path, fmt = paths.get(row["variant"], (None, None))
            feats[row["variant"]] = file_features(path, fmt) if path else set()
        return feats[row["variant"]]

    apply_known_limits(run.rows, run.limits, run.versions, features)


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
            "timing": {"accuracy_s": round(run.accuracy_s, 2)}, "coverage": coverage(run.rows),
            "rotating": rotating_rows.rotation_record(run)}
