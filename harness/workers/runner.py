"""Parent side of the worker: spawn, time out, survive crashes.

:func:`run_worker` runs one job (see ``harness.workers.worker``) in a fresh process of
the backend's interpreter (``backend.python`` or this one), in its own process
group, with a timeout. It always returns a result dict: the worker's own, or
``status="failed"`` with ``"timeout after Ns"`` / ``"crashed: signal SIGSEGV …"``
/ the exit code and the tail of stderr. The 1-minute load average is recorded
before and after.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from harness.workers import warm_pool
from harness.backends import backend_ref

REPO_ROOT = Path(__file__).resolve().parents[2]
# RLIMIT_DATA of every worker: far above what any engine here needs, far below a runaway's appetite
DEFAULT_MEM_LIMIT_MB = int(os.environ.get("BLENDBENCH_WORKER_MEM_MB", "8192"))
# backends with ``warm_imports`` fork their workers from a warm parent (harness.workers.worker_server);
# BLENDBENCH_COLD_WORKERS=1 spawns a fresh interpreter per job for every backend
WARM = os.environ.get("BLENDBENCH_COLD_WORKERS", "") not in ("1", "true", "yes")


def _tail(path: Path, n: int = 6) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return " | ".join(lines[-n:])[-800:]


def _sys_path_for(cls: type) -> list[str]:
    """Folders a worker needs to import ``cls`` besides the repo root."""
    mod = sys.modules.get(cls.__module__)
    f = getattr(mod, "__file__", None)
    if not f:
        return []
    folder = Path(f).resolve().parent
    if folder == REPO_ROOT or REPO_ROOT in folder.parents:
        top = cls.__module__.split(".")[0]
        return [] if (REPO_ROOT / top).exists() else [str(folder)]
    depth = cls.__module__.count(".")
    return [str(folder.parents[depth - 1] if depth else folder)]


def _spawn(python: str, env: dict, job_path: Path, stderr_path: Path, timeout: float) -> int | None:
    """A fresh interpreter for the job: its exit code, None on timeout (killed)."""
    with open(stderr_path, "wb") as err:
        proc = subprocess.Popen([python, "-m", "harness.workers.worker", str(job_path)], cwd=REPO_ROOT, env=env,
                                stdin=subprocess.DEVNULL, stdout=err, stderr=err, start_new_session=True)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return None


def run_worker(backend, job: dict, timeout: float, workdir: Path | None = None) -> dict:
    """Run ``job`` for ``backend`` (an instance) in a subprocess; never raises
    for what happens inside it. The worker's memory is capped at
    ``job["mem_limit_mb"]`` (default ``DEFAULT_MEM_LIMIT_MB``; 0 = no cap); ``timeout`` is multiplied by the
    backend's ``timeout_scale`` where it has one."""
    cls = type(backend)
    # an emulated engine (litert-arm64: qemu-user, ~270x native) gets a multiple of the caller's timeout
    timeout = timeout * float(getattr(backend, "timeout_scale", 1) or 1)
    job = dict(job)
    job.setdefault("mem_limit_mb", DEFAULT_MEM_LIMIT_MB)
    job["backend"] = backend_ref(cls)
    job["module"] = cls.__module__
    job.setdefault("sys_path", _sys_path_for(cls))
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bb-worker-")
        workdir = Path(tmp.name)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    fd, job_path = tempfile.mkstemp(prefix="job-", suffix=".json", dir=workdir)
    os.close(fd)
    job_path = Path(job_path)
    result_path = job_path.with_suffix(".result.json")
    stderr_path = job_path.with_suffix(".stderr")
    job["result"] = str(result_path)
    job_path.write_text(json.dumps(job))
    python = getattr(backend, "python", None) or sys.executable
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *job["sys_path"]])
    threads = str(job.get("threads", 1))
    env.update(OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads,
               TF_CPP_MIN_LOG_LEVEL="2", PYTHONDONTWRITEBYTECODE="1")
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    warm = getattr(backend, "warm_imports", None)
    rc = warm_pool.run_forked((python, job["module"], threads, tuple(job["sys_path"])), env, tuple(warm), job_path,
                       stderr_path, timeout) if warm is not None and WARM else warm_pool.COLD
    if rc is warm_pool.COLD:
        rc = _spawn(python, env, job_path, stderr_path, timeout)
    wall = time.perf_counter() - t0
    meta = {"loadavg_before": load_before, "loadavg_after": os.getloadavg()[0], "wall_s": wall}
    try:
        if rc is None:
            res = {"status": "failed", "reason": f"timeout after {timeout:g}s", "error": {"type": "timeout", "where": ""}}
        elif result_path.is_file():
            res = json.loads(result_path.read_text())
        elif rc < 0:
            sig = signal.Signals(-rc).name if -rc in signal.Signals._value2member_map_ else str(-rc)
            tail = _tail(stderr_path)
            res = {"status": "failed", "reason": f"crashed: signal {sig}" + (f"; stderr: {tail}" if tail else ""),
                   "error": {"type": "signal", "where": sig}}
        else:
            res = {"status": "failed",
                   "reason": f"worker exited with code {rc} without a result; stderr: {_tail(stderr_path)}"}
        res.setdefault("stderr_tail", _tail(stderr_path, 3))
    finally:
        for p in (job_path, result_path, stderr_path):
            p.unlink(missing_ok=True)
        if tmp is not None:
            tmp.cleanup()
    return {**res, **meta}
