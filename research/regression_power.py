"""Measure the regression check: A/A false-alarm rate and detection of a 10 % slowdown of one row,
at the nightly's real configuration (its repeats per row, its latency row count for the Bonferroni
split, k = 5 baseline runs, per-pass common-mode normalization).

    python research/regression_power.py [--artifacts artifacts] [--runs 6] [--repeats 12] [--json out.json]
    python research/regression_power.py --from-json out.json --trial-repeats 3 --rows 75

Measurements are real and go through the harness's own bench path
(``harness.timing.bench.run_bench``: one worker subprocess per repeat, repeats
interleaved round-robin). Each of ``--runs`` runs times, with 1 thread, the
variant under test (default ``<model>.onnx.fp32``) on ONNX Runtime, the other
variants of ``COMMON_VARIANTS`` on ONNX Runtime / LiteRT (the rows a run's
common-mode factor is estimated from, as in a nightly), and, interleaved with
them, the ONNX variants on ``Slowed``, a test-only backend wrapper that makes
every call take ``FACTOR`` (1.10) times as long as the engine call it wraps.

The runs are then judged exactly as ``blendbench nightly`` judges a row
(``harness.history.regression.latency_test``, per-row alpha = family alpha / rows),
without and with the common-mode normalization of
``harness.history.regression.normalize_runs`` (every run's rows divided by the median
over its rows of their level relative to the other runs; for the slowed trial
the slowed row replaces the plain one in the current run, so the factor sees
the slowdown as a nightly would):

* sequential trials: run j against the runs before it (baseline = the last k,
  run-to-run noise from all of them), the plain run (A/A: same artifact twice)
  and the slowed run of the same moment;
* resampled trials: ``--trials`` draws of a current run and k baseline runs
  from the measured runs, repeats resampled within each run by round-robin
  pass (repeat i of every row of a run ran in the same pass, so rows are
  resampled together), to get rates with tight intervals from the same
  measured noise.

Prints the rates with Wilson 95 % intervals; ``--json`` also writes them.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from harness.backends.onnxruntime_backend import OnnxRuntimeBackend  # noqa: E402

FACTOR = 1.10
METHOD = "bootstrap"  # --method: harness.history.regression.latency_test's
PER_PASS = True       # --normalize pass (each round-robin pass by its own factor) or run (one factor per run)
# variants exported when no artifacts are given: the one under test plus the common-mode rows
COMMON_VARIANTS = "onnx.fp32,onnx.int8-dynamic,tflite.fp32,tflite.fp16,tflite.int8-dynamic"
PROTOCOL = {"warmup_runs": 10, "warmup_s": 0.05, "min_runs": 100, "min_s": 0.15, "block": 20, "max_s": 5.0}


def _spin_until(t_end: float) -> None:
    while time.perf_counter() < t_end:
        pass


class Slowed(OnnxRuntimeBackend):
    """Test-only: ONNX Runtime with every call stretched to FACTOR x its own duration."""
    name = "onnxruntime-slowed"

    def run(self, inputs):
        t0 = time.perf_counter()
        out = super().run(inputs)
        _spin_until(t0 + (time.perf_counter() - t0) * FACTOR)
        return out

    def bare(self, inputs):
        inner = super().bare(inputs)

        def call():
            t0 = time.perf_counter()
            out = inner()
            _spin_until(t0 + (time.perf_counter() - t0) * FACTOR)
            return out
        return call


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def variant_dir(artifacts: Path | None, model: str, variant: str | None,
                work: Path) -> tuple[Path, str, dict | None]:
    """A folder with the variant under test and the other ``COMMON_VARIANTS`` (exported here when
    no artifacts are given), the name under test, and the {model: ModelSpec} to bench with when
    the shipped weights are missing."""
    import dataclasses

    from quantization.manifest import load_manifest
    from quantization.variants import select

    specs = None
    if artifacts is None or not (artifacts / "manifest.json").is_file():
        import torch

        from models.registry import get_model
        from quantization.export import export_all

        artifacts = work / "export"
        ckpt = None
        spec = get_model(model)
        if spec.weights is not None and not spec.weights.is_file():
            # latency depends on the architecture, not the weight values: time a seeded init
            torch.manual_seed(0)
            ckpt = work / "random-init.pt"
            torch.save({"model": spec.build().state_dict()}, ckpt)
            print(f"{spec.weights}: not there; timing the {model} architecture with seeded random weights")
            specs = {model: dataclasses.replace(spec, weights=ckpt)}
        print(f"exporting {model} {COMMON_VARIANTS} to {artifacts} ...", flush=True)
        export_all(artifacts, [model], checkpoint=ckpt, variants=COMMON_VARIANTS, calib_n=64, progress=False)
    manifest = load_manifest(artifacts)
    name = variant or f"{model}.onnx.fp32"
    keep = {v.name(model) for v in select(COMMON_VARIANTS)} | {name}
    chosen = [v for v in manifest["variants"] if v["name"] in keep and v["model"] == model]
    if name not in {v["name"] for v in chosen}:
        raise SystemExit(f"{artifacts}/manifest.json: no variant {name!r} "
                         f"(have: {', '.join(v['name'] for v in manifest['variants'])})")
    out = work / "sel"
    for v in chosen:
        (out / v["path"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(artifacts / v["path"], out / v["path"])
    (out / "manifest.json").write_text(json.dumps({**manifest, "variants": chosen}))
    return out, name, specs


def measure(art: Path, name: str, runs: int, repeats: int, slowed_cls, specs: dict | None = None):
    """Per run: {row label: per-repeat medians} of the plain rows, and the slowed row of ``name``."""
    from harness.timing.bench import run_bench

    plain, slow = [], []
    for i in range(runs):
        t0 = time.perf_counter()
        res = run_bench(art, backends=["onnxruntime", "litert", slowed_cls], threads=(1,), repeats=repeats,
                        progress=False, accuracy=False, protocol=PROTOCOL, models=specs)
        rows = {}
        for r in res["rows"]:
            if r["status"] != "ok":
                raise SystemExit(f"run {i + 1}: {r['variant']} on {r['backend']} failed: {r['reason']}")
            rows[f"{r['variant']}|{r['backend']}"] = r["repeat_p50_ms"]
        slow.append(rows[f"{name}|{slowed_cls.name}"])
        plain.append({k: v for k, v in rows.items() if not k.endswith(f"|{slowed_cls.name}")})
        q = plain[-1][f"{name}|onnxruntime"]
        print(f"run {i + 1}/{runs}: {len(plain[-1])} rows; {name} p50 {np.median(q):.4f} ms, slowed "
              f"{np.median(slow[-1]):.4f} ms (x{np.median(slow[-1]) / np.median(q):.3f}), "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return plain, slow


def _test(cur_run: dict, hist_runs: list[dict], key: str, k: int, alpha_row: float, seed: int,
          common_mode: bool) -> tuple[bool, bool]:
    """(the row under test flagged, the common-mode row flagged) as ``harness.history.regression.compare`` does."""
    from harness.history.regression import common_mode_repeats, latency_test, normalize_runs

    runs = [cur_run] + hist_runs
    cm_flag = False
    if common_mode:
        cm = common_mode_repeats(runs)
        runs, _ = normalize_runs(runs, per_repeat=PER_PASS)
        cm_flag = latency_test(cm[0], cm[1:k + 1], cm[1:], alpha_row, seed=seed)["verdict"] == "regression"
    cur, hist = runs[0][key], [r[key] for r in runs[1:]]
    return latency_test(cur, hist[:k], hist, alpha_row, seed=seed, method=METHOD)["verdict"] == "regression", cm_flag


def judge(plain, slow, key, k, alpha_row, trials, seed, common_mode, trial_repeats=None, synthetic=False):
    """Sequential and resampled trials; ``synthetic``: the slowed row is the plain row's own repeats x FACTOR
    (an exact slowdown on the measured noise) instead of the wrapper's measured repeats."""
    if synthetic:
        slow = [[x * FACTOR for x in run[key]] for run in plain]
    from harness.history.regression import NOISE_WINDOW

    seq = {"aa": [], "slow": [], "aa_cm": []}
    for j in range(1, len(plain)):
        hist = plain[max(0, j - NOISE_WINDOW):j][::-1]
        aa, aa_cm = _test(plain[j], hist, key, k, alpha_row, j, common_mode)
        seq["aa"].append(aa)
        seq["aa_cm"].append(aa_cm)
        seq["slow"].append(_test({**plain[j], key: slow[j]}, hist, key, k, alpha_row, j, common_mode)[0])
    rng = np.random.default_rng(seed)
    res = {"aa": [], "slow": [], "aa_cm": []}
    kk = min(k, len(plain) - 1)

    def boot_run(run: dict) -> dict:
        # repeat i of every row ran in the same round-robin pass: resample passes, not values; a nightly
        # has trial_repeats of them (drawn without replacement, as distinct passes)
        n = min(len(v) for v in run.values())
        m = min(n, trial_repeats or n)
        idx = rng.choice(n, size=m, replace=False) if trial_repeats else rng.integers(0, n, size=n)
        return {r: [v[i] for i in idx] for r, v in run.items()}
    for t in range(trials):
        j = int(rng.integers(len(plain)))
        others = [i for i in rng.permutation(len(plain)) if i != j]
        hist = [boot_run(plain[i]) for i in others[:NOISE_WINDOW]]
        cur = boot_run({**plain[j], "__slow__": slow[j]})
        slowed = {**cur, key: cur["__slow__"]}
        cur.pop("__slow__")
        slowed.pop("__slow__")
        aa, aa_cm = _test(cur, hist, key, kk, alpha_row, t, common_mode)
        res["aa"].append(aa)
        res["aa_cm"].append(aa_cm)
        res["slow"].append(_test(slowed, hist, key, kk, alpha_row, t, common_mode)[0])
    return seq, res


