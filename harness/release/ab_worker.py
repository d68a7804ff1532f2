"""The release A/B's worker: two files on one backend in one process, timed invoke by invoke, alternating.

    python -m harness.release.ab_worker JOB.json

Job keys (``harness.release.ab`` writes them): ``backend``, ``module``, ``sys_path`` (as a bench worker's),
``files``: ``[{"side", "artifact", "inputs", "outputs", "adapter"}, ...]`` in load order (the parent swaps the
order from worker to worker), ``threads``, ``feed`` (an npz whose first sample every invoke feeds), ``warmup_s``,
``min_pairs``, ``min_s``, ``max_s``, ``result`` (where the result JSON goes).

After loading both files and warming both up (alternating), pair i times one invoke of each side back to back,
in the order A B for even i and B A for odd i (ABBA: neither side always runs second, after the other's cache
traffic), until ``min_pairs`` pairs and ``min_s`` seconds, or ``max_s``. Each invoke is the engine call alone
(the backend's ``bare`` call where it has one, else its ``run``). The result: ``{"status", "reason", "version",
"times_ms": {side: [per pair]}, "load_ms": {side}, "call": "bare"|"run", "pairs", "timed_s"}``.
"""
from __future__ import annotations

import json
import sys
import time
import traceback
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import numpy as np  # noqa: E402

from harness.workers.worker import NameMap, _load_backend, check_arrays, die_with_parent  # noqa: E402
from models.atomic import atomic_write  # noqa: E402


def _open(job: dict, f: dict, threads: int):
    """(backend, its feed, load ms) of one side's file."""
    backend = _load_backend(job)
    t0 = time.perf_counter()
    backend.load(f["artifact"], threads)
    load_ms = (time.perf_counter() - t0) * 1e3
    if f.get("adapter"):
        from harness.backends.adapters import AdaptedBackend
        backend = AdaptedBackend(backend, f["adapter"])
    names = NameMap(backend, f.get("inputs"), f.get("outputs"))
    with np.load(job["feed"]) as z:
        sample = {k: z[k][:1] for k in z.files}
    check_arrays(sample, names, job["feed"])
    return backend, names.feed(sample), load_ms


def _calls(opened: dict) -> tuple[dict, str]:
    """One call per side, of one kind for both: the engine call alone where both backends have one (a bare
    call beside a harness run would bias the ratio), else the harness run."""
    bare = {s: b.bare(feed) if callable(getattr(b, "bare", None)) else None for s, (b, feed) in opened.items()}
    if all(fn is not None for fn in bare.values()):
        return bare, "bare"
    return {s: (lambda b=b, feed=feed: b.run(feed)) for s, (b, feed) in opened.items()}, "run"


def alternate(calls: dict, cfg: dict) -> tuple[dict, float]:
    """Per-pair times (ms) of the two sides' ``calls`` ({"A": fn, "B": fn}), ABBA order, after a warm-up."""
    pc = time.perf_counter_ns
    t0 = time.perf_counter()
    n = 0
    while n < 4 or time.perf_counter() - t0 < cfg.get("warmup_s", 0.2):
        for side in ("A", "B"):
            calls[side]()
        n += 1
    times: dict[str, list[float]] = {"A": [], "B": []}
    order = (("A", "B"), ("B", "A"))
    spent, start = 0.0, time.perf_counter()
    min_pairs, min_s, max_s = int(cfg.get("min_pairs", 100)), cfg.get("min_s", 0.5), cfg.get("max_s", 10.0)
    i = 0
    while (i < min_pairs or spent < min_s) and spent < max_s:
        for side in order[i % 2]:
            fn = calls[side]
            t = pc()
            fn()
            times[side].append((pc() - t) / 1e6)
        i += 1
        spent = time.perf_counter() - start
    return times, spent


def run_ab_job(job: dict) -> dict:
    res: dict = {"status": "ok", "reason": ""}
    try:
        opened, load_ms = {}, {}
        for f in job["files"]:
            backend, feed, load_ms[f["side"]] = _open(job, f, int(job.get("threads", 1)))
            opened[f["side"]] = (backend, feed)
        calls, kind = _calls(opened)
        times, spent = alternate(calls, job)
        res.update(version=next(iter(opened.values()))[0].version(), times_ms=times, load_ms=load_ms, call=kind,
                   pairs=len(times["A"]), timed_s=spent)
    except Exception as e:  # an engine that cannot load or run a file: a failed A/B row, not a crash
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        res.update(status="failed", reason=f"{type(e).__name__}: {msg}"[:400],
                   traceback=traceback.format_exc(limit=3).strip().splitlines()[-1])
    return res


if __name__ == "__main__":
    die_with_parent()
    job_ = json.loads(Path(sys.argv[1]).read_text())
    atomic_write(job_["result"], json.dumps(run_ab_job(job_)))
    sys.exit(0)
