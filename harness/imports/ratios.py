"""Latency ratios with confidence intervals: ours / a baseline release in one run, B / A between two.

On a shared machine absolute times drift with the load; the ratio of two rows
measured in the same interleaved run does not (repeat i of every row ran in the
same round-robin pass, so the pass's slowdown cancels in the paired log ratio).
:func:`ratio_ci` is the one estimator: the geometric mean of per-repeat ratios
(paired) or the ratio of the per-row medians (unpaired, two runs), with a
Student-t interval on the log scale; ``None`` bounds when there is one repeat.
Two rows of two stored runs (different nights) differ by more than their repeats
show: ``run_var`` adds the run-to-run variance of the two runs' levels to the
unpaired standard error. :func:`paired_mean_ci` is the interval of a mean paired
difference over samples (accuracy B - A, bootstrap); :func:`interval_verdict`
reads either interval against a tolerance band.
"""
from __future__ import annotations

import math

import numpy as np

from harness.stages import TASK_PREFIX, stage_matches
from harness.history.regression import repeat_medians

LEVEL = 0.95


def ratio_ci(num: list[float], den: list[float], paired: bool, level: float = LEVEL, run_var: float = 0.0) -> dict:
    """``{"ratio", "lo", "hi", "n", "se", "df"}`` of num / den from per-repeat values (ms); ``se`` and ``df`` of
    the log ratio. ``run_var``: log-scale variance added to the unpaired standard error (the run-to-run noise of
    two stored runs, :mod:`harness.history.statistic`); a paired ratio of one run has none. Pure."""
    from scipy import stats
    a = np.log(np.asarray(num, dtype=float))
    b = np.log(np.asarray(den, dtype=float))
    n = min(len(a), len(b))
    if paired and len(a) == len(b) and n >= 2:
        d = a - b
        est, se, df = float(d.mean()), float(d.std(ddof=1) / math.sqrt(n)), n - 1
    else:
        est = float(np.median(a) - np.median(b))
        if len(a) < 2 or len(b) < 2:
            return {"ratio": math.exp(est), "lo": None, "hi": None, "n": n, "se": None, "df": None}
        va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
        se = math.sqrt(va + vb + run_var)
        # Welch-Satterthwaite degrees of freedom; the run-to-run term is taken as known (no dof of its own)
        df = se ** 4 / max(1e-300, va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1)) if se > 0 else 1
    t = float(stats.t.ppf(0.5 + level / 2, max(1, df)))
    return {"ratio": math.exp(est), "lo": math.exp(est - t * se), "hi": math.exp(est + t * se), "n": n,
            "se": se, "df": float(df)}


def paired_mean_ci(a: list[float], b: list[float], level: float = LEVEL, n_boot: int = 2000,
                   seed: int = 0) -> dict:
    """``{"delta", "lo", "hi", "n"}``: the mean of the per-sample differences b - a and its percentile bootstrap
    interval (samples resampled with replacement; ``a`` and ``b`` scored on the same samples, in one order). Pure."""
    d = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    if d.size < 2:
        return {"delta": float(d.mean()) if d.size else None, "lo": None, "hi": None, "n": int(d.size)}
    idx = np.random.default_rng(seed).integers(0, d.size, size=(n_boot, d.size))
    means = d[idx].mean(axis=1)
    q = 100 * (1 - level) / 2
    return {"delta": float(d.mean()), "lo": float(np.percentile(means, q)), "hi": float(np.percentile(means, 100 - q)),
            "n": int(d.size)}


def interval_verdict(lo: float, hi: float, band_lo: float, band_hi: float) -> str:
    """An interval of B against A where larger is worse (a latency ratio, an error delta): "worse" above the
    band, "better" below it, "same" inside it, "unknown" when it straddles an edge of the band."""
    if lo > band_hi:
        return "worse"
    if hi < band_lo:
        return "better"
    return "same" if band_lo <= lo and hi <= band_hi else "unknown"


def _ok_rows(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r.get("status") == "ok" and r.get("p50_ms")]


def baseline_ratios(rows: list[dict], baseline: str = "mediapipe") -> list[dict]:
    """Per our variant x backend x threads with a ``baseline``-release row of the same task on the
    same backend and threads: p50 ratio ours / baseline with its interval (paired repeats), and the p90s."""
    ok = _ok_rows(rows)
    base = {(r["model"], r["backend"], int(r["threads"])): r for r in ok if r.get("release") == baseline}
    out = []
    for r in ok:
        if r.get("release", "ours") != "ours" or r.get("format") == "torch":
            continue
        b = next((v for (m, be, t), v in base.items()
                  if stage_matches(TASK_PREFIX + m, r["model"]) and be == r["backend"] and t == int(r["threads"])),
                 None)     # a baseline row's model is its task's name
        if b is None:
            continue
        ci = ratio_ci(repeat_medians(r), repeat_medians(b), paired=True)
        out.append({"model": r["model"], "variant": r["variant"], "baseline": b["variant"], "backend": r["backend"],
                    "threads": int(r["threads"]), "ours_p50_ms": r["p50_ms"], "baseline_p50_ms": b["p50_ms"],
                    "ratio_p50": ci["ratio"], "ratio_lo": ci["lo"], "ratio_hi": ci["hi"], "repeats": ci["n"],
                    "ours_p90_ms": r.get("p90_ms"), "baseline_p90_ms": b.get("p90_ms"),
                    "ratio_p90": r["p90_ms"] / b["p90_ms"] if r.get("p90_ms") and b.get("p90_ms") else None})
    return sorted(out, key=lambda x: (x["model"], x["backend"], x["threads"], x["variant"]))


def pipeline_ratios(budget: list[dict], baseline: str = "mediapipe") -> list[dict]:
    """Full-pipeline p90 ratio ours / baseline per pipeline x backend x threads, for each of our variant kinds."""
    base = {(e["pipeline"], e["backend"], e["threads"]): e for e in budget if e.get("release") == baseline}
    out = []
    for e in budget:
        b = base.get((e["pipeline"], e["backend"], e["threads"]))
        if e.get("release", "ours") != "ours" or b is None or not b["p90_ms"]:
            continue
        out.append({"pipeline": e["pipeline"], "variant": e["variant"], "baseline": b["variant"],
                    "backend": e["backend"], "threads": e["threads"], "ours_p90_ms": e["p90_ms"],
                    "baseline_p90_ms": b["p90_ms"], "ratio_p90": e["p90_ms"] / b["p90_ms"]})
    return sorted(out, key=lambda x: (x["pipeline"], x["backend"], x["threads"], x["variant"]))

