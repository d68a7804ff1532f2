"""The bench's aarch64 rows (``litert-arm64``: LiteRT's aarch64 XNNPACK kernels under qemu-user).

Emulation costs ~270x native (a landmark invoke ~0.7 s), so these rows are planned differently from the rest:

* one thread count, the run's first (their figure is accuracy, and the kernels are the same at any count);
* in a nightly, a rotation (``harness.timing.rotating_rows``, as every emulated device's rows): every file's
  aarch64 numbers are checked once in ``rotation_every`` (7) nights, 2-3 files a night (~1-2 minutes). A plain
  ``blendbench bench`` runs every file. What ran is in the result's ``"rotating"``;
* each row checks ``eval_n`` (8) samples per set against the reference like any row, and carries
  ``x86_diff``: per output max |x86 - aarch64| and the output's range, the same file and samples run on the
  x86 twin (``litert``, in a worker of its own after the timing passes);
* what the worker timed is no phone's latency: it is kept as ``emulated_ms`` with ``latency_label``, and the
  row's latency fields stay empty (no plot, budget, ratio or regression reads an emulated time).

Every CPU row gets ``kernels``: where its numbers were computed ("x86 (<isa>)" / "aarch64 (qemu <cpu>)"),
which the report's verdict table shows.
"""
from __future__ import annotations

from harness.backends import BACKENDS
from harness.backends.litert_arm64 import kernel_diff

X86_CPU_BACKENDS = ("torch", "onnxruntime", "litert", "tflite-runtime")
LATENCY_KEYS = ("p50_ms", "p90_ms", "p99_ms", "mean_ms", "std_ms", "min_ms", "bare_p50_ms", "overhead_pct")
SERIES_KEYS = ("repeat_p50_ms", "repeat_mean_ms", "repeat_p10_ms", "timing_protocol")  # no latency baseline


def is_arm64(backend) -> bool:
    return bool(getattr(backend, "x86_twin", None))


def x86_differences(run) -> None:
    """Each aarch64 row's ``x86_diff``: its file on the x86 twin over the same samples, per output."""
    from harness.gate.accuracy import measure
    for job in run.jobs:
        if not is_arm64(job.b) or job.outputs is None or (ref := run.ref_of(job)) is None:
            continue
        twin = BACKENDS[job.b.x86_twin]()
        ok, why = twin.available()
        if not ok:
            job.row["x86_diff_error"] = f"{twin.name} not available: {why}"
            continue
        with run.lock:
            run.step(f"{job.v.name} {twin.name} on the {job.n} samples per set of {job.b.name}")
        res, x86 = measure(job.v, twin, ref["npz"], run.work, run.timeout, job.row["threads"])
        if x86 is None:
            job.row["x86_diff_error"] = f"{twin.name}: {res.get('reason', 'failed')}"[:300]
            continue
        try:
            job.row["x86_diff"] = kernel_diff(x86, job.outputs)
        except ValueError as e:
            job.row["x86_diff_error"] = str(e)
        job.row["x86_twin"] = twin.name


def label_rows(run) -> None:
    """``kernels`` on every CPU row; an aarch64 row's timed figures moved to ``emulated_ms``."""
    isa = (run.machine or {}).get("isa")
    for row in run.rows:
        cls = BACKENDS.get(row["backend"])
        if cls is not None and is_arm64(cls):
            cpu = getattr(run.instances.get(cls), "cpu", None)
            row["kernels"] = f"aarch64 (qemu {cpu})"
            row["qemu_cpu"] = cpu
            emulated_time(row, f"emulated: qemu-user {cpu} on x86 ({isa}), no phone's latency")
        elif row["backend"] in X86_CPU_BACKENDS:
            row["kernels"] = f"x86 ({isa})" if isa else "x86"


def emulated_time(row: dict, label: str) -> None:
    """Move what a worker timed on an emulated CPU out of the row's latency fields (pure on ``row``)."""
    timed = {k: row.get(k) for k in LATENCY_KEYS if row.get(k) is not None}
    if timed:
        row["emulated_ms"] = {k[:-3] if k.endswith("_ms") else k: v for k, v in timed.items()}
    for k in LATENCY_KEYS:
        row[k] = None
    for k in SERIES_KEYS:
        row.pop(k, None)
    row["latency_label"] = label


