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

Common mode: most run-to-run noise hits every row of a run at once (machine
load, frequency, thermal state). Before the test, every run's per-repeat
medians (current, baseline and noise runs alike) are divided by the common-mode
factor of their round-robin pass (:func:`normalize_runs`, :func:`common_mode_repeats`:
repeat i of every row ran in pass i; the factor is the median over the rows of
their i-th repeat relative to the row's median level over all runs compared;
needs ``MIN_COMMON_ROWS`` shared rows, else no normalization). A slowdown of a
few rows barely moves a median over ~24 rows. A slowdown of *every* row alike
is divided away too: it is reported as its own finding (kind
"latency:common-mode", variant "* (common mode of all rows)", the same test on
the per-pass factors) with verdict "shift: slower" / "shift: faster" / "ok",
which never fails a run: measured on this machine, the whole-run level moves
with machine noise far beyond what the short history can bound (A/A alarms
5.4 % at the per-row alpha of a 24-row nightly, docs/regression.md), so as a
verdict it would break the run's false-alarm budget. Read it as "every row
moved together; machine or shared code".

A latency regression is a one-sided lower confidence bound of the slowdown
above zero (normal bound with the bootstrap SE): the margin is whatever the
measured noise makes it, never a fixed percentage. ``alpha`` is family-wise
for a run: each of the n latency rows compared is tested at alpha / n
(Bonferroni), so an A/A run raises a false alarm with probability <= alpha
when the noise model holds. A bound past zero on the fast side is an
improvement (reported, never failing).

Artifact identity: a row's key is (model, variant, backend, threads) and the artifact's sha256.
A baseline row of another sha256 (new weights, a new converter) is not this file's baseline: the
row starts a new baseline (finding kind "latency", verdict "new baseline", the report says so).
Rows stored before the sha256 was recorded match by name.

Accuracy against history: the row's own bounds are the gate (``harness.gate.row_checks``: a row
that misses one is failed). On top, an ok row whose MNE, ΔMNE or per-output error
(``TRACKED``) is worse than in the newest baseline run's row of the same name by more than
``ACCURACY_SLACK`` of its bound (``harness/gate/thresholds.toml``; MNE uses the ΔMNE bound) is a
regression (kind "accuracy:<metric>"), even while inside the bound; for the score fields, not by less than the
model's ``accuracy_resolution`` at that precision (the detector's int8 AP: 1.2 points, what two equally good
builds differ by on the held-out images; ``research/detector_ap_resolution.py``).
Status: a row that was ok in the newest baseline run and now is failed, skipped, fallback,
unsupported or missing is a regression (kind "status"); a row that was not ok and now is, is
reported ("fixed"), as is a known engine limit that no longer reproduces (``known_limit_fixed``).
"""
from __future__ import annotations

import math
import statistics
import zlib

import numpy as np

from harness.history.noise import (class_noise, common_mode_factors, common_mode_repeats, disturbed_runs,
                                   normalize_by_class, normalize_runs, row_noise, run_inflation)
from harness.history.findings import (ACCURACY_SLACK, accuracy_findings, drop_changed, row_key,
                                         status_findings)

DEFAULT_K = 5
DEFAULT_ALPHA = 0.05     # family-wise per run: split over the latency rows compared (Bonferroni)
DEFAULT_BOOT = 2000
NOISE_WINDOW = 10
MIN_REPEATS = 3          # fewer repeats than this and < 3 stored runs: no latency verdict
# Run-to-run SD of a run's median assumed while fewer than 3 stored runs measure it (the first runs after a new
# baseline): the median row's night-to-night SD on five nightlies (docs/regression.md: LiteRT 2.1 % at
# 1 thread, 3.4 % at 2, tinygrad 6.3 %). Without it the repeats alone bounded the change and +2.5-3.4 % moves of
# quiet nights were regressions (the first full nightly after protocol 2 flagged 5 rows so).
PRIOR_RUN_SD_PCT = 3.0
CM_NOTE = " divided by the common-mode factor of their round-robin pass"
# Measured on five nightlies of timing protocol 2 (docs/regression.md): the bootstrap of the medians with
# the all-rows common mode caught 37 % of one-row 10 % slowdowns, the class-pooled t test 16 %, the class common
# mode 28 %; both kept off, for the measurement (blendbench selftest regression-power --pooled-t --class-common-mode)
POOLED_T = False
CLASS_COMMON_MODE = False
def repeat_medians(row: dict, stat: str = "p50") -> list[float]:
    """The row's per-repeat statistic in ms: ``repeat_<stat>_ms`` (p50: the medians; p10: the fastest tenth
    of each repeat's runs); for p50 the row's p50 alone if it has no repeats."""
    reps = row.get(f"repeat_{stat}_ms")
    if reps:
        return [float(x) for x in reps if x is not None and x > 0]
    return [float(row["p50_ms"])] if stat == "p50" and row.get("p50_ms") else []


def repeat_stat(rows_of_runs: list[list[dict]]) -> str:
    """What the latency test compares: each repeat's p10 when every ok row of every run compared has it
    (rows stored by the current bench), else each repeat's p50 (older history: one statistic for all runs)."""
    ok = [r for rows in rows_of_runs for r in rows if r.get("status") == "ok"]
    return "p10" if ok and all(r.get("repeat_p10_ms") for r in ok) else "p50"


