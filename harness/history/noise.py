"""A run's latency noise, for the regression check (``harness.history.regression``): the common mode of a round-robin
pass (all rows, or per runtime x thread count), noise classes and their pooled variance of a run's median, and
runs that something else on the cores disturbed. Pure functions on ``[{row key: per-repeat values (ms)}]``."""
from __future__ import annotations

import math

import numpy as np

PER_REPEAT = True        # normalize each repeat by its own pass's common-mode factor
MIN_COMMON_ROWS = 4      # rows a run shares with the others before its common-mode factor is estimated
PRIOR_DOF = 4            # what a row's class-pooled noise weighs against its own stored runs (row_noise)
MIN_NOISE_DOF = 8        # pooled degrees of freedom of a class's noise before the t test replaces the bootstrap
SPREAD_TOLERANCE = 1.5   # a run's repeats may spread this much more than the stored runs' before it counts
DISTURBED = 4.0          # run_inflation above which a stored run is left out of the latency baseline
MIN_CLASS_ROWS = 4       # rows of one backend x thread count before they get a common-mode factor of their own
def _levels_and_ref(runs: list[dict]) -> tuple[list[dict], dict]:
    """Per run {key: median log latency}; per key the median of those over the runs having it (>= 2)."""
    levels = [{k: float(np.median(np.log(np.asarray(v, dtype=float)))) for k, v in run.items() if len(v)}
              for run in runs]
    by_key: dict = {}
    for lv in levels:
        for k, x in lv.items():
            by_key.setdefault(k, []).append(x)
    return levels, {k: float(np.median(xs)) for k, xs in by_key.items() if len(xs) >= 2}


def common_mode_repeats(runs: list[dict]) -> list[list[float]]:
    """Per run, the common-mode factor of each repeat index (repeat i of every row ran in the same
    round-robin pass): exp(median over rows of log(repeat i) - the row's reference level); [] when
    the run shares fewer than ``MIN_COMMON_ROWS`` rows. What the whole-run shift is tested on. Pure."""
    _levels, ref = _levels_and_ref(runs)
    out = []
    for run in runs:
        rows = {k: np.log(np.asarray(v, dtype=float)) - ref[k] for k, v in run.items() if k in ref and len(v)}
        if len(rows) < MIN_COMMON_ROWS:
            out.append([])
            continue
        n = min(len(v) for v in rows.values())
        out.append([math.exp(float(np.median([v[i] for v in rows.values()]))) for i in range(n)])
    return out


def common_mode_factors(runs: list[dict]) -> list[float]:
    """Common-mode factor of each run: ``runs`` is ``[{row key: per-repeat medians (ms)}]``.

    Level of a row in a run = median of its log repeat medians; reference of a row
    = median of its levels over the runs that have it; a run's log factor = median
    over its rows (those in at least 2 runs) of level - reference, 0 with fewer
    than ``MIN_COMMON_ROWS`` such rows. Returns the factors (not logs). Pure."""
    levels, ref = _levels_and_ref(runs)
    out = []
    for lv in levels:
        d = [x - ref[k] for k, x in lv.items() if k in ref]
        out.append(math.exp(float(np.median(d))) if len(d) >= MIN_COMMON_ROWS else 1.0)
    return out


def normalize_runs(runs: list[dict], per_repeat: bool = PER_REPEAT) -> tuple[list[dict], list[float]]:
    """Each run's repeat medians divided by its common-mode factor (:func:`common_mode_factors`);
    with ``per_repeat``, repeat i of every row by the factor of repeat i (:func:`common_mode_repeats`:
    the rows' i-th repeats ran in the same round-robin pass), repeats past the shortest row by the
    run's factor. Returns (normalized runs, run factors). Pure."""
    factors = common_mode_factors(runs)
    per = common_mode_repeats(runs) if per_repeat else [[] for _ in runs]
    out = []
    for run, f, fr in zip(runs, factors, per):
        out.append({k: [x / (fr[i] if i < len(fr) else f) for i, x in enumerate(v)] for k, v in run.items()})
    return out, factors


def noise_class(key: tuple) -> tuple:
    """Rows whose noise is pooled and whose common mode is shared: one backend at one thread count."""
    return key[2], key[3]


