"""Subprocess entry point: one backend, one artifact, one job.

    python -m harness.workers.worker JOB.json        (or the job as JSON on stdin)

The parent (``harness.workers.runner``) writes the job and reads the result JSON that
the worker writes to ``job["result"]`` (stdout when absent). Job keys:

``backend``   name in ``harness.backends.BACKENDS`` or ``"module:Class"``
``module``    module to import for it (``harness.backends.litert``); only this
              and numpy are imported, so a side venv needs nothing else
``sys_path``  folders to put first on sys.path (test-only backends)
``artifact``  model file (or registered model name for torch); ``threads``
``inputs`` / ``outputs``  expected I/O names in model order (the manifest's);
              the file's own names are mapped to them by name, else by position
``latency``   optional ``{"feed": npz, "warmup_runs", "warmup_s", "min_runs",
              "min_s", "max_s", "max_runs", "block", "bare": bool}``
``run``       optional list of ``[inputs.npz, outputs.npz]``: every sample
              (axis 0) is run alone and the outputs stacked along axis 0
``adapter``   optional I/O adapter of an imported file (``harness.backends.adapters``): the
              file's own tensors are mapped to the task's names and shapes
``op_profile``  optional bool: after the latency, ``backend.op_profile(feed)`` (per-op times,
              ``harness.backends.op_profile``) into the result's ``"op_profile"`` where the backend has one
``mem_limit_mb``  optional cap on the worker's data segment (RLIMIT_DATA: heap and
              anonymous mappings); an allocation past it is a failed result
              "out of memory", not a machine brought down

The result: ``{"status": "ok"|"failed", "reason", "version", "load_ms",
"latency": {...stats, "times_ms", "bare": {...}, "overhead_pct"}, "peak_rss_mb",
"io_mapping"}``, plus ``"unsupported": <engine's reason>`` when ``load`` raised an
error starting with ``"unsupported:"`` (the engine cannot run this graph). A Python error becomes ``status="failed"`` with the reason
and ``"error": {"type", "where"}`` (:func:`engine_error`: the exception's type and source location, what a known
engine limit is matched on); a crash or hang is seen by the parent.
"""
from __future__ import annotations

import importlib
import json
import os
import resource
import sys
import time
import traceback
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from models.atomic import atomic_open, atomic_write  # noqa: E402  (standard library only: fine in a side venv)
from models.jsonsafe import json_default_str  # noqa: E402


class InputError(ValueError):
    """A feed that does not fit the model (names, shape, dtype, NaN)."""


def latency_stats(times_ms) -> dict:
    """p50/p90/p99/mean/std/min/max and count of per-run times in ms (pure)."""
    t = np.asarray(times_ms, dtype=np.float64)
    if t.size == 0:
        return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "mean_ms": None,
                "std_ms": None, "min_ms": None, "max_ms": None, "n_runs": 0}
    p50, p90, p99 = np.percentile(t, [50, 90, 99])
    return {"p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99), "mean_ms": float(t.mean()),
            "std_ms": float(t.std(ddof=1)) if t.size > 1 else 0.0, "min_ms": float(t.min()),
            "max_ms": float(t.max()), "n_runs": int(t.size)}


