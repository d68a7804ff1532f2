"""The release A/B: every current file against its counterpart in the baseline release, in the same run.

Rows: each current file whose manifest name (``<model>.<format>.<precision>``: same model and variant) is in the
release, on each A/B backend that loads its format (``AB_BACKENDS``: the shipped CPU runtimes) and was selected,
at each thread count. A file identical to its counterpart (same sha256, the same version of the row's runtime
as when the release was tagged, the same timing protocol) is not timed: its latency change can only be the
machine, and the row's verdict is ``machine``. Every other row is timed in workers of
:mod:`harness.release.ab_worker`: both files loaded in one process, invoked alternately (ABBA), many pairs;
each worker gives one log ratio (:func:`harness.history.statistic.pair_log_ratio`), the load order swapped
from worker to worker; the interval is a Student t over the workers (:func:`harness.imports.ratios.ratio_ci`,
paired, ``LEVEL``). Verdict (docs/regression.md, "Release A/B"): SLOWER when the interval lies above
1 + ``MARGIN``, FASTER below 1 / (1 + ``MARGIN``), SAME inside that band, UNKNOWN across an edge; an UNKNOWN row
gets another round of workers while ``max_rounds`` and the time budget allow, then stays UNKNOWN and says so.
Accuracy: :mod:`harness.release.ab_accuracy`.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from harness.backends import BACKENDS, backend_ref
from harness.history.statistic import pair_log_ratio
from harness.imports.ratios import LEVEL, interval_verdict, ratio_ci
from harness.timing.rows import TIMING_PROTOCOL
from harness.workers.runner import REPO_ROOT, _sys_path_for

AB_PROTOCOL = 1                 # what an A/B worker measures; bumped when that changes
MARGIN = 0.03                   # equivalence margin: a ratio inside [1/1.03, 1.03] is SAME
AB_BACKENDS = ("onnxruntime", "litert")
BACKEND_DIST = {"onnxruntime": "onnxruntime", "litert": "ai-edge-litert", "tflite-runtime": "tflite-runtime",
                "torch": "torch", "opencl-opencv": "opencv-python-headless", "opencl-tinygrad": "tinygrad"}
# the nightly's settings (docs/regression.md: chosen before the rates were measured)
NIGHTLY = {"workers": 6, "min_pairs": 100, "min_s": 0.5, "max_s": 5.0, "warmup_s": 0.2, "max_rounds": 4,
           "budget_s": 600.0, "timeout_s": 120.0}
VERDICTS = ("SLOWER", "UNKNOWN", "FASTER", "SAME", "machine", "failed")


def _entries(manifest: dict) -> dict[str, dict]:
    return {e["name"]: e for e in manifest.get("variants", [])}


def plan(current: dict, cur_dir: Path, release: dict, rel_dir: Path, backends=None, threads=(1,),
         measured: set | None = None, versions: dict | None = None) -> list[dict]:
    """The A/B rows of ``current`` (manifest of ``cur_dir``) against ``release`` (a release record, its files
    in ``rel_dir``): ``{"model", "variant", "format", "precision", "backend", "threads", "sha_a", "sha_b",
    "art_a", "art_b" (the two files' Artifact), "identical", "why"}``. ``measured``: the (variant, backend, threads) the bench
    measured (None: all); ``versions``: {backend: version} here (default: each backend's own)."""
    from harness.gate.accuracy import manifest_variants
    base = _entries(release["manifest"])
    arts = {v.name: v for v in manifest_variants(current, cur_dir)}
    arts_a = {v.name: v for v in manifest_variants(release["manifest"], rel_dir)}
    chosen = [b for b in AB_BACKENDS if backends is None or b in backends]
    rows = []
    for name, e in _entries(current).items():
        old = base.get(name)
        if old is None:
            continue
        for bname in chosen:
            cls = BACKENDS[bname]
            if e["format"] not in cls.formats or not cls().available()[0]:
                continue
            here = (versions or {}).get(bname) or cls().version()
            then = (release.get("runtimes") or {}).get(BACKEND_DIST.get(bname, bname))
            for t in threads:
                if measured is not None and (name, bname, int(t)) not in measured:
                    continue
                same = {"sha256": e["sha256"] == old["sha256"], "runtime": here == then,
                        "timing protocol": release.get("timing_protocol") == TIMING_PROTOCOL}
                differ = [k for k, v in same.items() if not v]
                why = (f"same sha256, {bname} {here} and timing protocol: a change can only be the machine"
                       if not differ else "differs: " + ", ".join(
                           f"runtime {then} -> {here}" if k == "runtime" else k for k in differ))
                rows.append({"model": e["model"], "variant": name, "format": e["format"],
                             "precision": e["precision"], "backend": bname, "threads": int(t),
                             "sha_a": old["sha256"], "sha_b": e["sha256"], "art_a": arts_a[name], "art_b": arts[name],
                             "identical": not differ, "why": why, "release": e.get("release", "ours"),
                             "runtime_a": then, "runtime_b": here})
    return rows


def _spawn_job(backend_cls, job: dict, work: Path, timeout: float) -> dict:
    """Run one A/B worker; its result, or ``{"status": "failed", "reason"}`` on a crash or timeout."""
    fd, jp = tempfile.mkstemp(prefix="ab-", suffix=".json", dir=work)
    os.close(fd)
    job_path = Path(jp)
    job = {**job, "backend": backend_ref(backend_cls), "module": backend_cls.__module__,
           "sys_path": _sys_path_for(backend_cls), "result": str(job_path.with_suffix(".result.json"))}
    job_path.write_text(json.dumps(job))
    python = getattr(backend_cls, "python", None) or sys.executable
    t = str(job.get("threads", 1))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(PYTHONPATH=os.pathsep.join([str(REPO_ROOT), *job["sys_path"]]), OMP_NUM_THREADS=t,
               MKL_NUM_THREADS=t, OPENBLAS_NUM_THREADS=t, TF_CPP_MIN_LOG_LEVEL="2", PYTHONDONTWRITEBYTECODE="1")
    err = job_path.with_suffix(".stderr")
    try:
        with open(err, "wb") as f:
            proc = subprocess.Popen([python, "-m", "harness.release.ab_worker", str(job_path)], cwd=REPO_ROOT,
                                    env=env, stdin=subprocess.DEVNULL, stdout=f, stderr=f, start_new_session=True)
            try:
                rc = proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                return {"status": "failed", "reason": f"timeout after {timeout:g} s"}
        res_path = Path(job["result"])
        if res_path.is_file():
            return json.loads(res_path.read_text())
        tail = " | ".join(err.read_text(errors="replace").strip().splitlines()[-3:])[-300:]
        return {"status": "failed", "reason": f"A/B worker exited {rc} without a result: {tail}"}
    finally:
        for p in (job_path, Path(job["result"]), err):
            p.unlink(missing_ok=True)


def _worker_job(row: dict, k: int, feed: str, cfg: dict) -> dict:
    sides = [{"side": side, "artifact": v.path, "inputs": v.inputs, "outputs": v.outputs, "adapter": v.adapter}
             for side, v in (("A", row["art_a"]), ("B", row["art_b"]))]
    return {"files": sides if k % 2 == 0 else sides[::-1], "threads": row["threads"], "feed": feed,
            **{key: cfg[key] for key in ("warmup_s", "min_pairs", "min_s", "max_s")}}


def ab_verdict(logs: list[float], margin: float = MARGIN, level: float = LEVEL) -> dict:
    """``{"ratio", "lo", "hi", "workers", "verdict"}`` of per-worker log ratios B/A (the rule of the module
    docstring; fewer than 2 workers: UNKNOWN, no interval). Pure."""
    if len(logs) < 2:
        return {"ratio": math.exp(logs[0]) if logs else None, "lo": None, "hi": None, "workers": len(logs),
                "verdict": "UNKNOWN"}
    ci = ratio_ci([math.exp(x) for x in logs], [1.0] * len(logs), paired=True, level=level)
    word = interval_verdict(ci["lo"], ci["hi"], 1 / (1 + margin), 1 + margin)
    return {"ratio": ci["ratio"], "lo": ci["lo"], "hi": ci["hi"], "workers": len(logs),
            "verdict": {"worse": "SLOWER", "better": "FASTER", "same": "SAME", "unknown": "UNKNOWN"}[word]}


def _round(row: dict, n: int, start: int, feed: str, cfg: dict, work: Path) -> None:
    """``n`` more workers of ``row`` (1-thread rows two at a time on 2 cores, as the bench times them)."""
    slots = max(1, (os.cpu_count() or 1) // max(1, row["threads"]))
    cls = BACKENDS[row["backend"]]
    with ThreadPoolExecutor(slots) as pool:
        got = list(pool.map(lambda k: _spawn_job(cls, _worker_job(row, k, feed, cfg), work, cfg["timeout_s"]),
                            range(start, start + n)))
    for res in got:
        if res.get("status") != "ok":
            row.setdefault("failures", []).append(res.get("reason", "?"))
            continue
        row["logs"].append(pair_log_ratio(res["times_ms"]["A"], res["times_ms"]["B"]))
        row["pairs"] += res["pairs"]
        row["call"], row["backend_version"] = res.get("call"), res.get("version")
        row.setdefault("a_ms", []).append(_median(res["times_ms"]["A"]))
        row.setdefault("b_ms", []).append(_median(res["times_ms"]["B"]))


def _median(xs: list[float]) -> float:
    s = sorted(xs)
    return s[len(s) // 2] if len(s) % 2 else 0.5 * (s[len(s) // 2 - 1] + s[len(s) // 2])


def time_row(row: dict, feed: str, cfg: dict, work: Path, deadline: float) -> dict:
    """Rounds of workers until the verdict is not UNKNOWN, ``max_rounds`` or ``deadline``; the row updated."""
    t0 = time.perf_counter()
    row.update(logs=[], pairs=0, rounds=0)
    while True:
        _round(row, cfg["workers"], row["rounds"] * cfg["workers"], feed, cfg, work)
        row["rounds"] += 1
        row.update(ab_verdict(row["logs"], cfg.get("margin", MARGIN)))
        if row["verdict"] != "UNKNOWN" or row.get("failures") and not row["logs"]:
            break
        if row["rounds"] >= cfg["max_rounds"] or time.perf_counter() >= deadline:
            cause = "rounds" if row["rounds"] >= cfg["max_rounds"] else "time budget"
            row["note"] = (f"still UNKNOWN after {row['rounds']} round(s), {row['workers']} workers, "
                           f"{time.perf_counter() - t0:.0f} s ({cause} spent)")
            break
    if row.get("failures") and not row["logs"]:
        row.update(verdict="failed", note=row["failures"][0])
    row["seconds"] = round(time.perf_counter() - t0, 1)
    return row


def shipped(row: dict) -> bool:
    """A row of a file we ship: one of our own exports, not a baseline or imported file (``release`` "ours")."""
    return row.get("release", "ours") == "ours"


def release_ab(cur_dir: str | Path, release: dict, *, store=None, backends=None, threads=(1,),
               measured: set | None = None, cfg: dict | None = None, accuracy_n: int | None = 64, seed: int = 7,
               thresholds: dict | None = None, progress=None) -> dict:
    """The A/B document of the files of ``cur_dir`` against ``release`` (a record of :mod:`harness.release.store`):
    ``{"release", "rows", "counts", "seconds", "settings", "slower_shipped"}``. ``accuracy_n``: held-out
    samples per set of the accuracy A/B (None: none)."""
    from harness.gate.accuracy import Models, eval_sets, write_eval_npz
    from harness.release.store import materialize
    from quantization.manifest import load_manifest
    cfg = {**NIGHTLY, **(cfg or {})}
    t0 = time.perf_counter()
    current = load_manifest(cur_dir)
    with tempfile.TemporaryDirectory(prefix="bb-release-ab-") as tmp:
        work = Path(tmp)
        rel_dir = materialize(release, work / "release", store)
        rows = plan(current, Path(cur_dir), release, rel_dir, backends, threads, measured)
        models, feeds = Models(), {}
        deadline = t0 + cfg["budget_s"]
        for row in rows:
            if row["identical"]:
                row.update(verdict="machine", note=row["why"])
                continue
            if row["model"] not in feeds:
                spec = models.spec(row["model"])
                feeds[row["model"]] = str(write_eval_npz({"clean": eval_sets(spec, 1, seed)["clean"]}, work,
                                                         f"{row['model']}-ab")["clean"])
            if progress:
                progress(f"release A/B {row['variant']} {row['backend']} t={row['threads']}")
            if time.perf_counter() >= deadline:
                row.update(verdict="UNKNOWN", note="not timed: the release A/B's time budget was spent")
                continue
            time_row(row, feeds[row["model"]], cfg, work, deadline)
        if accuracy_n:
            from harness.release.ab_accuracy import accuracy_ab
            accuracy_ab(rows, models, accuracy_n, seed, work, cfg["timeout_s"], thresholds)
    for row in rows:
        for k in ("art_a", "art_b"):
            row.pop(k, None)
    counts = {v: sum(r["verdict"] == v for r in rows) for v in VERDICTS}
    slower = [r for r in rows if r["verdict"] == "SLOWER" and shipped(r)]
    return {"release": {k: release.get(k) for k in ("name", "created", "git_sha", "runtimes", "timing_protocol")}
            | {"isa": (release.get("machine") or {}).get("isa")}, "rows": rows, "counts": counts,
            "baseline": release.get("name"), "summary": _summary(rows),
            "models": {m: {"summary": _summary([r for r in rows if r["model"] == m])}
                       for m in dict.fromkeys(r["model"] for r in rows)},
            "slower_shipped": [f"{r['variant']} {r['backend']} t={r['threads']}" for r in slower],
            "seconds": round(time.perf_counter() - t0, 1),
            "settings": {**cfg, "margin": cfg.get("margin", MARGIN), "level": LEVEL, "ab_protocol": AB_PROTOCOL,
                         "statistic": "median per-pair log ratio per worker; Student t over workers"}}


def _summary(rows: list[dict]) -> str:
    """One line: the verdict counts, worst first, and the worst timed row's ratio with its interval."""
    counts = {v: sum(r["verdict"] == v for r in rows) for v in VERDICTS}
    text = ", ".join(f"{n} {v}" for v, n in counts.items() if n) or "no row"
    worst = next((r for v in VERDICTS[:4] for r in rows if r["verdict"] == v and r.get("lo") is not None), None)
    if worst is not None:
        text += (f"; {worst['verdict']} {worst['variant']} {worst['backend']} t={worst['threads']} "
                 f"×{worst['ratio']:.3f} [{worst['lo']:.3f}, {worst['hi']:.3f}]")
    return text
