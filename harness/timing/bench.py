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

import json
import os
import statistics
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Mapping, Sequence

from models.errors import BadInput

from harness.gate import eval_cache

from harness.gate import kept_outputs
from harness.gate.accuracy import (PARALLEL_WORKERS, Artifact, Models, eval_sets, manifest_variants, measure,
                              reference_key, select_models, write_eval_npz)
from harness.backends import BACKENDS, backends_for, resolve_backend
from harness.backends.base import samples_for
from harness.backends.xnnpack_amx import int8_kernels
from harness.timing.plan import (cached_op_profile, latency_config, load_op_profiles, op_profile_job, pass_plan,
                                store_op_profiles)
from harness.timing.rows import TIMING_PROTOCOL, empty_row, merge_latency
from harness.machine import machine_info
from harness.workers.runner import run_worker
from harness.progress import Steps

# rows_at_once: rows of t threads are timed cpu_count // t at a time (harness.timing.plan.pass_plan): on 2
# cores two 1-thread rows side by side, a 2-thread row alone; False times one row at a time
QUICK = {"warmup_runs": 3, "warmup_s": 0.05, "min_runs": 20, "min_s": 0.1, "max_s": 10.0, "block": 10,
         "slow_runs": 5, "slow_s": 0.3, "rows_at_once": True}
FULL = {"warmup_runs": 10, "warmup_s": 0.2, "min_runs": 50, "min_s": 0.3, "max_s": 5.0, "block": 20,
        "slow_runs": 10, "slow_s": 1.0, "rows_at_once": True}


def _entry_problem(root: Path, e: dict) -> str | None:
    """Why one manifest entry cannot be benchmarked (None if it can)."""
    from quantization.manifest import check_artifact_bytes, sha256_file
    path = root / str(e.get("path", ""))
    try:
        if not path.is_file():
            return f"{path}: artifact missing"
        if path.stat().st_size != e.get("bytes"):
            return f"{path}: {path.stat().st_size} bytes, manifest says {e.get('bytes')} (truncated or replaced)"
        if sha256_file(path) != e.get("sha256"):
            return f"{path}: sha256 does not match the manifest"
        check_artifact_bytes(path, e.get("format"), path.read_bytes())
    except BadInput as err:
        return str(err)
    return None


