"""Warm worker parents (``harness.workers.worker_server``), one per (interpreter, backend module, threads, sys.path).

:func:`run_forked` hands a job to an idle server of its key (starting one when all are busy: validate runs two
jobs at once), waits for the child's exit with the job's timeout and kills the child's process group when
it runs over, exactly as a spawned worker is killed. It returns the child's exit code (negative: the
signal), None on timeout, or :data:`COLD` when no warm parent could take the job (it died, or would not
start): the caller then spawns a fresh interpreter, so a broken server costs speed, never a row.
"""
from __future__ import annotations

import atexit
import json
import os
import select
import signal
import subprocess
import threading
import time
from pathlib import Path

COLD = object()
REPO_ROOT = Path(__file__).resolve().parents[2]
START_S = 60.0       # a server that has not answered a request within this is given up


class _Server:
    def __init__(self, python: str, module: str, preload: tuple, env: dict):
        self.proc = subprocess.Popen([python, "-m", "harness.workers.worker_server", module, *preload], cwd=REPO_ROOT,
                                     env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, bufsize=1)
        self.buf = ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def read(self, timeout: float) -> dict | None:
        """The next message, None when ``timeout`` passes first; EOFError when the server is gone."""
        end = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        while "\n" not in self.buf:
            left = end - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 65536).decode()
                if not chunk:
                    raise EOFError("worker server exited")
                self.buf += chunk
        line, self.buf = self.buf.split("\n", 1)
        return json.loads(line)

    def close(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()


_idle: dict[tuple, list[_Server]] = {}
_lock = threading.Lock()


def _take(key: tuple, preload: tuple, env: dict) -> _Server:
    with _lock:
        pool = _idle.setdefault(key, [])
        while pool:
            srv = pool.pop()
            if srv.alive():
                return srv
    return _Server(key[0], key[1], preload, env)


def _give_back(key: tuple, srv: _Server) -> None:
    with _lock:
        _idle.setdefault(key, []).append(srv)


def run_forked(key: tuple, env: dict, preload: tuple, job_path: Path, stderr_path: Path, timeout: float):
    """Run ``job_path`` in a child of a warm server of ``key``: exit code, None (timed out), or COLD."""
    try:
        srv = _take(key, preload, env)
        srv.proc.stdin.write(json.dumps({"job": str(job_path), "stderr": str(stderr_path)}) + "\n")
        srv.proc.stdin.flush()
        started = srv.read(START_S)
    except (OSError, EOFError, ValueError):
        return COLD
    if started is None:
        srv.proc.kill()
        return COLD
    pid = started["pid"]
    try:
        done = srv.read(timeout)
        if done is None:
            os.killpg(pid, signal.SIGKILL)
            srv.read(10.0)
            _give_back(key, srv)
            return None
    except (OSError, EOFError, ValueError):
        try:
            os.killpg(pid, signal.SIGKILL)
        except OSError:
            pass
        return COLD
    _give_back(key, srv)
    return done["rc"]


@atexit.register
def shutdown() -> None:
    """Close every idle server (each exits when its stdin closes; they die with this process anyway)."""
    with _lock:
        servers = [s for pool in _idle.values() for s in pool]
        _idle.clear()
    for s in servers:
        s.close()