def _with_inflation(noise, k: float):
    return None if noise is None else (*noise, k)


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
                 alpha: float = DEFAULT_ALPHA, n_boot: int = DEFAULT_BOOT, seed: int = 0,
                 noise: tuple[float, int] | None = None) -> dict:
    """Compare the per-repeat statistic (p10 or p50) of the current run with that of the baseline runs.

    ``noise`` = (V, dof) of the row (:func:`row_noise`: the variance of a run's median, its class's pooled
    estimate moderated by the row's own stored runs): Student's t on ``median(current) - mean(baseline run
    medians)`` with SE ``sqrt(V / m + V k)``, m baseline runs, k = ``noise[2]`` (default 1) how much more its
    repeats spread than the stored runs' did (:func:`run_inflation`: a disturbed run widens its own bound), when
    ``POOLED_T``. Without (``None``; the nightly's default, it measured better): medians with a hierarchical
    bootstrap SE plus :func:`run_noise`.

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
    if noise is not None:
        v, dof, inflate = (*noise, 1.0)[:3]
        from harness.history.noise import t_quantile
        lb = float(np.mean([np.median(r) for r in runs]))
        # a run disturbed while it ran (``inflate``, :func:`run_inflation`) widens its own bound
        se, s_run = math.sqrt(v / len(runs) + v * inflate), math.sqrt(v)
        z = t_quantile(1 - alpha, dof)
    else:
        lb = float(np.median([np.median(r) for r in runs]))
        med_c = _median_boot(c, rng, n_boot)
        per_run = np.stack([_median_boot(r, rng, n_boot) for r in runs])            # (m, n_boot)
        pick = rng.integers(0, len(runs), size=(n_boot, len(runs)))
        med_b = np.median(per_run[pick, np.arange(n_boot)[:, None]], axis=1)
        s_run = run_noise(history if history is not None else baseline, rng)
        # SE of the log ratio: bootstrap (repeats, baseline runs) + run-to-run noise of the current run (its
        # prior while < 3 stored runs, when the run has its repeats)
        prior = math.log1p(PRIOR_RUN_SD_PCT / 100.0) if s_run is None and c.size >= MIN_REPEATS else 0.0
        se = math.sqrt(float(np.var(med_c - med_b)) + (s_run or prior) ** 2)
        z = statistics.NormalDist().inv_cdf(1 - alpha)
    lo, hi = (lc - lb) - z * se, (lc - lb) + z * se
    verdict = "regression" if lo > 0 else "improvement" if hi < 0 else "ok"
    if s_run is None and (c.size < MIN_REPEATS or sum(r.size for r in runs) < MIN_REPEATS):
        verdict = "insufficient data"     # neither repeats nor stored runs say how noisy this is
    pct = lambda x: round(100.0 * math.expm1(x), 3)  # noqa: E731
    return {"baseline_ms": round(math.exp(lb), 5), "current_ms": round(math.exp(lc), 5),
            "change_pct": pct(lc - lb), "lower_pct": pct(lo), "upper_pct": pct(hi),
            "run_sd_pct": None if s_run is None else pct(s_run), "verdict": verdict,
            "dof": noise[1] if noise is not None else None}


def _repeat_maps(current_rows: list[dict], runs: list[dict], common_mode: bool, stat: str | None = None):
    """{key: repeat medians} of the current run and of each stored run (by run_id), normalized by
    common mode when asked (:func:`normalize_by_class`); the all-rows factors {"current": f, run_id: f};
    each run's per-repeat all-rows factors (:func:`common_mode_repeats`); per class, each run's per-repeat
    class factors ({} when not normalizing)."""
    stat = stat or repeat_stat([current_rows, *[run["rows"] for run in runs]])
    maps = {"current": {row_key(r): repeat_medians(r, stat) for r in current_rows if r.get("status") == "ok"}}
    for run in runs:
        maps.setdefault(run["run_id"], {row_key(r): repeat_medians(r, stat) for r in run["rows"]
                                        if r.get("status") == "ok"})
    ids = list(maps)
    if not common_mode:
        return stat, maps, dict.fromkeys(ids, 1.0), {}, {}
    raw = [maps[i] for i in ids]
    normed, per_class = normalize_by_class(raw) if CLASS_COMMON_MODE else (normalize_runs(raw)[0], {})
    return (stat, dict(zip(ids, normed)), dict(zip(ids, common_mode_factors(raw))),
            dict(zip(ids, common_mode_repeats(raw))), {c: dict(zip(ids, f)) for c, f in per_class.items()})


# A --quick run times one repeat per row: its own spread says nothing, and run-to-run noise of one-repeat runs on
# this machine is past the stored runs' estimate (three quick runs in a row: the torch rows +15-19 %,
# lower bounds +0.7 ... +7.1 %; a tinygrad row +2.5 %, bound +0.5 %). A quick run fails on a slowdown only when
# its lower bound passes this floor (a 1.5x slowdown does); smaller ones are reported as "slower (under the floor)".
QUICK_FLOOR_PCT = 20.0


def _resolution(model: str, precision: str) -> float:
    """The registered model's ``accuracy_resolution`` at ``precision`` (0 for an unregistered or imported model)."""
    from models.registry import get_model
    try:
        return float(get_model(model).accuracy_resolution.get(precision, 0.0))
    except KeyError:
        return 0.0


