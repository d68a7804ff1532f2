"""Instructions per invoke under valgrind: a cost count that the machine's load cannot move.

``valgrind --tool=cachegrind --cache-sim=no`` counts the guest instructions (``Ir``) a process executes. A child
process (this module run as ``python -m harness.timing.instructions BACKEND FILE N``) loads one file on the
harness's own backend at 1 thread (LiteRT with XNNPACK for TFLite files, ONNX Runtime's CPU provider for ONNX
files), sets inputs drawn from a fixed seed and calls the bare engine invoke N times. Two such runs, of ``N1`` and
``N2`` invokes, go side by side; the process start (interpreter, imports, loading, the first invoke's one-time
work) is the same in both and cancels: per invoke = (Ir(N2) - Ir(N1)) / (N2 - N1). The child's environment is
pinned so the start is the same instruction for instruction: ``PYTHONHASHSEED=0``, and numpy's OpenBLAS and
OpenMP at one thread (OpenBLAS's idle pool thread otherwise spins a varying few million instructions).

ONNX Runtime's start is not the same instruction for instruction (two starts of one file differ by ~1 M, some
10 % of an invoke of a small model): its invokes are counted between marks instead (``MARKED``). The child
runs under callgrind with collection off, makes ``WARMUP`` uncounted invokes (the one-time work), then switches
collection on for its N invokes and off again (``count_toggle`` of ``count_marks.c``, built on first use):
per invoke = Ir / N, one run, nothing of the start in it. Three such counts of the blendshape fp32 file agreed
to 840 instructions in 42 M.

Valgrind shows programs an AVX2 CPU (no AVX-512, no AMX) on any x86-64 host with AVX2: the runtimes pick their
AVX2/FMA3 kernels under it whatever the host has, so counts compare across machines of that level
(``valgrind_isa``). Each count also records the ISA tags of the kernels it counted (``kernel_isa``, read from the
XNNPACK / MLAS function names that carry most of the instructions, e.g. ``fma3 avx``) and its heaviest functions
per invoke (``kernels``), the per-kernel breakdown a finding shows. Storing and comparing counts is
``harness.history.counts``; docs/regression.md has the method and its rules.

Standard library only at import time (the child imports numpy and the runtime itself).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

N1, N2 = 1, 7          # invokes of the two runs (docs/regression.md: the rule that chose them and its figures)
MARKED = ("onnxruntime",)   # backends whose invokes are counted between marks (module docstring), not by two runs
MARKED_TAG = " callgrind-marked"   # on a count's "valgrind" field: counts of the two methods are not compared
WARMUP = 2             # uncounted invokes before the marked ones (allocation plan, weight packing)
MARKS_SOURCE = Path(__file__).with_name("count_marks.c")
COUNTED = {"tflite": "litert", "onnx": "onnxruntime"}    # file format -> the backend its instructions are counted on
TIMEOUT_S = 1800.0     # one valgrind run; a loaded 2-core machine runs ~5 M guest instructions per second
TOP_KERNELS = 15       # functions kept per count (the per-kernel breakdown)
KERNEL_SHARE = 0.01    # a function with at least this share of an invoke's instructions names its ISA
SEED = 0
_ISA_TAG = re.compile(r"(avx512(?:f|skx|vnni|bw|amx)?|avxvnni|avx2|avx|fma3|f16c|sse41|sse4_1|ssse3|sse2|sse|neon|amx)",
                      re.IGNORECASE)


class ValgrindUnavailable(RuntimeError):
    """No valgrind on this machine (``apt-get install valgrind``)."""


def valgrind_version() -> str | None:
    exe = shutil.which("valgrind")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return out.removeprefix("valgrind-") or None


def valgrind_isa(cpuinfo: str | None = None) -> str:
    """The vector ISA level valgrind shows programs on this host: ``avx2`` where the host has AVX2 (valgrind
    3.19 emulates up to AVX2, never AVX-512), else ``avx`` or ``sse2``. ``cpuinfo``: /proc/cpuinfo's text."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    flags = next((set(v.split()) for k, _, v in (ln.partition(":") for ln in cpuinfo.splitlines())
                  if k.strip() in ("flags", "Features")), set())
    if "avx2" in flags:
        return "avx2"
    return "avx" if "avx" in flags else "sse2" if "sse2" in flags else (sorted(flags)[0] if flags else "unknown")