def noise_summary(plain: list[dict], key: str) -> dict:
    """Within-run and run-level spread of the row under test, raw and common-mode normalized."""
    from harness.history.regression import normalize_runs

    out = {}
    normed, factors = normalize_runs(plain, per_repeat=PER_PASS)
    for label, runs in (("raw", plain), ("normalized", normed)):
        logs = [np.log(np.asarray(r[key])) for r in runs]
        within = float(np.median([np.std(x, ddof=1) for x in logs])) if all(len(x) > 1 for x in logs) else None
        levels = np.array([np.median(x) for x in logs])
        out[label] = {"within_run_sd_pct": None if within is None else round(100 * within, 2),
                      "run_level_sd_pct": round(100 * float(np.std(levels, ddof=1)), 2) if len(levels) > 1 else None}
    out["common_mode_factors"] = [round(f, 4) for f in factors]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--artifacts", type=Path, default=REPO / "artifacts",
                   help="artifact folder with manifest.json (default: artifacts/; exported to a temp dir if absent)")
    p.add_argument("--model", default="blendshapes", help="model to export when there are no artifacts")
    p.add_argument("--variant", help="variant name (default: <model>.onnx.fp32)")
    p.add_argument("--runs", type=int, default=6, help="measured runs (default: 6)")
    p.add_argument("--repeats", type=int, default=12, help="repeats measured per run (default: 12)")
    p.add_argument("--trial-repeats", type=int, default=3,
                   help="repeats per row in a judged trial: the nightly's default (default: 3)")
    p.add_argument("-k", type=int, default=5, help="baseline runs (default: 5, as nightly)")
    p.add_argument("--alpha", type=float, default=0.05, help="family-wise alpha per nightly (default: 0.05)")
    p.add_argument("--rows", type=int, default=75,
                   help="latency rows a nightly splits alpha over: 74 ok rows + the common-mode row of nightly "
                        "20261212T124756Z-d9f0 (default: 75)")
    p.add_argument("--trials", type=int, default=2000, help="resampled trials (default: 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="also write the numbers (and the measured per-repeat medians) here")
    p.add_argument("--from-json", type=Path, help="judge the samples of an earlier --json again, measuring nothing")
    p.add_argument("--synthetic", action="store_true",
                   help="slow the row by exactly FACTOR on its own measured repeats (the spin-wait wrapper's "
                        "extra time is not exact under load: it measured x1.21 for a x1.10 setting)")
    p.add_argument("--factor", type=float, default=1.10, help="injected slowdown (default 1.10)")
    p.add_argument("--method", choices=("bootstrap", "pooled"), default="bootstrap",
                   help="latency_test method (default: bootstrap, the nightly's)")
    p.add_argument("--normalize", choices=("pass", "run"), default="pass",
                   help="common-mode factor per round-robin pass (as nightly) or one per run (default: pass)")
    args = p.parse_args(argv)
    global PER_PASS, FACTOR, METHOD
    PER_PASS = args.normalize == "pass"
    METHOD = args.method
    FACTOR = args.factor
    if args.runs < 3:
        raise SystemExit("--runs must be >= 3 (run-to-run noise needs 3 stored runs)")

    t0 = time.perf_counter()
    if args.from_json:
        prev = json.loads(args.from_json.read_text())
        name, plain, slow = prev["variant"], prev["samples"]["plain"], prev["samples"]["slowed"]
        args.runs, args.repeats = len(plain), len(slow[0])
    else:
        import regression_power  # this file as a module, so worker subprocesses can import the wrapper

        with tempfile.TemporaryDirectory(prefix="bb-power-") as tmp:
            art, name, specs = variant_dir(args.artifacts, args.model, args.variant, Path(tmp))
            print(f"measuring {name} on onnxruntime, 1 thread, with the common-mode rows: {args.runs} runs x "
                  f"{args.repeats} repeats, plain and x{FACTOR} wrapper interleaved", flush=True)
            plain, slow = measure(art, name, args.runs, args.repeats, regression_power.Slowed, specs)
    key = f"{name}|onnxruntime"
    noise = noise_summary(plain, key)
    injected = float(np.median([np.median(s) / np.median(q[key]) for s, q in zip(slow, plain)]))
    out = {"variant": name, "runs": args.runs, "repeats": args.repeats, "trial_repeats": args.trial_repeats,
           "factor": FACTOR, "k": args.k, "alpha_family": args.alpha,
           "rows": args.rows, "normalize": args.normalize, "common_mode_rows": sorted(plain[0]), "noise": noise,
           "measured_slowdown": round(injected, 4), "samples": {"plain": plain, "slowed": slow}, "settings": {}}
    for label in ("raw", "normalized"):
        print(f"noise ({label}): within-run SD of repeat medians {noise[label]['within_run_sd_pct']} %, "
              f"SD of run levels {noise[label]['run_level_sd_pct']} %")
    print(f"common-mode factors per run: {noise['common_mode_factors']} over {len(plain[0])} rows; "
          f"the wrapper measured x{injected:.3f}")
    # one row alone (the A/A experiment as such), then one row of a nightly that splits alpha over its rows
    for common_mode in (False, True):
        for setting, n_rows in (("one row", 1), (f"nightly of {args.rows} rows", args.rows)):
            alpha_row = args.alpha / n_rows
            seq, res = judge(plain, slow, key, args.k, alpha_row, args.trials, args.seed, common_mode,
                             args.trial_repeats, args.synthetic)
            title = f"{setting}, {'common-mode normalized' if common_mode else 'raw'}"
            cur = out["settings"][title] = {"alpha_row": alpha_row, "common_mode": common_mode}
            print(f"-- {title}: per-row alpha {alpha_row:.4g}")
            kinds = [("aa", "A/A false alarms"), ("slow", f"{FACTOR - 1:.0%} slowdown caught")]
            if common_mode:
                kinds.append(("aa_cm", "A/A common-mode alarms"))
            for kind, label in kinds:
                for src, data in (("sequential", seq[kind]), ("resampled", res[kind])):
                    k, n = sum(data), len(data)
                    lo, hi = wilson(k, n)
                    cur[f"{kind}_{src}"] = {"hits": k, "trials": n, "rate": k / n if n else None, "ci95": [lo, hi]}
                    print(f"   {label:24s} {src:10s}: {k:4d}/{n:<4d} = {100 * k / max(n, 1):5.1f} %  "
                          f"(95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)")
            fa, det = cur["aa_resampled"]["rate"], cur["slow_resampled"]["rate"]
            print(f"   => A/A false-alarm rate {100 * fa:.2f} %, {FACTOR - 1:.0%} slowdown detection {100 * det:.1f} %"
                  + (f"; whole nightly false alarm <= {min(1.0, n_rows * fa):.1%} (Bonferroni)"
                     if n_rows > 1 else ""))
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"({args.runs} runs x {args.repeats} repeats measured, trials of {args.trial_repeats} repeats, "
          f"k={args.k}, {out['seconds']:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