def normalize_by_class(runs: list[dict]) -> tuple[list[dict], dict]:
    """:func:`normalize_runs` per noise class of >= ``MIN_CLASS_ROWS`` rows (a runtime's level moves
    from run to run on its own: measured, ONNX Runtime's 1-thread rows +4-7 % together in one quiet
    nightly), the other rows by the all-rows factors. Returns (normalized runs, {class: per run the
    class's per-repeat common-mode factors}). Pure."""
    normed, _ = normalize_runs(runs)
    by: dict = {}
    for k in set().union(*runs):
        by.setdefault(noise_class(k), []).append(k)
    per_class = {}
    for c, keys in sorted(by.items()):
        if len(keys) < MIN_CLASS_ROWS:
            continue
        sub = [{k: run[k] for k in keys if k in run} for run in runs]
        for out, part in zip(normed, normalize_runs(sub)[0]):
            out.update(part)
        per_class[c] = common_mode_repeats(sub)
    return normed, per_class


def _run_medians(stored: list[dict], k) -> list[float]:
    return [float(np.median(np.log(run[k]))) for run in stored if run.get(k)]


def class_noise(stored: list[dict]) -> dict:
    """{class: (V, dof)}: the variance of a run's median log latency about the row's mean over the stored
    runs, pooled over the class's rows (``stored``: normalized runs, never the one under test). Pure."""
    acc: dict = {}
    for k in set().union(*stored) if stored else ():
        meds = _run_medians(stored, k)
        if len(meds) >= 2:
            ss, dof = acc.get(noise_class(k), (0.0, 0))
            acc[noise_class(k)] = (ss + float(np.sum((np.asarray(meds) - np.mean(meds)) ** 2)), dof + len(meds) - 1)
    return {c: (ss / dof, dof) for c, (ss, dof) in acc.items()}


def row_noise(stored: list[dict], key, pooled: dict) -> tuple[float, int] | None:
    """(V, dof) of one row: its class's pooled variance as a prior worth ``PRIOR_DOF`` degrees of freedom,
    moderated by the row's own spread over the stored runs (rows of one runtime differ: a 0.2 ms file is
    noisier in relative terms than a 2 ms one); None while the class has fewer than ``MIN_NOISE_DOF``. Pure."""
    if pooled.get(noise_class(key), (0, 0))[1] < MIN_NOISE_DOF:
        return None
    v, dof = pooled[noise_class(key)]
    prior = min(PRIOR_DOF, dof)
    meds = _run_medians(stored, key)
    own = len(meds) - 1
    if own < 1:
        return v, prior
    s2 = float(np.var(meds, ddof=1))
    return (prior * v + own * s2) / (prior + own), prior + own


def _spread(run: dict, keys) -> float | None:
    """Median over ``keys`` of each row's median absolute deviation of its log repeats (rows with >= 2)."""
    d = [float(np.median(np.abs(x - np.median(x)))) for k in keys if len(run.get(k) or []) > 1
         for x in [np.log(np.asarray(run[k], dtype=float))]]
    return float(np.median(d)) if d else None


def _inflation(cur: float | None, hist: list) -> float:
    hist = [x for x in hist if x]
    if not cur or not hist or not np.median(hist):
        return 1.0
    ratio = cur / float(np.median(hist))
    return ratio ** 2 if ratio > SPREAD_TOLERANCE else 1.0


def run_inflation(current: dict, stored: list[dict], keys) -> float:
    """How much more a run's repeats disagree than the stored runs' did, as a variance factor: (its spread /
    the stored runs' median spread)^2 when that ratio is above ``SPREAD_TOLERANCE``, else 1 (:func:`_spread`
    over ``keys``, ~120 rows). Something else on the cores while a run ran shows across many rows at once:
    measured, a nightly whose passes 2-3 ran during such a spell had a spread of 2.65 % where the quiet runs had
    0.58-0.67 % (p10). Pure."""
    return _inflation(_spread(current, keys), [_spread(r, keys) for r in stored])


def disturbed_runs(runs: dict) -> set:
    """The ids of ``runs`` ({id: run}, >= 3 of them) whose :func:`run_inflation` against the others is above
    ``DISTURBED``; each run's spread computed once, over the rows of all of them. Pure."""
    if len(runs) < 3:
        return set()
    every = set().union(*runs.values())
    spread = {i: _spread(r, every) for i, r in runs.items()}
    return {i for i in runs if _inflation(spread[i], [spread[j] for j in runs if j != i]) > DISTURBED}


def t_quantile(p: float, dof: int) -> float:
    from scipy.stats import t
    return float(t.ppf(p, dof))
