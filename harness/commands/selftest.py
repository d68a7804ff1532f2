"""``blendbench selftest gate|regression-power``: does the harness catch what it is there to catch?

``gate DIR``: one fp32 ONNX file of an artifact folder mutated on purpose, once per output (``harness.gate.mutation``),
each copy validated by the gate; exit 0 when every mutation is caught and the untouched control passes, else 3.

``regression-power --db URL``: the latency regression check's power on stored nightlies. Every stored run of the
mode is the "current" run once, judged by the nightly's own check (``harness.history.regression.compare``: its
alpha split over the rows, its bootstrap, its per-pass common mode) against the other stored runs (the newest k):
as measured (A/A: any latency regression is a false alarm), then with one ok latency row's repeats multiplied by
the slowdown (``--trials`` such rows in all, drawn evenly over the runs; is that row caught?). The runs are real
nightlies, so this is the power at the nightly's own repeats, row count and machine; few runs give wide
intervals, so every rate has its Wilson 95 % interval. Then what bounds the power: per runtime x threads, the SD
of a run's median over these runs, beside the SD a row may have for the slowdown to be caught 95 % of the time.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

from harness.exitcodes import CLEAN, GATE_FAILURE
from models.errors import BadInput


def register(subparsers) -> None:
    p = subparsers.add_parser("selftest", help="Check that the gate catches mutated files and how often the "
                                               "regression check catches a slowdown.",
                              description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="selftest", metavar="CHECK", required=True)
    g = sub.add_parser("gate", help="Mutate one fp32 ONNX file per output on purpose; the gate must fail each copy.",
                       description=__doc__.split("\n\n")[1] + " A mutation is caught when the gate fails the copy "
                       "on a metric of the output that was changed (for a coefficient: coef_p99 naming it); an "
                       "output no single head convolution feeds is skipped and said so.")
    g.add_argument("dir", help="artifact folder written by `blendbench export` (with an onnx.fp32 variant)")
    g.add_argument("--variant", help="the ONNX fp32 variant to mutate (default: the first with a coefficient "
                                     "output, else the first)")
    g.add_argument("--coefficient", default="jawOpen", help="coefficient whose head channel is scaled (name or index; "
                                                            "default jawOpen)")
    g.add_argument("--factor", type=float, default=1.2, help="scale of the mutated channel (default 1.2)")
    g.add_argument("--amount", type=float, default=0.1, help="rotation mutation: r10 += AMOUNT x r00 (default 0.1)")
    g.add_argument("--n", type=int, default=64, help="held-out samples per set for each validation (default 64)")
    g.add_argument("--seed", type=int, default=7, help="seed of the held-out sets (default 7)")
    g.add_argument("--config", metavar="TOML", help="bounds TOML overriding harness/gate/thresholds.toml key by key")
    g.add_argument("--backend", default="onnxruntime", help="runtime the copies are validated on (default onnxruntime)")
    g.add_argument("--keep", metavar="DIR", help="write the mutated copies here and keep them (default: a temp folder)")
    g.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    r = sub.add_parser("regression-power", help="False alarms and injected slowdowns caught, on stored nightlies.",
                       description=__doc__.split("\n\n")[2])
    r.add_argument("--db", required=True, metavar="URL", help="history database (SQLite path or postgresql:// URL)")
    r.add_argument("--mode", default="full", help="runs of this mode (default full)")
    r.add_argument("--device", help="only this device's runs and rows")
    r.add_argument("--last", type=int, default=100, help="the newest N stored runs of the mode (default 100)")
    r.add_argument("--runs", help="comma-separated run ids instead of --last (runs of one timing protocol)")
    r.add_argument("-k", "--k", type=int, default=None, help="baseline runs per judgement (default: the nightly's)")
    r.add_argument("--alpha", type=float, default=None, help="family-wise alpha per run (default: the nightly's)")
    r.add_argument("--slowdown", "--factor", dest="slowdown", type=float, default=1.10,
                   help="injected slowdown of one row (default 1.10: 10 %% slower)")
    r.add_argument("--trials", type=int, default=0, help="slowed-row trials in all, drawn evenly over the runs "
                                                         "(default 0: every ok latency row of every run)")
    r.add_argument("--seed", type=int, default=0, help="seed of the rows drawn (default 0)")
    r.add_argument("--stat", choices=("p10", "p50"), help="per-repeat statistic compared (default: the nightly's)")
    r.add_argument("--pooled-t", action="store_true", help="the class-pooled t test instead of the bootstrap")
    r.add_argument("--class-common-mode", action="store_true", help="common mode per runtime x threads")
    r.add_argument("--protocol-from-p10", action="store_true",
                   help="rows with repeat_p10_ms but no timing_protocol are protocol 2 (runs timed by it before rows "
                        "recorded the field)")
    r.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")


def run(args: argparse.Namespace) -> int:
    return _gate(args) if args.selftest == "gate" else _power(args)


def _gate(args) -> int:
    from rich.console import Console

    from harness.gate.mutation import gate_selftest, selftest_table
    from models.jsonsafe import json_clean
    if args.n < 1:
        raise BadInput(f"--n {args.n}: must be at least 1")
    console = Console(stderr=True)
    with tempfile.TemporaryDirectory(prefix="bb-selftest-") as tmp:
        res = gate_selftest(args.dir, args.keep or tmp, variant=args.variant, coefficient=args.coefficient,
                            factor=args.factor, amount=args.amount, n=args.n, seed=args.seed, config=args.config,
                            backends=(args.backend,), progress=lambda msg: console.print(f"  {msg}"))
    print(selftest_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(json_clean(res), indent=1))
    return CLEAN if res["passed"] else GATE_FAILURE


# ---------------------------------------------------------------- regression power

def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of k hits in n trials."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def slowed(rows: list[dict], i: int, factor: float) -> list[dict]:
    """The rows with row i's repeats (p50, p10) and p50 multiplied by ``factor``."""
    out = copy.deepcopy(rows)
    r = out[i]
    r["repeat_p50_ms"] = [x * factor for x in r.get("repeat_p50_ms") or [r["p50_ms"]]]
    if r.get("repeat_p10_ms"):
        r["repeat_p10_ms"] = [x * factor for x in r["repeat_p10_ms"]]
    r["p50_ms"] = r["p50_ms"] * factor
    return out


