"""Does timing two 1-thread rows side by side (one per core) change their latency? p50 side by side / alone.

    python research/rows_at_once_check.py [ARTIFACTS]      (default: artifacts/ of `blendbench export`)

Two interleaved runs each way (alone, side by side) of every LiteRT / ONNX Runtime variant at 1 thread,
through the bench's own path (``harness.timing.bench.run_bench``, protocol ``rows_at_once`` False / True).
"""
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import argparse
import statistics

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("artifacts", nargs="?", default=str(REPO / "artifacts"), help="artifact folder (default: artifacts/)")
art = ap.parse_args().artifacts
from harness.timing.bench import run_bench, FULL  # noqa: E402
res = {}
for trial in range(2):
    for mode in (False, True):
        r = run_bench(art, backends=["onnxruntime", "litert"], threads=(1,), only_models=["landmarks", "blendshapes", "detector"],
                      accuracy=False, op_profiles=False, progress=False, repeats=3, protocol={**FULL, "rows_at_once": mode})
        for row in r["rows"]:
            if row["status"] == "ok" and row["p50_ms"]:
                res.setdefault((row["variant"], row["backend"]), {}).setdefault(mode, []).append(row["p50_ms"])
ratios = []
for k, d in sorted(res.items()):
    if len(d.get(True, [])) == 2 and len(d.get(False, [])) == 2:
        a, b = statistics.mean(d[False]), statistics.mean(d[True])
        ratios.append(b / a)
        print(f"{k[0]:34} {k[1]:12} alone {a:7.3f}  paired {b:7.3f}  x{b/a:.3f}")
print("median paired/alone", statistics.median(ratios), "min", min(ratios), "max", max(ratios), "n", len(ratios))