def compare(current_rows: list[dict], baseline_runs: list[dict], thresholds: dict | None = None,
            alpha: float = DEFAULT_ALPHA, n_boot: int = DEFAULT_BOOT, noise_runs: list[dict] | None = None,
            common_mode: bool = True, stat: str | None = None, floor_pct: float = 0.0) -> dict:
    """Findings for one run; ``thresholds`` as from ``harness.gate.validate.load_thresholds()``.

    ``baseline_runs``: ``[{"run_id", "rows": [...]}]`` newest first (the last k);
    ``noise_runs``: the longer window used for run-to-run noise (defaults to the baseline);
    ``common_mode``: divide each run's latencies by its common-mode factor first (module docstring);
    ``stat``: the per-repeat statistic compared, "p10" or "p50" (default :func:`repeat_stat`);
    ``floor_pct``: a latency regression needs its lower bound above this slowdown (``QUICK_FLOOR_PCT`` for quick
    runs; 0 = any bound past zero).
    """
    from harness.gate.bounds import bounds_for
    thresholds = thresholds or {}
    newest = {row_key(r): r for r in baseline_runs[0]["rows"]} if baseline_runs else {}
    baseline_runs, changed = drop_changed(current_rows, baseline_runs)
    noise_runs, _ = drop_changed(current_rows, noise_runs if noise_runs is not None else baseline_runs)
    findings, latency = status_findings(current_rows, newest), []
    stat, reps, factors, cm_reps, class_reps = _repeat_maps(
        current_rows, list(baseline_runs) + list(noise_runs), common_mode, stat)
    # a stored run disturbed while it ran (its repeats spread > DISTURBED x the others') is neither a latency
    # baseline nor a noise reference: its medians lean slow and its spread would blind the test for k nights
    disturbed = disturbed_runs({i: m for i, m in reps.items() if i != "current"})
    base_reps = [reps[run["run_id"]] for run in baseline_runs if run["run_id"] not in disturbed]
    noise_reps = [reps[run["run_id"]] for run in noise_runs if run["run_id"] not in disturbed]
    stored = [m for i, m in reps.items() if i != "current" and i not in disturbed]
    # the measured-and-off t test's inputs only when it is on
    pooled = class_noise(stored) if POOLED_T else {}
    inflate = run_inflation(reps["current"], stored, set(reps["current"])) if POOLED_T else 1.0
    for r in sorted(current_rows, key=row_key):
        key = row_key(r)
        where = dict(zip(("model", "variant", "backend", "threads"), key))
        if r.get("status") != "ok":
            continue
        lim = bounds_for(thresholds, r.get("model") or "", r.get("precision") or "") or {}
        old = newest.get(key)
        findings += accuracy_findings(r, old if old and old.get("status") == "ok" else None, lim, where,
                                      _resolution(r.get("model") or "", r.get("precision") or ""))
        cur = reps["current"].get(key, [])
        base = [b[key] for b in base_reps if b.get(key)]
        if not cur:
            continue
        if not base:
            if key in changed:
                detail = f"{changed[key]}: a new baseline starts"
            else:
                detail = "no ok row for this key in the baseline runs"
            findings.append({"kind": "latency", **where, "current": r.get("p50_ms"),
                             "verdict": "new baseline" if key in changed else "no baseline", "detail": detail})
            continue
        hist = [h[key] for h in noise_reps if h.get(key)]
        latency.append((key, where, cur, base, hist))
    per_row_alpha = alpha / max(1, len(latency))
    # the shifts that normalization divides out (all rows; each class's) are tested on their own, as more "rows"
    for (backend, threads), fr in [(("*", 0), cm_reps), *class_reps.items()]:
        cm_base = [fr[run["run_id"]] for run in baseline_runs if fr.get(run["run_id"])]
        if fr.get("current") and cm_base:
            what = "all rows" if backend == "*" else f"{backend} t={threads}"
            latency.append((("*", f"* (common mode of {what})", backend, threads),
                            {"model": "*", "variant": f"* (common mode of {what})", "backend": backend,
                             "threads": threads},
                            fr["current"], cm_base, [fr[run["run_id"]] for run in noise_runs if fr.get(run["run_id"])]))
    findings += _latency_findings(latency, per_row_alpha, n_boot, stored, pooled, inflate, floor_pct)
    return _comparison(findings, baseline_runs, alpha, per_row_alpha, common_mode, factors, stat, disturbed)