def bench_variants(artifact_dir: Path) -> tuple[list[Artifact], dict[str, str]]:
    """Variants of the manifest and {variant name: problem} for the broken ones.

    A manifest that passes ``load_manifest`` has no problems; otherwise each
    entry is checked on its own so one corrupt artifact becomes failed rows and
    the others still run. A missing or unreadable manifest raises BadInput."""
    from quantization.manifest import MANIFEST, load_manifest
    try:
        return manifest_variants(load_manifest(artifact_dir), artifact_dir), {}
    except BadInput as strict:
        try:
            raw = json.loads((Path(artifact_dir) / MANIFEST).read_text())
            entries = [e for e in raw["variants"] if isinstance(e, dict) and {"name", "model", "format",
                                                                               "precision", "path"} <= set(e)]
        except (OSError, ValueError, KeyError, TypeError):
            raise strict from None
        if not entries:
            raise strict from None
        problems = {e["name"]: p for e in entries if (p := _entry_problem(Path(artifact_dir), e))}
        return manifest_variants({"variants": entries}, artifact_dir), problems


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
    artifact_dir = Path(artifact_dir)
    cfg = {**(QUICK if quick else FULL), **(protocol or {})}
    repeats = repeats if repeats is not None else (1 if quick else 3)
    n_eval = n_eval if n_eval is not None else (32 if quick else 256)
    timeout = timeout if timeout is not None else (60.0 if quick else 180.0)
    threads = [int(t) for t in threads]
    op_profiles = (not quick) if op_profiles is None else op_profiles
    if not threads or any(t < 1 for t in threads):
        raise BadInput(f"--threads {threads}: thread counts must be positive integers")
    from harness.gate import labelled
    from harness.gate.row_checks import (apply_known_limits, check_rows, device_proof, known_limit, load_known_limits,
                                    references)
    from harness.gate.row_checks import SUBSET_N, first_k, identical, read_outputs, subset_feed
    limits = load_known_limits(known_limits)
    registry = Models(models, checkpoint)
    real_sets = labelled.load_sets(eval_images, eval_data) if accuracy else []
    variants, problems = bench_variants(artifact_dir)
    if only_models:
        variants = select_models(variants, only_models, artifact_dir)
    try:
        selected = [resolve_backend(b) for b in backends] if backends is not None else list(BACKENDS.values())
    except (KeyError, ImportError, AttributeError) as e:
        raise BadInput(f"--backend: {e.args[0] if e.args else e}") from None
    want_torch = any(c is BACKENDS["torch"] for c in selected)
    machine = machine_info()
    instances = {c: c() for c in selected}
    versions = {}
    for c, b in instances.items():
        ok, _ = b.available()
        versions[b.name] = b.version() if ok else None

    with tempfile.TemporaryDirectory(prefix="bb-bench-") as tmp:
        work = Path(tmp)
        model_names = list(dict.fromkeys(v.model for v in variants))
        try:
            for m in model_names:
                registry.spec(m)
            first: dict = {}
            for v in variants:
                if v.name not in problems and reference_key(v, registry)[1] == "task":
                    first.setdefault(v.model, v)
            # the torch rows run the reference of each model's exported variants (their source checkpoint)
            refs = [registry.reference(m, work, of=v) for m, v in first.items()] if want_torch else []
        except KeyError as e:
            raise BadInput(f"{artifact_dir / 'manifest.json'}: {e.args[0]}") from None
        all_variants = refs + variants
        rows: list[dict] = []
        configs: list[tuple[dict, Artifact, object]] = []
        for v in all_variants:
            for cls in backends_for(v.format, selected):
                b = instances[cls]
                ok, why = b.available()
                for t in threads:
                    if v.name in problems:
                        rows.append(empty_row(v, b.name, t, "failed", problems[v.name]))
                    elif not ok:
                        rows.append(empty_row(v, b.name, t, "skipped", f"skipped: {why}"))
                    elif quick and (lim := known_limit(limits, {"backend": b.name, "variant": v.name},
                                                       versions[b.name])):
                        # a smoke run does not spend workers on what this engine version is known not to run;
                        # the full nightly still runs it (and flags a limit that no longer holds)
                        rows.append(empty_row(v, b.name, t, "unsupported",
                                              f"unsupported (known: {lim['why']}; not run by --quick)"))
                    else:
                        row = empty_row(v, b.name, t)
                        rows.append(row)
                        configs.append((row, v, b))
        feeds = {}
        for model in dict.fromkeys(v.model for _, v, _ in configs):
            sets = eval_sets(registry.spec(model), 1, seed)
            feeds[model] = write_eval_npz({"clean": sets["clean"]}, work, f"{model}-latency")["clean"]
        ok_variants = [v for v in variants if v.name not in problems]
        n_of = {id(row): samples_for(b, n_eval) for row, _, b in configs}
        want = {(reference_key(v, registry), n_of[id(row)]) for row, v, _ in configs} if accuracy else set()
        results: dict[int, list[dict]] = {id(r): [] for r, _, _ in configs}
        outputs: dict[int, dict | None] = {}
        from_validate: set[int] = set()
        kept_rows: dict[int, float] = {}        # rows whose outputs were kept from an earlier run: stored when
        pending: dict[int, tuple] = {}          # rows with kept outputs to check: (Keep, (outputs, stored when))
        subset_same: set[int] = set()
        first_of = {(v.name, b.name): id(r) for r, v, b in configs if r["threads"] == threads[0]}
        n_lat = sum(min(repeats, getattr(b, "max_repeats", None) or repeats) for _r, _v, b in configs)
        profiled = [(r, v, b) for r, v, b in configs if r["threads"] == threads[0] and callable(getattr(b, "op_profile", None))]
        firsts = [(r, v, b) for r, v, b in configs if r["threads"] == threads[0]] if accuracy else []
        with Steps(progress, len(want) + len(firsts) + n_lat + (len(profiled) if op_profiles else 0), "bench") as step:
            t_acc = time.perf_counter()
            refs_out = references(configs, want, registry, seed, work, timeout, step)
            lock = threading.Lock()

            def own_outputs(row, v, b):
                """A first-thread-count row's outputs: validate's (same file, runtime, threads, samples), kept
                ones (slow engines), else a worker's, before any row is timed (no timed row beside accuracy jobs)."""
                ref = refs_out.get((reference_key(v, registry), n_of[id(row)]))
                if ref is None:
                    return
                done = eval_cache.measured_outputs(v, b.name, row["threads"], registry.spec(v.model),
                                                   n_of[id(row)], seed)
                if done is not None:
                    outputs[id(row)] = done
                    from_validate.add(id(row))
                    return
                keep = kept_outputs.Keep(artifact_dir, v, b, versions.get(b.name), row["threads"], ref, lock)
                if (kept := keep.lookup()) is not None:
                    # checked in the row's first timing worker, after its timing: no worker of its own
                    pending[id(row)] = (keep, kept)
                    with lock:
                        step(f"{v.name} {b.name} t={row['threads']} outputs kept (first {SUBSET_N} rerun after "
                             "its timing)")
                    return
                with lock:
                    step(f"{v.name} {b.name} t={row['threads']} outputs")
                res, out = measure(v, b, ref["npz"], work, timeout, row["threads"])
                if res.get("unsupported"):
                    row.update(status="skipped", reason=f"skipped: {res['unsupported']}")
                elif out is None:
                    row.update(status="failed", reason=res.get("reason", "failed"))
                else:
                    keep.store(out)
                outputs[id(row)] = out

            with ThreadPoolExecutor(PARALLEL_WORKERS) as pool:
                list(pool.map(lambda c: own_outputs(*c), firsts))
            accuracy_s = time.perf_counter() - t_acc

            def measure_row(row, v, b, rep):
                with lock:
                    step(f"{v.name} {b.name} t={row['threads']} [{rep + 1}/{repeats}]")
                job = {"artifact": v.path, "threads": row["threads"], "inputs": v.inputs,
                       "outputs": v.outputs, "adapter": v.adapter,
                       "latency": {**latency_config(cfg, b, protocol, rep, row["threads"] == threads[0]),
                                   "feed": str(feeds[v.model])}}
                # first-thread-count rows have their outputs already (own_outputs) or kept ones to check; the
                # others check theirs against the first-thread row's: both in the first repeat's worker after its
                # timing (a pass times every first-thread-count row before any other)
                verify = pending.get(id(row)) if rep == 0 else None
                ref = refs_out.get((reference_key(v, registry), n_of[id(row)])) \
                    if rep == 0 and (row["threads"] != threads[0] or verify) else None
                base = (verify[1][0] if verify else outputs.get(first_of.get((v.name, b.name)))) if ref else None
                k = SUBSET_N if base is not None and SUBSET_N < n_of[id(row)] else None
                if ref:     # the row's own outputs, from the first repeat's worker after its timing
                    with lock:
                        feed_npz = subset_feed(ref, k, work) if k else ref["npz"]
                    dsts = {s: work / f"out-{id(row)}-{s}.npz" for s in ref["npz"]}
                    job["run"] = [[str(feed_npz[s]), str(dsts[s])] for s in ref["npz"]]
                res = run_worker(b, job, timeout=timeout, workdir=work)
                row["bench_s"] = round((row.get("bench_s") or 0.0) + res.get("wall_s", 0.0), 2)
                if res.get("unsupported"):
                    row.update(status="skipped", reason=f"skipped: {res['unsupported']}",
                               loadavg_before=res.get("loadavg_before"), loadavg_after=res.get("loadavg_after"))
                    return
                if res.get("status") != "ok":
                    row.update(status="failed", reason=res.get("reason", "failed"),
                               loadavg_before=res.get("loadavg_before"), loadavg_after=res.get("loadavg_after"))
                    return
                results[id(row)].append(res)
                if rep == 0:
                    device_proof(row, res.get("profile"))
                    if res.get("setup"):        # what the worker set before loading (LiteRT: "AMX denied")
                        row["worker_setup"] = res["setup"]
                    got = read_outputs(dsts) if ref else None
                    if ref and k and got is not None and identical(first_k(base, k), got):
                        outputs[id(row)] = base         # the kept outputs, or the first-thread row's
                        if verify:
                            kept_rows[id(row)] = verify[1][1]
                        else:
                            subset_same.add(id(row))
                    elif ref:   # other numbers (or sets too small to cut): the whole sets, to be scored (and kept)
                        outputs[id(row)] = out = measure(v, b, ref["npz"], work, timeout, row["threads"])[1] \
                            if k else got
                        if verify and out is not None:
                            verify[0].store(out)

            for rep in range(repeats):
                todo = [(r, v, b) for r, v, b in configs
                        if r["status"] == "ok" and rep < (getattr(b, "max_repeats", None) or repeats)]
                for slots, rows_t in pass_plan(todo, threads, cfg.get("rows_at_once", True)):
                    with ThreadPoolExecutor(min(slots, len(rows_t))) as pool:
                        list(pool.map(lambda c: measure_row(*c, rep), rows_t))
            if op_profiles:     # per-op times once per variant x backend, fewest threads, in a worker of its own
                fresh, kept_profiles = [], load_op_profiles(artifact_dir)
                for row, v, b in profiled:
                    if row["status"] == "ok":
                        kept = cached_op_profile(kept_profiles, v, b, row["threads"])
                        step(f"{v.name} {b.name} t={row['threads']} per-op profile" + (" (kept)" if kept else ""))
                        row["op_profile"] = kept or op_profile_job(b, v, row["threads"], feeds[v.model], timeout, work)
                        if not kept:
                            fresh.append((v, b, row["threads"], row["op_profile"]))
                store_op_profiles(artifact_dir, fresh)
            real = labelled.evaluate(ok_variants, [c for c in selected if c is not BACKENDS["torch"]], real_sets,
                                     registry, work, timeout, on_step=step, include_reference=want_torch) \
                if real_sets and ok_variants else {}
    from harness.gate.validate import load_thresholds
    for row in rows:
        reps = results.get(id(row))
        if row["status"] in ("ok", "fallback") and reps:
            merge_latency(row, reps)
        if row["status"] != "skipped":
            row.update(real.get((row["variant"], row["backend"]), {}))
    if accuracy:
        check_rows(configs, refs_out, outputs, n_of, registry, load_thresholds(config))
        for row, _v, _b in configs:
            if id(row) in from_validate:
                row["accuracy_note"] = "outputs from validate's worker (same file, runtime, thread count and samples)"
            elif id(row) in kept_rows:
                row["accuracy_note"] = kept_outputs.note(kept_rows[id(row)])
            elif id(row) in subset_same:
                row["accuracy_note"] = (f"outputs on the first {SUBSET_N} samples per set bit-identical to the "
                                        f"{threads[0]}-thread row's: its metrics reused")
    apply_known_limits(rows, limits, versions)
    ovh = [{"variant": r["variant"], "backend": r["backend"], "threads": r["threads"], "p50_ms": r["p50_ms"],
            "bare_p50_ms": r.get("bare_p50_ms"), "overhead_pct": r.get("overhead_pct")}
           for r in rows if r["status"] == "ok" and r.get("overhead_pct") is not None]
    machine["loadavg_end"] = list(os.getloadavg())
    return {"rows": rows, "machine": machine, "versions": versions,
            "overhead": {"median_pct": statistics.median(o["overhead_pct"] for o in ovh) if ovh else None,
                         "rows": ovh},
            "protocol": {**cfg, "repeats": repeats, "threads": threads, "n_eval": n_eval, "seed": seed,
                         "timeout_s": timeout, "latency_pooling": "equal runs per repeat (the first n of each)",
                         "timing_protocol": TIMING_PROTOCOL, "regression_statistic": "p10 per repeat",
                         "litert_int8_kernels": int8_kernels()},
            "timing": {"accuracy_s": round(accuracy_s, 2)}}
