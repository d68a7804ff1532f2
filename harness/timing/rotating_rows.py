"""Rows that rotate: the bench rows of backends that emulate a device on this CPU.

An emulated device costs seconds a row where a CPU runtime costs a fraction of one. The emulated devices are
OpenCL on PoCL (both engines), LiteRT's GPU delegate on Mesa's llvmpipe, and LiteRT's aarch64 kernels under
qemu-user. Their figures are accuracy: the device computes the same function. Their times are no device's
latency. On this machine their rows took 200 s of a 235-s quick nightly's bench. Such a backend declares
``rotation_every = N``, and a nightly plans its rows thus:

* one thread count, the run's first: the thread count is a CPU runtime's setting, not a setting of the device;
* in a nightly (``full_slot`` set), of the backend's files sorted by name, the i-th runs tonight when
  ``i % N == full_slot % N``. So every file is measured on the device once in N nights, and a plain
  ``blendbench bench`` runs every file;
* a new build of a file also runs tonight, whatever its slot: the backend measured a file of that name here
  before (``SEEN`` beside the manifest) and its sha256 was another one. A file the backend never measured here
  waits for its slot: a fresh machine's first night, or the night after it, is not a night of every file;
* a worker of a file the backend has not run here yet may take the backend's ``cold_timeout`` (tinygrad's first
  ONNX import, compile and JIT capture of a file: over a minute on PoCL): a first compile is not a timed job;
* a CPU runtime whose rows at a second thread count cost minutes and tell little (tflite-runtime 2.14 at 2
  threads spin-waits for its second thread: 113 s for 15 rows here) declares ``threads_every = K``: at its
  first thread count every file runs every night; at the others, each file once in K nightlies by the same slot;
* a file that does not run tonight is a ``skipped`` row whose reason starts with ``rotated:``. The reason says
  when the file last ran on the device and with which status. So the coverage line counts it as planned and
  not measured, and the gate never reads it as passed.

``SEEN`` is ``{backend: {file name: {"sha256", "when": unix seconds, "status": the row's status}}}``, written
after the bench. Pure but for :func:`load_seen` / :func:`record_seen`.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

SEEN = "rotating_rows.json"


def every(cls) -> int | None:
    """The backend's rotation cycle in nights, or None for a backend whose rows all run every night."""
    n = getattr(cls, "rotation_every", None)
    return int(n) if n else None


def load_seen(artifact_dir) -> dict:
    try:
        seen = json.loads((Path(artifact_dir) / SEEN).read_text())
    except (OSError, ValueError):
        return {}
    return seen if isinstance(seen, dict) else {}


def tonight(run, cls) -> list[str]:
    """The names of the files a rotating backend runs in this bench: all of them outside a nightly's rotation."""
    files = sorted((v for v in run.variants if v.format in cls.formats), key=lambda v: v.name)
    n = every(cls)
    if n is None or run.full_slot is None:
        return [v.name for v in files]
    seen = _seen(run, cls.name)
    return [v.name for i, v in enumerate(files) if i % n == run.full_slot % n or _rebuilt(seen.get(v.name), v)]


def _seen(run, backend: str) -> dict:
    return (getattr(run, "seen", None) or {}).get(backend) or {}


def _rebuilt(entry, v) -> bool:
    return isinstance(entry, dict) and bool(v.sha256) and entry.get("sha256") != v.sha256


def _this_build(run, backend: str, v) -> dict | None:
    """The backend's ``SEEN`` entry of this very file (same name and sha256), or None."""
    entry = _seen(run, backend).get(v.name)
    return entry if isinstance(entry, dict) and v.sha256 and entry.get("sha256") == v.sha256 else None


def last_run(run, v, cls) -> dict | None:
    """A rotating backend's last run of this very file here ({"sha256", "when", "status"}), or None."""
    return _this_build(run, cls.name, v) if every(cls) is not None else None


def timeout_for(run, v, backend) -> float:
    """A worker's timeout: the run's, or the backend's ``cold_timeout`` for a file it has not run here yet."""
    cold = getattr(backend, "cold_timeout", None)
    if not cold or _this_build(run, backend.name, v) is not None:
        return run.timeout
    return max(run.timeout, float(cold))


def planned(run, v, cls, threads: int) -> bool | str:
    """True: the row (variant, backend class, threads) runs in this run. False: it is no row at all (another
    thread count of a rotating backend). A string: the reason of its ``skipped`` row, rotated out tonight."""
    n = every(cls)
    if n is None:
        return _threads_plan(run, v, cls, threads)
    if threads != run.threads[0]:
        return False
    if v.format not in cls.formats or v.name in tonight(run, cls):
        return True
    why = f"rotated: {cls.name} measures each file once in {n} nightlies (harness.timing.rotating_rows)"
    last = _seen(run, cls.name).get(v.name)
    if not isinstance(last, dict):
        return f"{why}; not yet measured on this machine"
    when = time.strftime("%Y-%m-%d", time.gmtime(float(last.get("when", 0))))
    return f"{why}; this file last ran on it {when} ({last.get('status')})"


def _threads_plan(run, v, cls, threads: int) -> bool | str:
    """A CPU runtime's rows at another thread count than the first, for a backend with ``threads_every = K``:
    each file once in K nightlies (a third of them a night for K = 3), its first thread count every night."""
    k = getattr(cls, "threads_every", None)
    if not k or threads == run.threads[0] or run.full_slot is None or v.format not in cls.formats:
        return True
    names = sorted(x.name for x in run.variants if x.format in cls.formats)
    if names.index(v.name) % int(k) == run.full_slot % int(k):
        return True
    return (f"rotated: {cls.name} at {threads} threads measures each file once in {k} nightlies "
            f"(harness.timing.rotating_rows); at {run.threads[0]} thread(s) every night")


def rotation_record(run) -> dict:
    """What the rotating backends ran tonight, for the bench result: {backend: {every, slot, files, tonight}}."""
    out = {}
    for cls in run.selected:
        if every(cls) is not None:
            files = [v.name for v in run.variants if v.format in cls.formats]
            out[cls.name] = {"every": every(cls) if run.full_slot is not None else None,
                             "slot": run.full_slot, "files": len(files), "tonight": tonight(run, cls),
                             "cpu": getattr(run.instances.get(cls), "cpu", None)}
    return out


def record_seen(run, now: float | None = None) -> None:
    """Note in ``SEEN`` the rows of each rotating (or cold-compiling) backend that ran tonight, after the bench."""
    now = time.time() if now is None else now
    seen = load_seen(run.artifact_dir)
    changed = False
    for job in run.jobs:
        tracked = every(job.b) is not None or getattr(job.b, "cold_timeout", None)
        timed_out = str(job.row.get("reason") or "").startswith("timeout")     # its compile may not be kept
        if not tracked or not job.v.sha256 or job.row["status"] == "skipped" or timed_out:
            continue
        seen.setdefault(job.b.name, {})[job.v.name] = {"sha256": job.v.sha256, "when": now,
                                                       "status": job.row["status"]}
        changed = True
    if changed:
        from models.atomic import atomic_write
        atomic_write(Path(run.artifact_dir) / SEEN, json.dumps(seen, indent=1, sort_keys=True))