def peak_rss_mb() -> float:
    """This process's peak RSS. VmHWM (Linux) belongs to the process image and
    starts afresh at exec; getrusage's ru_maxrss keeps the forking parent's
    peak across exec, so it is the fallback only."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # KiB on Linux


def _load_backend(job: dict):
    for p in reversed(job.get("sys_path") or []):
        if p not in sys.path:
            sys.path.insert(0, p)
    ref = job["backend"]
    module = job.get("module")
    if ":" in ref:
        module, _, attr = ref.partition(":")
        return getattr(importlib.import_module(module), attr)()
    mod = importlib.import_module(module)
    for obj in vars(mod).values():
        if isinstance(obj, type) and getattr(obj, "name", None) == ref and obj.__module__ == mod.__name__:
            return obj()
    raise LookupError(f"module {module} defines no backend named {ref!r}")


class NameMap:
    """Expected (manifest) I/O names <-> the loaded file's names."""

    def __init__(self, backend, inputs: list[str] | None, outputs: list[str] | None):
        meta = backend.input_meta() if hasattr(backend, "input_meta") else None
        file_out = backend.output_names() if hasattr(backend, "output_names") else None
        self.meta = {n: (tuple(s), d) for n, s, d in meta} if meta else {}
        file_in = [n for n, _, _ in meta] if meta else None
        self.how = "by-name"
        self.inp = self._map(inputs, file_in, "inputs")
        self.out = self._map(outputs, file_out, "outputs")

    def _map(self, expected, actual, what):
        if not expected or not actual or set(expected) == set(actual):
            return {n: n for n in (expected or actual or [])}
        if len(expected) != len(actual):
            raise InputError(f"model has {len(actual)} {what} {actual}, expected {len(expected)} {expected}")
        self.how = "positional"
        return dict(zip(expected, actual))

    def feed(self, sample: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {self.inp.get(k, k): v for k, v in sample.items()}

    def back(self, outputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rev = {v: k for k, v in self.out.items()}
        return {rev.get(k, k): v for k, v in outputs.items()}


def check_arrays(arrays: dict[str, np.ndarray], names: NameMap, source: str) -> None:
    """Raise InputError naming ``source`` and the array if a batch (samples
    along axis 0; the model's batch dim is 1) does not fit the model."""
    for expected, file_name in names.inp.items():
        if expected not in arrays:
            raise InputError(f"{source}: missing array {expected!r} (has {sorted(arrays)})")
        a = arrays[expected]
        shape, dtype = names.meta.get(file_name, (None, None))
        want = np.dtype(dtype or "float32")
        if shape is not None and (a.ndim != len(shape) or
                                  any(s not in (-1, g) for s, g in zip(shape[1:], a.shape[1:]))):
            raise InputError(f"{source}: array {expected!r} has shape {a.shape}, "
                             f"model expects (N, {', '.join(map(str, shape[1:]))})")
        if a.dtype != want:
            raise InputError(f"{source}: array {expected!r} has dtype {a.dtype}, model expects {want}")
        if a.shape[0] == 0:
            raise InputError(f"{source}: array {expected!r} is empty")
        if not np.isfinite(a).all():
            raise InputError(f"{source}: array {expected!r} contains NaN or Inf")


def _timed(fn, n: int, out: list) -> float:
    pc = time.perf_counter_ns
    t_block = pc()
    for _ in range(n):
        t0 = pc()
        fn()
        out.append((pc() - t0) / 1e6)
    return (pc() - t_block) / 1e9


def measure_latency(backend, feed: dict[str, np.ndarray], cfg: dict) -> dict:
    """Warm-up until both ``warmup_runs`` and ``warmup_s``; then blocks of
    ``block`` harness runs (``backend.run``), each followed by a block of bare
    engine calls (``backend.bare``) when asked, until the harness runs reach
    both ``min_runs`` and ``min_s`` (or ``max_s`` / ``max_runs``, or for a slow
    engine both ``slow_runs`` and ``slow_s``)."""
    run = lambda: backend.run(feed)  # noqa: E731
    warm: list[float] = []
    t0 = time.perf_counter()
    # a slow engine (tens of ms a run) is done warming after 2 runs and ``slow_s``, timing after
    # ``slow_runs`` runs and ``slow_s``: 50 runs of 64 ms (tflite-runtime's int8-dynamic at 2 threads) would
    # cost 3 s a repeat for a p50 that 16 runs give as well
    slow_runs, slow_s = cfg.get("slow_runs"), cfg.get("slow_s")
    while (len(warm) < cfg.get("warmup_runs", 10) or time.perf_counter() - t0 < cfg.get("warmup_s", 0.3)):
        _timed(run, 1, warm)
        elapsed = time.perf_counter() - t0
        if elapsed > cfg.get("max_s", 60.0) or (slow_s and len(warm) >= 2 and elapsed >= slow_s):
            break
    bare_fn = backend.bare(feed) if cfg.get("bare", True) and hasattr(backend, "bare") else None
    if bare_fn is not None:
        _timed(bare_fn, max(3, cfg.get("warmup_runs", 10) // 2), [])
    block = max(1, int(cfg.get("block", 20)))
    times: list[float] = []
    bare: list[float] = []
    spent = bare_spent = 0.0
    min_runs, min_s = cfg.get("min_runs", 50), cfg.get("min_s", 1.0)
    max_s, max_runs = cfg.get("max_s", 60.0), cfg.get("max_runs", 200_000)
    def enough() -> bool:
        return ((len(times) >= min_runs and spent >= min_s) or spent >= max_s or len(times) >= max_runs
                or bool(slow_runs and slow_s and len(times) >= slow_runs and spent >= slow_s))

    while not enough():
        spent += _timed(run, block, times)
        if bare_fn is not None:
            bare_spent += _timed(bare_fn, block, bare)
    res = latency_stats(times)
    res["times_ms"] = times
    res["warmup_runs"] = len(warm)
    res["timed_s"] = spent
    if bare_fn is not None:
        b = latency_stats(bare)
        b["loop_mean_ms"] = bare_spent * 1e3 / max(1, len(bare))
        res["bare"] = b
        res["overhead_pct"] = 100.0 * (res["p50_ms"] - b["p50_ms"]) / b["p50_ms"] if b["p50_ms"] else None
    return res


def run_batch(backend, names: NameMap, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    n = len(next(iter(arrays.values())))
    outs: dict[str, list] = {}
    for i in range(n):
        sample = {k: v[i:i + 1] for k, v in arrays.items()}
        for k, v in names.back(backend.run(names.feed(sample))).items():
            outs.setdefault(k, []).append(np.asarray(v))
    return {k: np.concatenate(v, axis=0) for k, v in outs.items()}


def limit_memory(mb: float | None) -> None:
    """Cap this process's data segment at ``mb`` MiB (None / 0: no cap)."""
    if mb:
        limit = int(mb * 2**20)
        _soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
        if hard != resource.RLIM_INFINITY:
            limit = min(limit, hard)
        resource.setrlimit(resource.RLIMIT_DATA, (limit, hard))


def engine_error(e: BaseException) -> dict:
    """The exception's type and source location, without line numbers (a rebuilt engine moves lines):
    ``{"type": "cv2.error", "where": "convolution_layer.cpp in getMemoryShapes"}`` for an OpenCV error (the
    C++ file and function it carries), else the innermost frame outside the standard library. An engine
    error a backend re-raised as ``unsupported: ...`` is described by its cause."""
    cause = e.__cause__ if e.__cause__ is not None else e
    kind = type(cause).__name__
    module = type(cause).__module__
    if module not in ("builtins", "__main__"):
        kind = f"{module.split('.')[0]}.{kind}"
    if getattr(cause, "file", None) and getattr(cause, "func", None):      # cv2.error carries its C++ location
        return {"type": kind, "where": f"{os.path.basename(str(cause.file))} in {cause.func}"}
    import sysconfig
    stdlib = sysconfig.get_paths()["stdlib"]
    frames = traceback.extract_tb(cause.__traceback__) or traceback.extract_tb(e.__traceback__)
    own = [f for f in frames if not f.filename.startswith(stdlib)] or frames
    where = f"{os.path.basename(own[-1].filename)} in {own[-1].name}" if own else "?"
    return {"type": kind, "where": where}


def execute(job: dict) -> dict:
    res: dict = {"status": "ok", "reason": "", "pid": os.getpid()}
    limit_memory(job.get("mem_limit_mb"))
    try:
        backend = _load_backend(job)
        res["version"] = backend.version()
        if callable(getattr(backend, "worker_setup", None)):
            res["setup"] = backend.worker_setup()    # process-wide settings before the engine loads a file
    except Exception as e:
        return {**res, "status": "failed", "reason": f"backend unusable: {type(e).__name__}: {e}"}
    artifact = job["artifact"]
    threads = int(job.get("threads", 1))
    t0 = time.perf_counter()
    try:
        backend.load(artifact, threads)
    except Exception as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        out = {**res, "status": "failed", "reason": f"{artifact}: cannot load: {type(e).__name__}: {msg}"[:500],
               "error": engine_error(e)}
        if msg.startswith("unsupported:"):
            out["unsupported"] = msg[:500]   # the engine says it cannot run this graph (not a fault)
        return out
    res["load_ms"] = (time.perf_counter() - t0) * 1e3
    res["rss_after_load_mb"] = peak_rss_mb()
    if job.get("adapter"):
        from harness.backends.adapters import AdaptedBackend
        backend = AdaptedBackend(backend, job["adapter"])
    try:
        names = NameMap(backend, job.get("inputs"), job.get("outputs"))
        res["io_mapping"] = names.how
        lat = job.get("latency")
        if lat:
            with np.load(lat["feed"]) as z:
                sample = {k: z[k][:1] for k in z.files}
            check_arrays(sample, names, lat["feed"])
            res["latency"] = measure_latency(backend, names.feed(sample), lat)
            if job.get("op_profile") and callable(getattr(backend, "op_profile", None)):
                try:
                    res["op_profile"] = backend.op_profile(names.feed(sample))
                except Exception as e:  # a profile that cannot be taken (e.g. a prefix XNNPACK refuses) is no failed row
                    res["op_profile"] = {"error": f"{type(e).__name__}: {str(e).strip()[:200]}"}
            res["peak_rss_mb"] = peak_rss_mb()      # before the accuracy sets below load their arrays
        for src, dst in job.get("run") or []:
            with np.load(src) as z:
                arrays = {k: z[k] for k in z.files}
            check_arrays(arrays, names, src)
            with atomic_open(dst) as f:
                np.savez(f, **run_batch(backend, names, arrays))
        prof = backend.profile()
        if prof:
            res["profile"] = prof
    except InputError as e:
        return {**res, "status": "failed", "reason": f"bad input: {e}"}
    except MemoryError as e:
        return {**res, "status": "failed",
                "reason": f"out of memory (limit {job.get('mem_limit_mb')} MB): MemoryError: {e}"[:400]}
    except Exception as e:
        tb = traceback.format_exc(limit=3).strip().splitlines()[-1]
        return {**res, "status": "failed", "reason": f"{type(e).__name__}: {e}"[:400], "traceback": tb,
                "error": engine_error(e)}
    res.setdefault("peak_rss_mb", peak_rss_mb())
    return res


def die_with_parent() -> None:
    """Linux: SIGKILL this worker when the harness process dies (a kill -9 of a nightly must not
    leave a hanging engine behind); a no-op elsewhere."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, 9)                    # PR_SET_PDEATHSIG, SIGKILL
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:                   # the parent died before prctl took effect
        os._exit(1)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    die_with_parent()
    job = json.loads(Path(argv[0]).read_text() if argv else sys.stdin.read())
    res = execute(job)
    text = json.dumps(res, default=json_default_str)
    if job.get("result"):
        atomic_write(job["result"], text)
    else:
        print(text)
    return 0 if res["status"] == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
