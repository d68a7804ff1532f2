"""The per-repeat statistic and a stored row's run-to-run noise as the regression check
(``harness.history.regression``) defines them, for a caller that compares two stored runs (``harness.compare``):
one choice of statistic (:func:`repeat_stat`: each repeat's p10 when every ok row compared has it, else its p50)
and one noise model (:func:`run_noise` over the history's last ``NOISE_WINDOW`` runs, else the prior
``PRIOR_RUN_SD_PCT``). Pure.

Not divided by the common mode of a pass: the regression check divides it away because it tests one build against
its own past, where a whole-run shift is the machine; two builds compared are allowed to differ everywhere, so
their ratio and the noise around it stay raw.
"""
from __future__ import annotations

import math
import zlib

import numpy as np

from harness.history.findings import drop_changed, row_key
from harness.history.noise import disturbed_runs
from harness.history.regression import NOISE_WINDOW, PRIOR_RUN_SD_PCT, repeat_medians, repeat_stat, run_noise

__all__ = ["NOISE_WINDOW", "PRIOR_RUN_SD_PCT", "pair_log_ratio", "prior_run_sd", "repeat_medians", "repeat_stat",
           "stored_run_sd"]


def stored_run_sd(rows: list[dict], stored_runs: list[dict], stat: str) -> dict:
    """{row key: (SD of a run's median log latency from run to run, or None; the stored runs it is measured on)}
    for each ok row of ``rows``, over ``stored_runs`` (``[{"run_id", "rows"}]``): each stored row's per-repeat
    ``stat``, rows of another artifact or timing protocol than ``rows``' left out (:func:`drop_changed`), runs
    disturbed while they ran left out (:func:`disturbed_runs`), then :func:`run_noise` (None below 3 runs)."""
    runs, _ = drop_changed(rows, stored_runs)
    maps = {run["run_id"]: {row_key(r): repeat_medians(r, stat) for r in run["rows"] if r.get("status") == "ok"}
            for run in runs}
    quiet = [m for i, m in maps.items() if i not in disturbed_runs(maps)]
    out = {}
    for r in rows:
        if r.get("status") != "ok":
            continue
        key = row_key(r)
        hist = [m[key] for m in quiet if m.get(key)]
        out[key] = (run_noise(hist, np.random.default_rng(zlib.crc32(repr(key).encode()))), len(hist))
    return out


def prior_run_sd() -> float:
    """The run-to-run SD (log scale) assumed while the history does not measure a row's: ``PRIOR_RUN_SD_PCT``."""
    return math.log1p(PRIOR_RUN_SD_PCT / 100.0)


def pair_log_ratio(a_ms: list[float], b_ms: list[float]) -> float:
    """One worker's log latency ratio B/A from invokes timed in pairs (A and B back to back, alternating,
    ``harness.release.ab_worker``): the median of the per-pair log ratios. A pair's two invokes share the
    machine's state of that moment, so drift cancels within the pair; an invoke preempted by other work moves
    one pair, not the median. The release A/B's per-worker statistic; its interval is over workers
    (:func:`harness.imports.ratios.ratio_ci`, paired). Pure."""
    a, b = np.asarray(a_ms, dtype=float), np.asarray(b_ms, dtype=float)
    n = min(a.size, b.size)
    if n == 0:
        raise ValueError("pair_log_ratio: no pairs")
    return float(np.median(np.log(b[:n]) - np.log(a[:n])))
