"""The README's nightly figures from committed nightly reports (report.json), as markdown.

    python research/nightly_figures.py reports/<run-id> [reports/<run-id> ...]

Per run: wall time and the seconds of every step. From the last run given: the int8 / fp32 p50 ratios of
the landmark model on LiteRT (1 and 2 threads), ours / MediaPipe's released models (the baseline rows of the
same run), and the % of the measured 1-core peak of each of our TFLite files on LiteRT at 1 thread.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def load(path: str) -> dict:
    p = Path(path)
    return json.loads((p / "report.json" if p.is_dir() else p).read_text())


def wall_table(reports: list[dict]) -> list[str]:
    names = [s["name"] for s in reports[0]["steps"]]
    out = ["| run | wall | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
    for r in reports:
        secs = {s["name"]: s.get("seconds") for s in r["steps"]}
        total = sum(v or 0 for v in secs.values())
        out.append(f"| {r['run_id']} | **{total / 60:.1f} min** ({total:.0f} s) | "
                   + " | ".join("-" if secs.get(n) is None else f"{secs[n]:.0f}" for n in names) + " |")
    return out


def _row(r: dict, variant: str, backend: str, threads: int) -> dict | None:
    return next((x for x in r["rows"] if x["variant"] == variant and x["backend"] == backend
                 and x["threads"] == threads and x["status"] == "ok"), None)


def int8_table(r: dict) -> list[str]:
    out = ["| threads | fp32 p50 | int8-static p50 | int8 / fp32 | int8-dynamic p50 | int8-dyn / fp32 |",
           "|---:|---:|---:|---:|---:|---:|"]
    for t in (1, 2):
        f, s, d = (_row(r, f"landmarks.tflite.{p}", "litert", t) for p in ("fp32", "int8-static", "int8-dynamic"))
        if f and s:
            out.append(f"| {t} | {f['p50_ms']:.3f} | {s['p50_ms']:.3f} | **{s['p50_ms'] / f['p50_ms']:.2f}** | "
                       + (f"{d['p50_ms']:.3f} | {d['p50_ms'] / f['p50_ms']:.2f} |" if d else "- | - |"))
    return out


def ratio_table(r: dict) -> list[str]:
    out = ["| ours | MediaPipe's | backend | threads | ours p50 | theirs p50 | ours / theirs (95 % CI) |",
           "|---|---|---|---:|---:|---:|---:|"]
    for x in r.get("baseline_ratios") or []:
        out.append(f"| {x['variant']} | {x['baseline']} | {x['backend']} | {x['threads']} | {x['ours_p50_ms']:.3f} | "
                   f"{x['baseline_p50_ms']:.3f} | **{x['ratio_p50']:.2f}** ({x['ratio_lo']:.2f}-{x['ratio_hi']:.2f}) |")
    return out


def peak_table(r: dict) -> list[str]:
    out = ["| file | p50 ms | MFLOP | GFLOP/s | % of 1-core peak |", "|---|---:|---:|---:|---:|"]
    for x in r["rows"]:
        if x["backend"] == "litert" and x["threads"] == 1 and x["status"] == "ok" and x.get("pct_peak") is not None:
            out.append(f"| {x['variant']} | {x['p50_ms']:.3f} | {(x.get('flops') or 0) / 1e6:.0f} | "
                       f"{x.get('gflops') or 0:.1f} | {x['pct_peak']:.1f} |")
    return out


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    reports = [load(a) for a in argv]
    last = reports[-1]
    print("\n".join(["Wall time and steps (seconds):", "", *wall_table(reports), "",
                     f"Landmark model, LiteRT XNNPACK, run {last['run_id']}:", "", *int8_table(last), "",
                     f"Ours / MediaPipe's released models, run {last['run_id']}:", "", *ratio_table(last), "",
                     f"% of the measured 1-core peak (LiteRT, 1 thread), run {last['run_id']}:", "",
                     *peak_table(last)]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