def _latency_findings(latency: list, per_row_alpha: float, n_boot: int, stored, pooled, inflate,
                      floor_pct: float) -> list[dict]:
    """One latency finding per compared row (and per common-mode "row"): the test, its verdict and detail."""
    findings: list[dict] = []
    for key, where, cur, base, hist in latency:
        t = latency_test(cur, base, hist, alpha=per_row_alpha, n_boot=n_boot, seed=zlib.crc32(repr(key).encode()),
                         noise=None if key[0] == "*" or not POOLED_T else _with_inflation(
                             row_noise(stored, key, pooled), inflate))
        kind, verdict = "latency", t["verdict"]
        if key[0] != "*" and verdict == "regression" and t["lower_pct"] < floor_pct:
            verdict = f"slower (under the {floor_pct:g} % floor)"
        if key[0] == "*":     # the whole-run shift: reported, never a regression (module docstring)
            kind = "latency:common-mode"
            verdict = {"regression": "shift: slower", "improvement": "shift: faster"}.get(verdict, verdict)
        findings.append({"kind": kind, **where, "baseline": t["baseline_ms"], "current": t["current_ms"],
                         "change": f"{t['change_pct']:+.1f}%", "bound": f"[{t['lower_pct']:+.1f}%, "
                         f"{t['upper_pct']:+.1f}%]", "verdict": verdict,
                         "detail": f"{len(base)} baseline runs, {len(cur)} repeats, run-to-run noise "
                                   + (f"unknown (taken as {PRIOR_RUN_SD_PCT:g}%)" if t["run_sd_pct"] is None else f"{t['run_sd_pct']:.1f}%")
                                   + (f" (a run's median, pooled over {key[2]} t={key[3]} rows, {t['dof']} dof)"
                                      if t.get("dof") else ""),
                         "stats": t})
    return findings


