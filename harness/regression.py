"""Regression check of one run against its baseline (the last k stored runs).

Latency, per (model, variant, backend, threads), on per-repeat medians (each
repeat of a row gives one median; a run is a handful of repeats interleaved with
the other rows). Working in log-latency:

* current level  = median of the current run's repeat medians;
* baseline level = median over the last k runs of each run's median;
* uncertainty    = a bootstrap: the current repeats are resampled, the baseline
  runs are resampled and their repeats within them (hierarchical), and a normal
  term adds the run-to-run noise that no single run shows: the excess of the
  spread of stored run levels over what their own repeats explain (estimated
  from up to ``noise_window`` stored runs; zero until there are 3).

A latency regression is a one-sided lower confidence bound of the slowdown
above zero (normal bound with the bootstrap SE): the margin is whatever the
measured noise makes it, never a fixed percentage. ``alpha`` is family-wise
for a run: each of the n latency rows compared is tested at alpha / n
(Bonferroni), so an A/A run raises a false alarm with probability <= alpha
when the noise model holds. A bound past zero on the fast side is an
improvement (reported, never failing).

Accuracy: a row whose ΔMNE vs torch fp32 (clean or noisy) exceeds the validation
threshold for its precision (``harness/thresholds.toml``, read through
``harness.validate.load_thresholds``) is a regression.
Status: a row that was ok in the newest baseline run and now failed is one too.
"""
from __future__ import annotations

import math
import statistics
import zlib

import numpy as np

DEFAULT_K = 5
DEFAULT_ALPHA = 0.05     # family-wise per run: split over the latency rows compared (Bonferroni)
DEFAULT_BOOT = 2000
NOISE_WINDOW = 10
MIN_REPEATS = 3          # fewer repeats than this and < 3 stored runs: no latency verdict
# row field -> metric name in harness.validate.load_thresholds() (from harness/thresholds.toml)
ACCURACY_METRICS = {"dmne": "dmne_clean", "dmne_noisy": "dmne_noisy"}


def row_key(r: dict) -> tuple:
    return (r["model"], r["variant"], r["backend"], int(r["threads"]))


def repeat_medians(row: dict) -> list[float]:
    """The row's per-repeat medians in ms (``repeat_p50_ms``); the row's p50 alone if it has none."""
    reps = row.get("repeat_p50_ms")
    if reps:
        return [float(x) for x in reps if x is not None and x > 0]
    return [float(row["p50_ms"])] if row.get("p50_ms") else []


def _median_boot(logs: np.ndarray, rng: np.random.Generator, n_boot: int) -> np.ndarray:
    """Bootstrap replicates of the median of ``logs`` (shape (n_boot,))."""
    if logs.size == 1:
        return np.full(n_boot, logs[0])
    idx = rng.integers(0, logs.size, size=(n_boot, logs.size))
    return np.median(logs[idx], axis=1)


def run_noise(history: list[list[float]], rng: np.random.Generator, n_boot: int = 500) -> float | None:
    """Run-to-run SD in log-latency beyond what each run's repeats explain (None: < 3 runs)."""
    runs = [np.log(np.asarray(h, dtype=float)) for h in history if len(h)]
    if len(runs) < 3:
        return None
    levels = np.array([np.median(r) for r in runs])
    within = np.mean([np.var(_median_boot(r, rng, n_boot)) for r in runs])
    return float(math.sqrt(max(0.0, np.var(levels, ddof=1) - within)))


def latency_test(current: list[float], baseline: list[list[float]], history: list[list[float]] | None = None,
                 alpha: float = DEFAULT_ALPHA, n_boot: int = DEFAULT_BOOT, seed: int = 0) -> dict:
    """Compare per-repeat medians of the current run with those of the baseline runs.

    Returns ``{"baseline_ms", "current_ms", "change_pct", "lower_pct", "upper_pct", "run_sd_pct",
    "verdict"}`` with verdict "regression" / "improvement" / "ok"; change and bounds are
    ``current / baseline - 1`` in %. "insufficient data" when the run has fewer than
    ``MIN_REPEATS`` repeats (or the baseline fewer in all) and no run-to-run noise is known yet.
    """
    rng = np.random.default_rng(seed)
    c = np.log(np.asarray(current, dtype=float))
    runs = [np.log(np.asarray(b, dtype=float)) for b in baseline if len(b)]
    if c.size == 0 or not runs:
        raise ValueError("latency_test needs current samples and at least one baseline run")
    lc = float(np.median(c))
    lb = float(np.median([np.median(r) for r in runs]))
    med_c = _median_boot(c, rng, n_boot)
    per_run = np.stack([_median_boot(r, rng, n_boot) for r in runs])            # (m, n_boot)
    pick = rng.integers(0, len(runs), size=(n_boot, len(runs)))
    med_b = np.median(per_run[pick, np.arange(n_boot)[:, None]], axis=1)
    s_run = run_noise(history if history is not None else baseline, rng)
    # SE of the log ratio: bootstrap (repeats, baseline runs) + run-to-run noise of the current run
    se = math.sqrt(float(np.var(med_c - med_b)) + (s_run or 0.0) ** 2)
    z = statistics.NormalDist().inv_cdf(1 - alpha)
    lo, hi = (lc - lb) - z * se, (lc - lb) + z * se
    verdict = "regression" if lo > 0 else "improvement" if hi < 0 else "ok"
    if s_run is None and (c.size < MIN_REPEATS or sum(r.size for r in runs) < MIN_REPEATS):
        verdict = "insufficient data"     # neither repeats nor stored runs say how noisy this is
    pct = lambda x: round(100.0 * math.expm1(x), 3)  # noqa: E731
    return {"baseline_ms": round(math.exp(lb), 5), "current_ms": round(math.exp(lc), 5),
            "change_pct": pct(lc - lb), "lower_pct": pct(lo), "upper_pct": pct(hi),
            "run_sd_pct": None if s_run is None else pct(s_run), "verdict": verdict}


