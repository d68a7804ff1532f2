"""A warm parent for workers: imports an engine once, then forks a fresh child per job.

    python -m harness.workers.worker_server MODULE [MODULE ...]      (jobs as JSON lines on stdin)

A nightly starts ~500 workers; each spent 0.4-1.6 s starting Python and importing numpy and its engine
(onnxruntime 0.34 s, LiteRT 0.24 s, torch 1.5 s) before loading its file. The harness
(``harness.workers.runner``) keeps one of these per (interpreter, backend, thread count); it imports the given
modules (the engine's Python package, nothing loaded, no thread started) and, for each request
``{"job": JOB.json, "stderr": FILE}``, forks a child that runs ``harness.workers.worker`` on that job exactly as
a spawned worker would (own process group, stderr to FILE, its own memory cap, killed with its parent),
writes ``{"pid": child}`` at once and ``{"pid": child, "rc": exit code or -signal}`` when it ends. Every
job still has a process of its own: no engine state outlives a job. Standard library only besides the
worker's own imports (it runs in the tflite-runtime venv too).
"""
from __future__ import annotations

import importlib
import json
import os
import sys
import traceback


def _send(msg: dict) -> None:
    sys.stdout.write(json.dumps(msg) + "\n")
    sys.stdout.flush()


def _child(req: dict) -> None:
    code = 1
    try:
        os.setsid()
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        err = os.open(req["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(err, 1)
        os.dup2(err, 2)
        from harness.workers import worker
        code = worker.main([req["job"]])
    except BaseException:      # anything at all: the child must never return into the server's loop
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def serve(preload: list[str]) -> int:
    from harness.workers import worker
    worker.die_with_parent()
    for name in preload:
        try:
            importlib.import_module(name)
        except Exception:       # the job's own import reports it, with the worker's wording
            pass
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(req)
        _send({"pid": pid})
        _, status = os.waitpid(pid, 0)
        _send({"pid": pid, "rc": os.waitstatus_to_exitcode(status)})
    return 0


if __name__ == "__main__":
    sys.exit(serve(sys.argv[1:]))