def _latency(res: dict) -> list[dict]:
    return [f for f in res["findings"] if f["kind"] == "latency" and "stats" in f]


def measure_power(runs: list[dict], k: int, alpha: float, factor: float, trials: int = 0, seed: int = 0,
                  stat: str | None = None, progress=None) -> dict:
    """A/A false alarms and one-row slowdowns caught, each stored run judged against the others (module docstring)."""
    from harness.gate.bounds import load_thresholds
    from harness.history.regression import compare, row_key
    thresholds, rng, tick = load_thresholds(), np.random.default_rng(seed), progress or (lambda _m: None)
    aa_runs = aa_rows = aa_tests = caught = tried = 0
    per_run, by_class = [], {}
    for j, cur in enumerate(runs):
        base = [r for i, r in enumerate(runs) if i != j][:k]
        res = compare(cur["rows"], base, thresholds, alpha=alpha, stat=stat)
        lat = _latency(res)
        alarms = [f for f in lat if f["verdict"] == "regression"]
        aa_runs, aa_rows, aa_tests = aa_runs + bool(alarms), aa_rows + len(alarms), aa_tests + len(lat)
        tested = {(f["model"], f["variant"], f["backend"], f["threads"]) for f in lat}
        idx = [i for i, r in enumerate(cur["rows"]) if r.get("status") == "ok" and row_key(r) in tested]
        want = trials // len(runs) + (j < trials % len(runs)) if trials else len(idx)
        if len(idx) > want:
            idx = sorted(rng.choice(idx, want, replace=False).tolist())
        hit = 0
        for i in idx:
            key = row_key(cur["rows"][i])
            f = next(f for f in _latency(compare(slowed(cur["rows"], i, factor), base, thresholds, alpha=alpha,
                                                 stat=stat))
                     if (f["model"], f["variant"], f["backend"], f["threads"]) == key)
            hit += f["verdict"] == "regression"
            c = by_class.setdefault(f"{key[2]} t={key[3]}", [0, 0])
            c[0], c[1] = c[0] + (f["verdict"] == "regression"), c[1] + 1
        caught, tried = caught + hit, tried + len(idx)
        per_run.append({"run_id": cur["run_id"], "baseline": [b["run_id"] for b in base], "latency_rows": len(lat),
                        "false_alarms": [f"{f['variant']} {f['backend']} t={f['threads']} {f['change']}"
                                         for f in alarms],
                        "slowed_rows": len(idx), "caught": hit, "per_row_alpha": res["per_row_alpha"],
                        "statistic": res.get("statistic")})
        tick(f"{cur['run_id']}: {len(lat)} latency rows, A/A alarms {len(alarms)}, x{factor:g} caught {hit}/{len(idx)}")
    return {"factor": factor, "k": k, "alpha": alpha, "runs": len(runs), "aa_runs": [aa_runs, len(runs)],
            "aa_rows": [aa_rows, aa_tests], "caught": [caught, tried], "caught_by_class": by_class,
            "per_run": per_run}