def _comparison(findings, baseline_runs, alpha, per_row_alpha, common_mode, factors, stat, disturbed) -> dict:
    """:func:`compare`'s result: the findings, their one-line summary and the method that found them."""
    regressions = [f for f in findings if f["verdict"] == "regression"]
    shift = next((f for f in findings if f["kind"] == "latency:common-mode" and f["backend"] == "*"
                  and f["verdict"].startswith("shift")), None)
    moved = [f for f in findings if f["kind"] == "latency:common-mode" and f["backend"] != "*"
             and f["verdict"].startswith("shift")]
    cm = {"applied": common_mode, "current_pct": round(100.0 * (factors["current"] - 1.0), 3),
          "runs_pct": {i: round(100.0 * (f - 1.0), 3) for i, f in factors.items() if i != "current"},
          "shift": shift and {"verdict": shift["verdict"], "change": shift["change"], "bound": shift["bound"]}}
    summary = summarize(regressions, baseline_runs)
    if shift:
        summary += f"; every row moved together ({shift['verdict']}, {shift['change']}, not a verdict)"
    if moved:
        summary += "; rows of one runtime moved together, not a verdict: " + ", ".join(
            f"{f['backend']} t={f['threads']} {f['change']}" for f in moved[:4])
    fresh = sum(f["verdict"] == "new baseline" for f in findings)
    if fresh:
        summary += f"; {fresh} row(s) start a new baseline (artifact sha256 or timing protocol changed)"
    fixed = [f for f in findings if f["verdict"] == "fixed"]
    if fixed:
        known = sum(f["kind"] == "known-limit" for f in fixed)
        summary += f"; {len(fixed) - known} row(s) fixed" + (f", {known} known limit(s) no longer reproduce"
                                                            if known else "")
    return {"k": len(baseline_runs), "alpha": alpha, "baseline_runs": [b["run_id"] for b in baseline_runs],
            "findings": findings, "regressions": len(regressions), "summary": summary,
            "per_row_alpha": per_row_alpha, "common_mode": cm, "statistic": f"{stat} per repeat",
            "disturbed_runs": sorted(disturbed),
            "method": f"latency: one-sided bound (alpha {alpha:g} per run, {per_row_alpha:.2g} per row) on per-repeat "
                      f"{stat}{CM_NOTE if common_mode else ''} vs the last {len(baseline_runs)} runs "
                      f"({'Student t, class-pooled variance' if POOLED_T else 'bootstrap SE plus run-to-run noise'}), "
                      f"disturbed stored runs left out, rows of another sha256 or timing protocol excluded "
                      f"(new baseline); "
                      f"accuracy: worse than the newest baseline by > {ACCURACY_SLACK:g} x the bound; "
                      f"status: ok -> failed/skipped/fallback/unsupported/missing"}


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
            parts.append(f"{what} ok -> {f['current']}: {(f.get('detail') or '').splitlines()[0][:80]}")
        else:
            parts.append(f"{what} {f['detail']}")
    more = f" and {len(regressions) - 4} more" if len(regressions) > 4 else ""
    unsure = sum(1 for f in regressions if f["kind"] == "latency" and (f.get("stats") or {}).get("run_sd_pct") is None)
    note = (f" ({unsure} latency verdict(s) provisional: run-to-run noise is unknown until 3 stored runs, "
            f"taken as {PRIOR_RUN_SD_PCT:g} % meanwhile)") if unsure else ""
    return f"{len(regressions)} regression(s): " + "; ".join(parts) + more + note
