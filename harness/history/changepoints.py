"""Change points over the stored nightlies: steps in the whole run's level and in each row, with what coincides.

Detection is ruptures' PELT (``ruptures.Pelt(model="l2")``, exact segmentation under a penalty) on log p50, oldest
run first (the rules were fixed in docs/regression.md before they were run on the stored history):

1. **Whole-run shifts.** Per run, the common mode: the median over its ok rows of log p50 minus the row's median
   over the runs (rows stored in at least 2 runs; a run with fewer than ``MIN_COMMON_ROWS`` of them has none).
   Steps of that series move every row at once: "machine", unless instruction counts stored across the same
   boundary moved by ``FINDING_PCT`` or more (then "regression": the shared code got more expensive).
2. **Row steps**, on log p50 minus its run's common mode, so a whole-run shift is not counted again in every row.

Each series is standardized by its own noise (``NOISE_MAD`` x the MAD of its first differences / sqrt 2, at least
``MIN_NOISE``), segmented with penalty ``PENALTY`` x ln(n) and segments of at least ``MIN_SIZE`` runs; a step is
reported when the medians of the segments either side differ by ``MIN_STEP_PCT`` or more. Each step names what
changed between the last run before it and the first run after it (the commit, the row's file sha256, the
runtime version, the CPU, the mode; a field one run did not record is no change); a row step whose file and
runtime did not change is "machine", one whose file changed is "file", whose runtime changed "runtime" (verdict
"slower" / "faster"; ", cpu" when the CPU changed at the same boundary too).

The history page (``harness.report``) and ``blendbench history --changes`` call :func:`find_changes`.
"""
from __future__ import annotations

import json
import math

import numpy as np

PENALTY = 3.0
MIN_SIZE = 2
MIN_STEP_PCT = 5.0
MIN_NOISE = 0.01
NOISE_MAD = 1.4826
MIN_COMMON_ROWS = 4
FINDING_PCT = 0.5      # an instruction count moved this much across a whole-run shift: a regression
METHOD = (f"ruptures PELT (l2) on log p50, oldest first; whole-run common mode first, rows on the rest; noise from "
          f"the MAD of first differences (>= {100 * MIN_NOISE:g} %), penalty {PENALTY:g} ln(n), segments >= "
          f"{MIN_SIZE} runs, steps >= {MIN_STEP_PCT:g} %")


def segment(values: list[float]) -> list[int]:
    """PELT's change points of one log-latency series: the indices where a new segment starts (pure)."""
    import ruptures

    x = np.asarray(values, dtype=float)
    n = x.size
    if n < 2 * MIN_SIZE:
        return []
    sigma = max(NOISE_MAD * float(np.median(np.abs(np.diff(x) - np.median(np.diff(x))))) / math.sqrt(2), MIN_NOISE)
    algo = ruptures.Pelt(model="l2", min_size=MIN_SIZE, jump=1).fit((x / sigma).reshape(-1, 1))
    return [b for b in algo.predict(pen=PENALTY * math.log(n)) if b < n]


def steps(values: list[float]) -> list[tuple[int, float]]:
    """(index of the first run after the step, step in % between the segments' medians) for the steps of at
    least ``MIN_STEP_PCT``."""
    bps = segment(values)
    edges = [0, *bps, len(values)]
    out = []
    for i, b in enumerate(bps):
        before, after = values[edges[i]:b], values[b:edges[i + 2]]
        pct = 100.0 * (math.exp(float(np.median(after)) - float(np.median(before))) - 1.0)
        if abs(pct) >= MIN_STEP_PCT:
            out.append((b, pct))
    return out


def _load_series(h, device: str | None, mode: str | None, limit: int | None) -> tuple[list[dict], dict]:
    """Runs oldest first (``run_id``, ``created``, ``git_sha``, ``mode``, ``machine``, ``versions``) and per row key
    {run index: (log p50, sha256)}."""
    runs = h.runs(mode=mode, limit=limit, device=device)[::-1]
    series: dict[tuple, dict[int, tuple[float, str | None]]] = {}
    for i, r in enumerate(runs):
        r["machine"] = json.loads(r["machine"] or "null") or {}
        r["versions"] = json.loads(r["versions"] or "null") or {}
        for row in h.run_rows(r["run_id"], device):
            if row.get("status") == "ok" and row.get("p50_ms"):
                key = (row["model"], row["variant"], row["backend"], int(row["threads"]), row["device"])
                series.setdefault(key, {})[i] = (math.log(float(row["p50_ms"])), row.get("sha256"))
    return runs, series


def common_mode(n_runs: int, series: dict) -> list[float | None]:
    """Per run, the median over its rows of (log p50 - the row's median over runs); None below MIN_COMMON_ROWS."""
    ref = {k: float(np.median([v[0] for v in s.values()])) for k, s in series.items() if len(s) >= 2}
    out: list[float | None] = []
    for i in range(n_runs):
        d = [series[k][i][0] - ref[k] for k in ref if i in series[k]]
        out.append(float(np.median(d)) if len(d) >= MIN_COMMON_ROWS else None)
    return out


def _changed(old, new) -> bool:
    """Both recorded and different (a field a run stored before it was recorded is no change)."""
    return old is not None and new is not None and old != new