def noise_table(runs: list[dict], alpha_row: float, k: int, factor: float) -> dict:
    """Per runtime x threads: the median over its rows of the SD of a run's median (normalized log statistic, as
    the check compares) over these runs, and the SD a row may have for a one-row slowdown by ``factor`` to be
    caught 95 % of the time at ``alpha_row`` against k baseline runs (z_alpha + z_0.95 = log(factor) / SE)."""
    from harness.history import regression
    stat = regression.repeat_stat([r["rows"] for r in runs])
    maps = [{regression.row_key(x): regression.repeat_medians(x, stat) for x in r["rows"] if x.get("status") == "ok"}
            for r in runs]
    maps = [{key: v for key, v in m.items() if v} for m in maps]
    normed = (regression.normalize_by_class(maps) if regression.CLASS_COMMON_MODE
              else regression.normalize_runs(maps))[0]
    z = statistics.NormalDist().inv_cdf
    need = math.log(factor) / ((z(1 - alpha_row) + z(0.95)) * math.sqrt(1 + 1 / max(1, k)))
    by: dict = {}
    for key in set.intersection(*[set(m) for m in normed]) if normed else ():
        sd = float(np.std([np.median(np.log(m[key])) for m in normed], ddof=1))
        by.setdefault(f"{key[2]} t={key[3]}", []).append(sd)
    classes = {c: {"rows": len(v), "median_sd_pct": round(100 * float(np.median(v)), 2),
                   "rows_within_need": int(sum(x <= need for x in v))} for c, v in sorted(by.items())}
    return {"statistic": stat, "need_sd_pct": round(100 * need, 2), "classes": classes,
            "rows_within_need": sum(c["rows_within_need"] for c in classes.values()),
            "rows": sum(c["rows"] for c in classes.values())}


def _rate_row(label: str, k: int, n: int, digits: int = 1) -> str:
    lo, hi = wilson(k, n)
    rate = "-" if n == 0 else f"{100 * k / n:.{digits}f} %"
    return f"| {label} | {k} / {n} | {rate} | {100 * lo:.{digits}f}–{100 * hi:.{digits}f} % |"