def parse_counts(text: str) -> tuple[int, dict[str, int]]:
    """(total Ir, {function: self Ir}) of a ``cachegrind.out`` file (``--cache-sim=no``: one event, Ir) or a
    ``callgrind.out`` file written with ``--compress-strings=no --compress-pos=no``. Functions of one name in
    several source files are summed; in callgrind's output the cost line after a ``calls=`` line is the callee's
    inclusive cost, not the caller's own, and is skipped (cachegrind writes no ``calls=``)."""
    total, by_fn, fn, skip = None, Counter(), "???", False
    for line in text.splitlines():
        if line.startswith("fn="):
            fn = line[3:].strip()
        elif line.startswith("calls="):
            skip = True
        elif line[:1].isdigit():
            parts = line.split()
            if not skip and len(parts) >= 2:
                by_fn[fn] += int(parts[1])
            skip = False
        elif line.startswith("summary:"):
            total = int(line.split()[1])
    if total is None:
        raise ValueError("no 'summary:' line: not a complete cachegrind or callgrind output")
    return total, dict(by_fn)


def kernel_isa(per_fn: dict[str, float], share: float = KERNEL_SHARE) -> str:
    """The ISA tags in the names of the functions with at least ``share`` of the instructions (``fma3 avx``)."""
    total = sum(v for v in per_fn.values() if v > 0) or 1.0
    tags = {m.lower().replace("sse4_1", "sse41") for fn, v in per_fn.items() if v >= share * total
            for m in _ISA_TAG.findall(fn)}
    return " ".join(sorted(tags)) or "none named"


def child_env() -> dict[str, str]:
    """The child's environment: the parent's with the start pinned (module docstring)."""
    env = dict(os.environ)
    env.update(PYTHONHASHSEED="0", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONDONTWRITEBYTECODE="1", TF_CPP_MIN_LOG_LEVEL="3")
    repo = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def marks_library(cache: Path | None = None) -> Path:
    """The built ``count_marks.c`` (``ValgrindUnavailable`` when no C compiler or no valgrind header)."""
    cache = cache or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "blendbench"
    lib = cache / "libcount_marks.so"
    if lib.is_file() and lib.stat().st_mtime >= MARKS_SOURCE.stat().st_mtime:
        return lib
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        raise ValgrindUnavailable("no C compiler to build the count marks (apt-get install gcc)")
    cache.mkdir(parents=True, exist_ok=True)
    tmp = lib.with_name(f"{lib.name}.{os.getpid()}")
    r = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(tmp), str(MARKS_SOURCE)], capture_output=True,
                       text=True, timeout=120)
    if r.returncode != 0:
        raise ValgrindUnavailable(f"cannot build the count marks ({(r.stderr.strip().splitlines() or ['?'])[-1]}; "
                                  "valgrind's header valgrind/callgrind.h comes with apt's valgrind)")
    os.replace(tmp, lib)
    return lib


def valgrind_cmd(backend: str, path: Path, n: int, out_file: Path) -> list[str]:
    """The command of one counted run (the real interpreter, not a shim: valgrind follows no exec). Both runs'
    commands have the same length (N zero-padded, ``out_file`` names of one length): the arguments sit on the
    initial stack, and a shift of its alignment changes how many instructions the start's copies take.
    Address-space randomization off (``setarch -R``) where setarch exists, for the same reason."""
    tool = (["--tool=callgrind", "--collect-atstart=no", "--compress-strings=no", "--compress-pos=no",
             f"--callgrind-out-file={out_file}"] if backend in MARKED else
            ["--tool=cachegrind", "--cache-sim=no", "--branch-sim=no", f"--cachegrind-out-file={out_file}"])
    cmd = ["valgrind", *tool, sys.executable, "-m", "harness.timing.instructions", backend, str(path), f"{n:06d}"]
    setarch = shutil.which("setarch")
    return [setarch, "-R", *cmd] if setarch else cmd