def _run_changes(a: dict, b: dict, backend: str | None = None, sha: tuple | None = None) -> dict:
    """What differs between two runs (and the row's file): {what: "old -> new"}; a file sha256 one side did not
    record is "sha256 unrecorded"."""
    out = {}
    if _changed(a.get("git_sha"), b.get("git_sha")):
        out["commit"] = f"{a['git_sha'][:10]} -> {b['git_sha'][:10]}"
    if sha and _changed(*sha):
        out["sha256"] = f"{sha[0][:12]} -> {sha[1][:12]}"
    elif sha and None in sha and sha[0] != sha[1]:
        out["sha256 unrecorded"] = f"{(sha[0] or '-')[:12]} -> {(sha[1] or '-')[:12]}"
    for be in [backend] if backend else sorted(set(a["versions"]) | set(b["versions"])):
        if _changed(a["versions"].get(be), b["versions"].get(be)):
            out[f"runtime {be}"] = f"{a['versions'][be]} -> {b['versions'][be]}"
    for k in ("cpu", "isa"):
        if _changed(a["machine"].get(k), b["machine"].get(k)):
            out[k] = f"{a['machine'][k]} -> {b['machine'][k]}"
    if _changed(a.get("mode"), b.get("mode")):
        out["mode"] = f"{a['mode']} -> {b['mode']}"
    return out


def row_cause(key: tuple, changes: dict) -> str:
    """What a row step is put down to: "file" / "runtime" (either with ", cpu" when the CPU changed too),
    "unrecorded file" (no sha256 one side), else "machine"."""
    own = [w for w, k in (("file", "sha256"), ("runtime", f"runtime {key[2]}")) if k in changes]
    if not own:
        return "unrecorded file" if "sha256 unrecorded" in changes else "machine"
    return ", ".join(own + (["cpu"] if "cpu" in changes or "isa" in changes else []))


def _counts_moved(counts: list[dict], t0: str, t1: str) -> list[str]:
    """Count keys whose newest count before ``t0`` and first count after ``t1`` (created times) differ by
    FINDING_PCT or more."""
    by_key: dict[tuple, list[dict]] = {}
    for c in counts:
        by_key.setdefault((c["model"], c["variant"], c["backend"], c["valgrind_isa"]), []).append(c)
    moved = []
    for key, cs in by_key.items():
        before = [c for c in cs if c["created"] <= t0]
        after = [c for c in cs if c["created"] >= t1]
        if before and after:
            pct = 100.0 * (after[0]["ir_per_invoke"] / before[-1]["ir_per_invoke"] - 1.0)
            if abs(pct) >= FINDING_PCT:
                moved.append(f"{key[1]} on {key[2]} {pct:+.2f} %")
    return moved


def _entry(scope, runs, i0, i1, pct, cause, verdict, changes, key=None) -> dict:
    a, b = runs[i0], runs[i1]
    what = "; ".join(f"{k} {v}" for k, v in changes.items()) or "nothing recorded changed"
    where = "every row (common mode)" if key is None else f"{key[1]} {key[2]} {key[3]}t"
    return {"scope": scope, "model": key and key[0], "variant": key and key[1], "backend": key and key[2],
            "threads": key and key[3], "device": key and key[4], "run_before": a["run_id"], "run_after": b["run_id"],
            "created_after": b["created"], "step_pct": round(pct, 2), "cause": cause, "verdict": verdict,
            "changes": changes, "detail": f"{where}: {pct:+.1f} % from run {b['run_id']} on; {what}"}


def find_changes(h, device: str | None = None, mode: str | None = None, limit: int | None = None) -> dict:
    """Change points of the stored runs (module docstring).

    ``h``: an open :class:`harness.history.store.History`; ``device`` / ``mode`` / ``limit``: as in
    ``History.runs`` (None: every device, mode, run). Returns ``{"method": str, "runs": int, "rows": int,
    "changes": [change]}``, changes in time order, each ``{"scope": "run" | "row", "model", "variant", "backend",
    "threads", "device"`` (None for a whole-run shift), ``"run_before", "run_after", "created_after", "step_pct"``
    (segment medians, %), ``"cause"``: "machine" / "regression" for a whole-run shift; "machine" / "file" /
    "runtime" / "unrecorded file" for a row (", cpu" added when the CPU changed at the same boundary),
    ``"verdict"`` ("machine", "regression", "slower", "faster"), ``"changes": {what: "old -> new"}`` (commit,
    sha256, ``runtime <backend>``, cpu, isa, mode, instructions), ``"detail": str}``."""
    runs, series = _load_series(h, device, mode, limit)
    cm = common_mode(len(runs), series)
    out = []
    cm_idx = [i for i, c in enumerate(cm) if c is not None]
    counts = h.counts()
    for b, pct in steps([cm[i] for i in cm_idx]):
        i0, i1 = cm_idx[b - 1], cm_idx[b]
        moved = _counts_moved(counts, runs[i0]["created"], runs[i1]["created"])
        changes = _run_changes(runs[i0], runs[i1])
        if moved:
            changes["instructions"] = ", ".join(moved)
        cause = "regression" if moved and pct > 0 else "machine"
        out.append(_entry("run", runs, i0, i1, pct, cause, cause, changes))
    for key in sorted(series):
        s = series[key]
        idx = sorted(s)
        vals = [s[i][0] - (cm[i] or 0.0) for i in idx]
        for b, pct in steps(vals):
            i0, i1 = idx[b - 1], idx[b]
            changes = _run_changes(runs[i0], runs[i1], key[2], (s[i0][1], s[i1][1]))
            cause = row_cause(key, changes)
            verdict = "machine" if cause == "machine" else "slower" if pct > 0 else "faster"
            out.append(_entry("row", runs, i0, i1, pct, cause, verdict, changes, key))
    out.sort(key=lambda c: (c["created_after"], c["scope"] != "run", c["variant"] or ""))
    return {"method": METHOD, "runs": len(runs), "rows": len(series), "changes": out}