def diff_table(artifact_dirs, cpus, n: int, seed: int, workdir, timeout: float, step=print) -> dict:
    """``blendbench arm64-diff``: every TFLite file of ``artifact_dirs`` on the x86 build and on the aarch64
    build under each of ``cpus``, on the same ``n`` held-out samples per set: {"rows": [{file, model, release,
    output, range, n, diff: {cpu: max_abs}, errors}], "versions", "cpus", "n", "seed"}."""
    from concurrent.futures import ThreadPoolExecutor
    from pathlib import Path
    from harness.backends.litert import LiteRTBackend
    from harness.backends.litert_arm64 import for_cpu
    from harness.gate.accuracy import PARALLEL_WORKERS, Models, eval_sets, manifest_variants, measure, write_eval_npz
    from quantization.manifest import load_manifest
    models, files, seen = Models(), [], set()
    for d in artifact_dirs:         # a file twice (an export's imported baselines and --baselines) counts once
        for v in manifest_variants(load_manifest(Path(d)), Path(d)):
            if v.format == "tflite" and v.name not in seen:
                seen.add(v.name)
                files.append(v)
    engines = {"x86": LiteRTBackend(), **{c: for_cpu(c) for c in cpus}}
    for name, b in engines.items():
        ok, why = b.available()
        if not ok:
            raise RuntimeError(f"{b.name} ({name}): {why}")
    npz = {}
    for m in dict.fromkeys(v.model for v in files):
        npz[m] = write_eval_npz(eval_sets(models.spec(m), n, seed), Path(workdir), f"{m}-arm64-n{n}")

    def run(job):
        v, name = job
        step(f"{v.name} on {name}")
        return (v.name, name), measure(v, engines[name], npz[v.model], Path(workdir), timeout)
    jobs = [(v, name) for v in files for name in engines]
    with ThreadPoolExecutor(PARALLEL_WORKERS) as pool:
        done = dict(pool.map(run, jobs))
    rows = []
    for v in files:
        res_x86, x86 = done[(v.name, "x86")]
        per_cpu = {c: done[(v.name, c)] for c in cpus}
        diffs = {c: kernel_diff(x86, out) if x86 is not None and out is not None else {}
                 for c, (_res, out) in per_cpu.items()}
        errors = {c: res.get("reason") for c, (res, out) in [("x86", (res_x86, x86)), *per_cpu.items()]
                  if out is None}
        names = sorted(next((d for d in diffs.values() if d), {})) or ["-"]
        for o in names:
            first = next((d[o] for d in diffs.values() if o in d), {})
            rows.append({"file": v.name, "model": v.model, "release": v.release, "precision": v.precision,
                         "output": o, "range": first.get("range"), "n": first.get("n"),
                         "diff": {c: diffs[c].get(o, {}).get("max_abs") for c in cpus}, "errors": errors})
    return {"rows": rows, "cpus": list(cpus), "n": n, "seed": seed,
            "versions": {k: b.version() for k, b in engines.items()}}


def format_diff_table(result: dict) -> str:
    """The table as markdown: file, output, max |x86 - aarch64| per CPU model, the output's range (pure)."""
    def f(x):
        return "–" if x is None else f"{x:.3g}"
    cpus = result["cpus"]
    lines = [f"| file | output | {' | '.join(f'max abs x86 - aarch64 ({c})' for c in cpus)} | output range (x86) | "
             f"samples |", "|---|---|" + "---|" * (len(cpus) + 2)]
    for r in result["rows"]:
        err = "; ".join(f"{k}: {v}" for k, v in r["errors"].items())
        lines.append(f"| {r['file']} | {r['output']} | {' | '.join(f(r['diff'][c]) for c in cpus)} | "
                     f"{f(r['range'])} | {r['n'] if r['n'] is not None else '–'}{' (' + err[:120] + ')' if err else ''} |")
    return "\n".join(lines)