def power_table(res: dict, source: str) -> str:
    """Markdown: the rates with their intervals, per class, then the noise table. Pure."""
    first = res["per_run"][0]
    x = f"x{res['factor']:g}"
    lines = [f"regression power on {res['runs']} stored runs of {source}: each judged by the nightly's check "
             f"(harness.history.regression.compare; alpha {res['alpha']:g} per run, {first['per_row_alpha']:.2g} per "
             f"row; {first.get('statistic') or 'per repeat'}) against the other runs, k = {res['k']}; then one ok "
             f"latency row at a time {x} slower", "",
             "| measure | hits / trials | rate | 95 % interval (Wilson) |", "|---|---:|---:|---:|",
             _rate_row("A/A: runs with a false alarm", *res["aa_runs"], 0),
             _rate_row("A/A: row tests with a false alarm", *res["aa_rows"], 2),
             _rate_row(f"one row {x} caught", *res["caught"])]
    lines += [_rate_row(f"one row {x} caught: {c}", *kn) for c, kn in sorted(res["caught_by_class"].items())]
    nz = res.get("noise")
    if nz:
        lines += ["", f"What bounds it: the SD of a run's median over these runs (normalized log {nz['statistic']}, "
                      f"as the check compares); for {x} to be caught 95 % of the time a row may have at most "
                      f"{nz['need_sd_pct']} %: {nz['rows_within_need']} of {nz['rows']} rows do.", "",
                  "| runtime x threads | rows | median SD of a run's median | rows within |", "|---|---:|---:|---:|"]
        lines += [f"| {c} | {r['rows']} | {r['median_sd_pct']:.2f} % | {r['rows_within_need']} |"
                  for c, r in nz["classes"].items()]
    return "\n".join(lines)


def _stored_runs(args) -> list[dict]:
    from harness.history.store import History
    with History(args.db, create=False) as h:
        runs = h.recent(args.last if not args.runs else 1000, mode=args.mode, device=args.device)
    if args.runs:
        want = [x.strip() for x in args.runs.split(",") if x.strip()]
        missing = sorted(set(want) - {r["run_id"] for r in runs})
        if missing:
            raise BadInput(f"{args.db}: no stored {args.mode} run {', '.join(missing)}")
        runs = [r for r in runs if r["run_id"] in want]
    if len(runs) < 2:
        raise BadInput(f"{args.db}: {len(runs)} stored {args.mode} run(s); the measurement needs at least 2")
    if args.protocol_from_p10:
        for run_ in runs:
            for r in run_["rows"]:
                if r.get("repeat_p10_ms") and "timing_protocol" not in r:
                    r["timing_protocol"] = 2
    return runs


def _power(args) -> int:
    from harness.history import regression
    from models.jsonsafe import json_clean
    k = regression.DEFAULT_K if args.k is None else args.k
    alpha = regression.DEFAULT_ALPHA if args.alpha is None else args.alpha
    if k < 1 or args.trials < 0 or args.last < 1:
        raise BadInput("-k and --last must be at least 1, --trials at least 0")
    if not 0 < alpha < 1 or args.slowdown <= 1:
        raise BadInput(f"--alpha {alpha:g} must be in (0, 1) and --slowdown {args.slowdown:g} above 1")
    runs = _stored_runs(args)
    saved = regression.POOLED_T, regression.CLASS_COMMON_MODE
    regression.POOLED_T, regression.CLASS_COMMON_MODE = args.pooled_t, args.class_common_mode
    try:
        res = measure_power(runs, k, alpha, args.slowdown, args.trials, args.seed, args.stat,
                            progress=lambda msg: print(f"  {msg}", file=sys.stderr, flush=True))
        res["noise"] = noise_table(runs, res["per_run"][0]["per_row_alpha"], min(k, len(runs) - 1), args.slowdown)
    finally:
        regression.POOLED_T, regression.CLASS_COMMON_MODE = saved
    res["method"] = {"pooled_t": args.pooled_t, "class_common_mode": args.class_common_mode, "stat": args.stat}
    print(power_table(res, args.db))
    if args.json:
        Path(args.json).write_text(json.dumps(json_clean(res), indent=1))
    return CLEAN
