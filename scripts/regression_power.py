"""Measure the regression check: A/A false-alarm rate and detection of a 15 % slowdown.

    python scripts/regression_power.py [--artifacts artifacts] [--runs 6] [--repeats 20] [--json out.json]

Measurements are real and go through the harness's own bench path
(``harness.bench.run_bench``: one worker subprocess per repeat, repeats
interleaved round-robin): each of ``--runs`` runs times one variant (default
``<model>.onnx.fp32``) on ONNX Runtime with 1 thread, ``--repeats`` times, and,
interleaved with it, the same file on ``Slowed15``, a test-only backend wrapper
that makes every call take 15 % longer than the engine call it wraps.

The runs are then judged exactly as ``blendbench nightly`` judges a row
(``harness.regression.latency_test``, per-row alpha = family alpha / rows):

* sequential trials: run j against the runs before it (baseline = the last k,
  run-to-run noise from all of them), the plain run (A/A: same artifact twice)
  and the slowed run of the same moment;
* resampled trials: ``--trials`` draws of a current run and k baseline runs
  from the measured runs, repeats resampled within each run, to get rates with
  tight intervals from the same measured noise.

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

FACTOR = 1.15
PROTOCOL = {"warmup_runs": 10, "warmup_s": 0.05, "min_runs": 100, "min_s": 0.15, "block": 20, "max_s": 5.0}


def _spin_until(t_end: float) -> None:
    while time.perf_counter() < t_end:
        pass


class Slowed15(OnnxRuntimeBackend):
    """Test-only: ONNX Runtime with every call stretched to 1.15 x its own duration."""
    name = "onnxruntime-slow15"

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


def single_variant_dir(artifacts: Path | None, model: str, variant: str | None,
                       work: Path) -> tuple[Path, str, dict | None]:
    """A folder holding one ONNX variant and its manifest (exported here when no artifacts are given),
    its name, and the {model: ModelSpec} to bench it with when the shipped weights are missing."""
    import dataclasses

    from quantization.manifest import load_manifest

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
        print(f"exporting {model} onnx.fp32 to {artifacts} ...", flush=True)
        export_all(artifacts, [model], checkpoint=ckpt, variants="onnx.fp32", progress=False)
    manifest = load_manifest(artifacts)
    name = variant or f"{model}.onnx.fp32"
    chosen = [v for v in manifest["variants"] if v["name"] == name]
    if not chosen:
        raise SystemExit(f"{artifacts}/manifest.json: no variant {name!r} "
                         f"(have: {', '.join(v['name'] for v in manifest['variants'])})")
    out = work / "one"
    (out / chosen[0]["path"]).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(artifacts / chosen[0]["path"], out / chosen[0]["path"])
    (out / "manifest.json").write_text(json.dumps({**manifest, "variants": chosen}))
    return out, name, specs


def measure(art: Path, runs: int, repeats: int, slowed_cls, specs: dict | None = None):
    """Per-repeat medians of ``runs`` runs: (plain, slowed), each a list of runs."""
    from harness.bench import run_bench

    plain, slow = [], []
    for i in range(runs):
        t0 = time.perf_counter()
        res = run_bench(art, backends=["onnxruntime", slowed_cls], threads=(1,), repeats=repeats,
                        progress=False, accuracy=False, protocol=PROTOCOL, models=specs)
        by_backend = {r["backend"]: r for r in res["rows"]}
        for b in ("onnxruntime", slowed_cls.name):
            if by_backend[b]["status"] != "ok":
                raise SystemExit(f"run {i + 1}: {b} failed: {by_backend[b]['reason']}")
        plain.append(by_backend["onnxruntime"]["repeat_p50_ms"])
        slow.append(by_backend[slowed_cls.name]["repeat_p50_ms"])
        print(f"run {i + 1}/{runs}: plain p50 {np.median(plain[-1]):.4f} ms, slowed {np.median(slow[-1]):.4f} ms "
              f"(x{np.median(slow[-1]) / np.median(plain[-1]):.3f}), {time.perf_counter() - t0:.0f} s", flush=True)
    return plain, slow


def judge(plain, slow, k, alpha_row, trials, seed):
    from harness.regression import NOISE_WINDOW, latency_test

    seq = {"aa": [], "slow": []}
    for j in range(1, len(plain)):
        hist = plain[max(0, j - NOISE_WINDOW):j][::-1]
        base = hist[:k]
        seq["aa"].append(latency_test(plain[j], base, hist, alpha_row, seed=j)["verdict"] == "regression")
        seq["slow"].append(latency_test(slow[j], base, hist, alpha_row, seed=j)["verdict"] == "regression")
    rng = np.random.default_rng(seed)
    res = {"aa": [], "slow": []}
    kk = min(k, len(plain) - 1)
    for t in range(trials):
        j = int(rng.integers(len(plain)))
        others = [i for i in rng.permutation(len(plain)) if i != j]
        boot = lambda xs: list(rng.choice(xs, size=len(xs), replace=True))  # noqa: E731
        hist = [boot(plain[i]) for i in others[:NOISE_WINDOW]]
        base = hist[:kk]
        res["aa"].append(latency_test(boot(plain[j]), base, hist, alpha_row, seed=t)["verdict"] == "regression")
        res["slow"].append(latency_test(boot(slow[j]), base, hist, alpha_row, seed=t)["verdict"] == "regression")
    return seq, res


def noise_summary(plain: list[list[float]]) -> dict:
    logs = [np.log(np.asarray(p)) for p in plain]
    within = float(np.median([np.std(x, ddof=1) for x in logs])) if all(len(x) > 1 for x in logs) else None
    levels = np.array([np.median(x) for x in logs])
    return {"within_run_sd_pct": None if within is None else round(100 * within, 2),
            "run_level_sd_pct": round(100 * float(np.std(levels, ddof=1)), 2) if len(levels) > 1 else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--artifacts", type=Path, default=REPO / "artifacts",
                   help="artifact folder with manifest.json (default: artifacts/; exported to a temp dir if absent)")
    p.add_argument("--model", default="blendshapes", help="model to export when there are no artifacts")
    p.add_argument("--variant", help="variant name (default: <model>.onnx.fp32)")
    p.add_argument("--runs", type=int, default=6, help="measured runs (default: 6)")
    p.add_argument("--repeats", type=int, default=20, help="repeats per run (default: 20)")
    p.add_argument("-k", type=int, default=5, help="baseline runs (default: 5, as nightly)")
    p.add_argument("--alpha", type=float, default=0.05, help="family-wise alpha per nightly (default: 0.05)")
    p.add_argument("--rows", type=int, default=24,
                   help="latency rows in a nightly the alpha is split over (default: 24)")
    p.add_argument("--trials", type=int, default=2000, help="resampled trials (default: 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="also write the numbers (and the measured per-repeat medians) here")
    p.add_argument("--from-json", type=Path, help="judge the samples of an earlier --json again, measuring nothing")
    args = p.parse_args(argv)
    if args.runs < 3:
        raise SystemExit("--runs must be >= 3 (run-to-run noise needs 3 stored runs)")

    t0 = time.perf_counter()
    if args.from_json:
        prev = json.loads(args.from_json.read_text())
        name, plain, slow = prev["variant"], prev["samples"]["plain"], prev["samples"]["slowed"]
        args.runs, args.repeats = len(plain), len(plain[0])
    else:
        import regression_power  # this file as a module, so worker subprocesses can import the wrapper

        with tempfile.TemporaryDirectory(prefix="bb-power-") as tmp:
            art, name, specs = single_variant_dir(args.artifacts, args.model, args.variant, Path(tmp))
            print(f"measuring {name} on onnxruntime, 1 thread: {args.runs} runs x {args.repeats} repeats, "
                  f"plain and x{FACTOR} wrapper interleaved", flush=True)
            plain, slow = measure(art, args.runs, args.repeats, regression_power.Slowed15, specs)
    noise = noise_summary(plain)
    injected = float(np.median([np.median(s) / np.median(q) for s, q in zip(slow, plain)]))
    out = {"variant": name, "runs": args.runs, "repeats": args.repeats, "k": args.k, "alpha_family": args.alpha,
           "rows": args.rows, "noise": noise, "measured_slowdown": round(injected, 4),
           "samples": {"plain": plain, "slowed": slow}, "settings": {}}
    print(f"noise: within-run SD of repeat medians {noise['within_run_sd_pct']} %, SD of run levels "
          f"{noise['run_level_sd_pct']} %; the wrapper measured x{injected:.3f}")
    # one row alone (the A/A experiment as such), then one row of a nightly that splits alpha over its rows
    for setting, n_rows in (("one row", 1), (f"nightly of {args.rows} rows", args.rows)):
        alpha_row = args.alpha / n_rows
        seq, res = judge(plain, slow, args.k, alpha_row, args.trials, args.seed)
        cur = out["settings"][setting] = {"alpha_row": alpha_row}
        print(f"-- {setting}: per-row alpha {alpha_row:.4g}")
        for kind, label in (("aa", "A/A false alarms"), ("slow", f"{FACTOR - 1:.0%} slowdown caught")):
            for src, data in (("sequential", seq[kind]), ("resampled", res[kind])):
                k, n = sum(data), len(data)
                lo, hi = wilson(k, n)
                cur[f"{kind}_{src}"] = {"hits": k, "trials": n, "rate": k / n if n else None, "ci95": [lo, hi]}
                print(f"   {label:24s} {src:10s}: {k:4d}/{n:<4d} = {100 * k / max(n, 1):5.1f} %  "
                      f"(95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)")
        fa, det = cur["aa_resampled"]["rate"], cur["slow_resampled"]["rate"]
        print(f"   => A/A false-alarm rate {100 * fa:.1f} %, 15 % slowdown detection {100 * det:.1f} %"
              + (f"; whole nightly false alarm <= {min(1.0, n_rows * fa):.1%} (Bonferroni)" if n_rows > 1 else ""))
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"({args.runs} runs x {args.repeats} repeats, k={args.k}, {out['seconds']:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