def run_counted(backend: str, path: Path, ns: tuple[int, ...], timeout_s: float = TIMEOUT_S) -> list[dict]:
    """Per n in ``ns``, ``{"n", "ir", "by_fn"}``: the runs go side by side, one process each."""
    if valgrind_version() is None:
        raise ValgrindUnavailable("valgrind not installed (apt-get install valgrind)")
    env = child_env()
    if backend in MARKED:
        env["BLENDBENCH_COUNT_MARKS"] = str(marks_library())
    with tempfile.TemporaryDirectory(prefix="blendbench-cg-") as tmp:
        procs = []
        for n in ns:
            out = Path(tmp) / f"cg.{len(procs)}.out"
            log = open(Path(tmp) / f"cg.{len(procs)}.log", "w+")
            cmd = valgrind_cmd(backend, path.resolve(), n, out)
            procs.append((n, out, log, subprocess.Popen(cmd, env=env, stdout=log,
                                                        stderr=subprocess.STDOUT, cwd=tmp)))
        deadline, res = time.monotonic() + timeout_s, []
        try:
            for n, out, log, p in procs:
                try:
                    rc = p.wait(timeout=max(1.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    raise RuntimeError(f"{path.name} on {backend}: valgrind run of {n} invoke(s) over "
                                       f"{timeout_s:g} s") from None
                log.seek(0)
                tail = [ln for ln in log.read().splitlines() if not ln.startswith("==")][-3:]
                if rc != 0 or not out.is_file():
                    raise RuntimeError(f"{path.name} on {backend}: the counted run of {n} invoke(s) exited {rc}: "
                                       + (" | ".join(tail) or "no output"))
                total, by_fn = parse_counts(out.read_text(errors="replace"))
                res.append({"n": n, "ir": total, "by_fn": by_fn})
        finally:
            for _n, _out, log, p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
                log.close()
    return res


def runtime_version(backend: str) -> str:
    import importlib.metadata
    dist = {"litert": "ai-edge-litert", "onnxruntime": "onnxruntime"}[backend]
    return importlib.metadata.version(dist)


def count_file(path: str | Path, backend: str, n1: int = N1, n2: int = N2,
               timeout_s: float = TIMEOUT_S) -> dict:
    """Instructions per invoke of one file on ``backend`` at 1 thread (module docstring): ``{"backend",
    "threads", "n1", "n2", "ir_n1", "ir_n2", "ir_per_invoke", "kernels": [[function, Ir per invoke]],
    "kernel_isa", "valgrind_isa", "valgrind", "runtime_version", "seconds"}``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: model file not found")
    if not 0 < n1 < n2:
        raise ValueError(f"need 0 < n1 < n2 invokes, got {n1}, {n2}")
    t0 = time.perf_counter()
    k = n2 - n1
    if backend in MARKED:       # one run: only invokes n1 + 1 .. n2 are counted (module docstring)
        (b,) = run_counted(backend, path, (k,), timeout_s)
        a = {"ir": 0, "by_fn": {}}
    else:
        a, b = run_counted(backend, path, (n1, n2), timeout_s)
    per_fn = {fn: (b["by_fn"].get(fn, 0) - a["by_fn"].get(fn, 0)) / k for fn in set(a["by_fn"]) | set(b["by_fn"])}
    top = sorted(((fn, v) for fn, v in per_fn.items() if v > 0), key=lambda kv: -kv[1])[:TOP_KERNELS]
    return {"backend": backend, "threads": 1, "n1": n1, "n2": n2, "ir_n1": a["ir"], "ir_n2": b["ir"],
            "ir_per_invoke": (b["ir"] - a["ir"]) / k, "kernels": [[fn, round(v, 1)] for fn, v in top],
            "kernel_isa": kernel_isa(per_fn), "valgrind_isa": valgrind_isa(),
            "valgrind": f"{valgrind_version()}{MARKED_TAG if backend in MARKED else ''}",
            "runtime_version": runtime_version(backend), "seconds": round(time.perf_counter() - t0, 1)}


def counted_backend(variant: dict) -> str | None:
    """The backend a manifest variant's instructions are counted on (None: not counted, e.g. torch)."""
    return COUNTED.get(variant.get("format"))


def _no_spinning(b, path: Path) -> None:
    """ONNX Runtime's session again with its thread pools' spin-waits off: a spinning wait runs as many
    instructions as the scheduler lets it, so two counts of the same start differ. The graph and kernels are the
    bench's (same options otherwise)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    b._sess = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def _counted_child(argv: list[str]) -> int:
    """The counted process: load the file at 1 thread, fixed inputs, N bare invokes."""
    import ctypes
    import gc

    import numpy as np

    from harness.backends import BACKENDS

    backend, path, n = argv[0], argv[1], int(argv[2])
    b = BACKENDS[backend]()
    b.load(Path(path), 1)
    if backend == "onnxruntime":
        _no_spinning(b, Path(path))
    rng = np.random.default_rng(SEED)
    inputs = {}
    for name, shape, dtype in b.input_meta():
        shape = [d if d > 0 else 1 for d in shape]
        dt = np.dtype(dtype)
        inputs[name] = (rng.standard_normal(shape).astype(dt) if dt.kind == "f" else np.zeros(shape, dtype=dt))
    invoke = b.bare(inputs)
    marks = os.environ.get("BLENDBENCH_COUNT_MARKS")
    toggle = ctypes.CDLL(marks).count_toggle if marks else None
    for _ in range(WARMUP if marks else 0):
        invoke()
    gc.collect()
    gc.disable()            # a collection would fall on some invokes and not others
    if toggle:
        toggle()
    for _ in range(n):
        invoke()
    if toggle:
        toggle()
    return 0


if __name__ == "__main__":
    sys.exit(_counted_child(sys.argv[1:]))
