"""Regression power measured on real nightlies: A/A false alarms and a 10 % slowdown of one row caught.

    python research/regression_power_history.py --db reports/history.sqlite [--mode full] [--factor 1.10]
                                               [--last N | --runs A,B,C] [--rows-per-run 0] [--stat p10|p50]
                                               [--json out.json]

Every stored run of the mode (same artifacts: rows of another sha256 are left out by the check itself) is
the "current" run once, judged by the nightly's own check (``harness.history.regression.compare``, the nightly's
alpha, k and per-pass common mode) against the other runs as its baseline (the newest k of them):

* A/A: the run as it was measured; any latency regression is a false alarm (the per-nightly rate, and
  per row);
* slowdown: one ok latency row's repeat medians (and p50) multiplied by ``--factor``, the others as
  measured, the row's verdict read (``--rows-per-run`` rows drawn per run, 0 = all of them).

The runs are real nightlies, so this is the power at the nightly's real configuration (its repeats, its
row count for the Bonferroni split, its machine). Few runs give wide intervals: they are printed (Wilson).
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def slowed(rows: list[dict], i: int, factor: float) -> list[dict]:
    out = copy.deepcopy(rows)
    r = out[i]
    r["repeat_p50_ms"] = [x * factor for x in r.get("repeat_p50_ms") or [r["p50_ms"]]]
    if r.get("repeat_p10_ms"):
        r["repeat_p10_ms"] = [x * factor for x in r["repeat_p10_ms"]]
    r["p50_ms"] = r["p50_ms"] * factor
    return out


def measure(runs: list[dict], k: int, factor: float, rows_per_run: int, alpha: float, seed: int = 0,
            stat: str | None = None) -> dict:
    from harness.history.regression import compare, row_key
    from harness.gate.validate import load_thresholds
    thresholds = load_thresholds()
    rng = np.random.default_rng(seed)
    aa_runs = aa_rows = aa_tests = 0
    caught = tried = 0
    per_run, by_class = [], {}
    for j, cur in enumerate(runs):
        base = [r for i, r in enumerate(runs) if i != j][:k]
        res = compare(cur["rows"], base, thresholds, alpha=alpha, stat=stat)
        lat = [f for f in res["findings"] if f["kind"] == "latency" and "stats" in f]
        alarms = [f for f in lat if f["verdict"] == "regression"]
        aa_runs += bool(alarms)
        aa_rows += len(alarms)
        aa_tests += len(lat)
        tested = {(f["model"], f["variant"], f["backend"], f["threads"]) for f in lat}
        idx = [i for i, r in enumerate(cur["rows"]) if r.get("status") == "ok" and row_key(r) in tested]
        if rows_per_run and len(idx) > rows_per_run:
            idx = sorted(rng.choice(idx, rows_per_run, replace=False).tolist())
        hit = 0
        for i in idx:
            res_s = compare(slowed(cur["rows"], i, factor), base, thresholds, alpha=alpha, stat=stat)
            key = row_key(cur["rows"][i])
            f = next(f for f in res_s["findings"] if f["kind"] == "latency" and
                     (f["model"], f["variant"], f["backend"], f["threads"]) == key)
            hit += f["verdict"] == "regression"
            c = f"{key[2]} t={key[3]}"
            by_class.setdefault(c, [0, 0])
            by_class[c][0] += f["verdict"] == "regression"
            by_class[c][1] += 1
        caught += hit
        tried += len(idx)
        per_run.append({"run_id": cur["run_id"], "baseline": [b["run_id"] for b in base], "latency_rows": len(lat),
                        "false_alarms": [f"{f['variant']} {f['backend']} t={f['threads']} {f['change']}" for f in alarms],
                        "slowed_rows": len(idx), "caught": hit, "per_row_alpha": res["per_row_alpha"]})
        print(f"{cur['run_id']}: {len(lat)} latency rows, A/A alarms {len(alarms)}, "
              f"x{factor:g} caught {hit}/{len(idx)}", flush=True)
    return {"factor": factor, "k": k, "stat": stat or "nightly default", "alpha": alpha, "runs": len(runs),
            "aa_nightlies": [aa_runs, len(runs), wilson(aa_runs, len(runs))],
            "aa_rows": [aa_rows, aa_tests, wilson(aa_rows, aa_tests)],
            "caught": [caught, tried, wilson(caught, tried)], "caught_by_class": by_class, "per_run": per_run}


def noise_table(runs: list[dict], alpha_row: float, k: int, factor: float) -> dict:
    """Per runtime x threads: the median over its rows of the SD of a run's median (normalized log p10 or p50,
    as the check compares) over these runs, and the SD a row may have for a one-row slowdown by ``factor`` to
    be caught 95 % of the time at ``alpha_row`` against k baseline runs (z_alpha + z_0.95 = log(factor) / SE)."""
    import statistics as st

    from harness.history.store import regression
    from harness.history.regression import normalize_by_class, normalize_runs, repeat_medians, repeat_stat, row_key
    stat = repeat_stat([r["rows"] for r in runs])
    maps = [{row_key(x): repeat_medians(x, stat) for x in r["rows"] if x.get("status") == "ok"} for r in runs]
    normed = (normalize_by_class(maps) if regression.CLASS_COMMON_MODE else normalize_runs(maps))[0]  # as the check
    need = math.log(factor) / ((st.NormalDist().inv_cdf(1 - alpha_row) + st.NormalDist().inv_cdf(0.95))
                               * math.sqrt(1 + 1 / k))
    by: dict = {}
    for key in set.intersection(*[set(m) for m in normed]):
        sd = float(np.std([np.median(np.log(m[key])) for m in normed], ddof=1))
        by.setdefault(f"{key[2]} t={key[3]}", []).append(sd)
    rows = {c: {"rows": len(v), "median_sd_pct": round(100 * float(np.median(v)), 2),
                "rows_within_need": int(sum(x <= need for x in v))} for c, v in sorted(by.items())}
    return {"statistic": stat, "need_sd_pct": round(100 * need, 2), "classes": rows,
            "rows_within_need": sum(r["rows_within_need"] for r in rows.values()),
            "rows": sum(r["rows"] for r in rows.values())}


def main(argv=None) -> int:
    from harness.history.store import History
    from harness.history.regression import DEFAULT_ALPHA, DEFAULT_K
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--mode", default="full")
    ap.add_argument("--device", default=None)
    ap.add_argument("--factor", type=float, default=1.10)
    ap.add_argument("--k", type=int, default=DEFAULT_K)
    ap.add_argument("--alpha", type=float, default=DEFAULT_ALPHA)
    ap.add_argument("--rows-per-run", type=int, default=0)
    ap.add_argument("--last", type=int, default=100, help="the newest N stored runs of the mode (same protocol)")
    ap.add_argument("--runs", default=None, help="comma-separated run ids instead of --last (runs of one protocol)")
    ap.add_argument("--stat", choices=("p10", "p50"), default=None,
                    help="per-repeat statistic compared (default: the nightly's, p10 where every run has it)")
    ap.add_argument("--pooled-t", action="store_true", help="the class-pooled t test instead of the bootstrap")
    ap.add_argument("--class-common-mode", action="store_true", help="common mode per runtime x threads")
    ap.add_argument("--protocol-from-p10", action="store_true",
                    help="rows with repeat_p10_ms but no timing_protocol are protocol 2 (runs timed by it before "
                         "rows recorded the field)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    with History(a.db, create=False) as h:
        runs = h.recent(a.last if not a.runs else 1000, mode=a.mode, device=a.device)
    if a.runs:
        want = a.runs.split(",")
        runs = [r for r in runs if r["run_id"] in want]
        if len(runs) != len(want):
            raise SystemExit(f"error: {a.db}: not stored: {sorted(set(want) - {r['run_id'] for r in runs})}")
    if len(runs) < 2:
        raise SystemExit(f"error: {a.db}: {len(runs)} stored {a.mode} run(s); need at least 2")
    import harness.history.regression as regression
    regression.POOLED_T, regression.CLASS_COMMON_MODE = a.pooled_t, a.class_common_mode
    if a.protocol_from_p10:
        for run in runs:
            for r in run["rows"]:
                if r.get("repeat_p10_ms") and "timing_protocol" not in r:
                    r["timing_protocol"] = 2
    res = measure(runs, a.k, a.factor, a.rows_per_run, a.alpha, stat=a.stat)
    n, t, (lo, hi) = res["aa_nightlies"]
    print(f"A/A: {n}/{t} nightlies with a false alarm (95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)")
    n, t, (lo, hi) = res["aa_rows"]
    print(f"A/A per row: {n}/{t} (95 % CI {100 * lo:.2f}-{100 * hi:.2f} %)")
    n, t, (lo, hi) = res["caught"]
    print(f"one row x{a.factor:g} caught: {n}/{t} = {100 * n / max(1, t):.1f} % (95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)")
    for c, (k, t) in sorted(res["caught_by_class"].items()):
        print(f"  {c}: {k}/{t}")
    alpha_row = res["per_run"][0]["per_row_alpha"]
    res["noise"] = noise_table(runs, alpha_row, min(a.k, len(runs) - 1), a.factor)
    nz = res["noise"]
    print(f"a run's median, SD over these runs ({nz['statistic']}); a row needs <= {nz['need_sd_pct']} % for "
          f"x{a.factor:g} to be caught 95 % of the time: {nz['rows_within_need']} of {nz['rows']} rows do")
    for c, r in nz["classes"].items():
        print(f"  {c}: median {r['median_sd_pct']} % ({r['rows_within_need']} of {r['rows']} rows within)")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