def compare(current_rows: list[dict], baseline_runs: list[dict], thresholds: dict | None = None,
            alpha: float = DEFAULT_ALPHA, n_boot: int = DEFAULT_BOOT, noise_runs: list[dict] | None = None) -> dict:
    """Findings for one run; ``thresholds`` as from ``harness.validate.load_thresholds()``.

    ``baseline_runs``: ``[{"run_id", "rows": [...]}]`` newest first (the last k);
    ``noise_runs``: the longer window used for run-to-run noise (defaults to the baseline).
    """
    thresholds = thresholds or {}
    noise_runs = noise_runs if noise_runs is not None else baseline_runs
    findings, latency = [], []
    base_ok = [{row_key(r): r for r in run["rows"] if r.get("status") == "ok"} for run in baseline_runs]
    noise_ok = [{row_key(r): r for r in run["rows"] if r.get("status") == "ok"} for run in noise_runs]
    for r in sorted(current_rows, key=row_key):
        key = row_key(r)
        where = dict(zip(("model", "variant", "backend", "threads"), key))
        if r.get("status") == "failed" and base_ok and key in base_ok[0]:
            findings.append({"kind": "status", **where, "baseline": "ok", "current": "failed",
                             "verdict": "regression", "detail": r.get("reason")})
        if r.get("status") != "ok":
            continue
        lim = thresholds.get(r.get("precision") or "", {})
        for field, metric in ACCURACY_METRICS.items():
            if lim.get(metric) is not None and r.get(field) is not None:
                bad = r[field] > lim[metric]
                findings.append({"kind": f"accuracy:{field}", **where, "baseline": None, "current": r[field],
                                 "bound": lim[metric], "verdict": "regression" if bad else "ok",
                                 "detail": f"{field} {r[field]:.4f} {'>' if bad else '<='} {metric} threshold "
                                           f"{lim[metric]:g}"})
        cur = repeat_medians(r)
        base = [b for b in (repeat_medians(b[key]) for b in base_ok if key in b) if b]
        if not cur:
            continue
        if not base:
            findings.append({"kind": "latency", **where, "current": r.get("p50_ms"),
                             "verdict": "no baseline", "detail": "no ok row for this key in the baseline runs"})
            continue
        hist = [h for h in (repeat_medians(b[key]) for b in noise_ok if key in b) if h]
        latency.append((key, where, cur, base, hist))
    per_row_alpha = alpha / max(1, len(latency))
    for key, where, cur, base, hist in latency:
        t = latency_test(cur, base, hist, alpha=per_row_alpha, n_boot=n_boot, seed=zlib.crc32(repr(key).encode()))
        findings.append({"kind": "latency", **where, "baseline": t["baseline_ms"], "current": t["current_ms"],
                         "change": f"{t['change_pct']:+.1f}%", "bound": f"[{t['lower_pct']:+.1f}%, "
                         f"{t['upper_pct']:+.1f}%]", "verdict": t["verdict"],
                         "detail": f"{len(base)} baseline runs, {len(cur)} repeats, run-to-run noise "
                                   + ("unknown" if t["run_sd_pct"] is None else f"{t['run_sd_pct']:.1f}%"),
                         "stats": t})
    regressions = [f for f in findings if f["verdict"] == "regression"]
    return {"k": len(baseline_runs), "alpha": alpha, "baseline_runs": [b["run_id"] for b in baseline_runs],
            "findings": findings, "regressions": len(regressions), "summary": summarize(regressions, baseline_runs),
            "per_row_alpha": per_row_alpha,
            "method": f"latency: one-sided bound (alpha {alpha:g} per run, {per_row_alpha:.2g} per row) on per-repeat "
                      f"medians vs the median of the last {len(baseline_runs)} runs, bootstrap SE plus measured "
                      f"run-to-run noise; accuracy: ΔMNE vs thresholds.toml; status: ok -> failed"}


def summarize(regressions: list[dict], baseline_runs: list[dict]) -> str:
    if not baseline_runs:
        return "no baseline yet (first stored run)"
    if not regressions:
        return f"no regression vs the last {len(baseline_runs)} run(s)"
    parts = []
    for f in regressions[:4]:
        what = f"{f['variant']}/{f['backend']}/{f['threads']}t"
        if f["kind"] == "latency":
            parts.append(f"{what} latency {f['change']} (bound {f['bound']})")
        elif f["kind"] == "status":
            parts.append(f"{what} now fails: {(f.get('detail') or '').splitlines()[0][:80]}")
        else:
            parts.append(f"{what} {f['detail']}")
    more = f" and {len(regressions) - 4} more" if len(regressions) > 4 else ""
    return f"{len(regressions)} regression(s): " + "; ".join(parts) + more
