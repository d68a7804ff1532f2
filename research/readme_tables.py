"""Print the README's Markdown tables from one nightly report, so they are regenerated, not retyped.

    python research/readme_tables.py reports/latest [--model landmarks] [--tables validation,rows,budget]

validation: every variant x runtime check of the model (bytes as % of its fp32 file, max abs, ΔMNE, result);
rows: the model's 1-thread bench rows (p50/p90 ms, MNE avg % on clean input, ΔMNE vs torch fp32 in pp);
budget: the full-pipeline budget rows (image -> landmarks -> blendshapes), 1 and 2 threads;
ratios: latency ours / MediaPipe's released models from the same run (report.json "baseline_ratios" and
"pipeline_ratios"), every backend they share (``--backend litert`` for LiteRT XNNPACK alone).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _cut(s: str, n: int = 70) -> str:
    s = " ".join(str(s).split()).replace("|", "/")
    return s if len(s) <= n else s[:n] + "…"


def validation(report: dict, model: str) -> str:
    vs = [v for v in report["validation"]["variants"] if v["model"] == model]
    fp32 = {v["format"]: v["bytes"] for v in vs if v["precision"] == "fp32"}
    out = ["| variant | runtime | bytes (% of fp32) | max abs | ΔMNE clean / noisy (pp) | result |",
           "|---|---|---:|---:|---:|---|"]
    for v in vs:
        pct = f"{100 * v['bytes'] / fp32[v['format']]:.0f} %" if fp32.get(v["format"]) else "–"
        if v["status"] != "ok" and v.get("max_abs") is None:
            out.append(f"| {v['name']} | {v['runtime']} | {v['bytes']:,} ({pct}) | – | – | {_cut(v['reason'])} |")
            continue
        failed = [c for c in v.get("checks", []) if not c["passed"]]
        out.append(f"| {v['name']} | {v['runtime']} | {v['bytes']:,} ({pct}) | {v['max_abs']:.2g} | "
                   f"{v['dmne_clean']:+.3f} / {v['dmne_noisy']:+.3f} | {'FAIL' if failed else 'PASS'} |")
    return "\n".join(out)


def rows(report: dict, model: str) -> str:
    out = ["| variant | backend | status | p50 | p90 | MNE | ΔMNE |", "|---|---|---|---:|---:|---:|---:|"]
    for r in report["rows"]:
        if r["model"] != model or r["threads"] != 1:
            continue
        reason = r["reason"] if r["reason"].startswith(r["status"]) else f"{r['status']}: {r['reason']}"
        status = r["status"] if r["status"] == "ok" else _cut(reason)
        num = (lambda k, f: f.format(r[k]) if r.get(k) is not None else "-")  # noqa: E731
        out.append(f"| {r['variant']} | {r['backend']} | {status} | {num('p50_ms', '{:.3f}')} | "
                   f"{num('p90_ms', '{:.3f}')} | {num('mne_avg', '{:.3f}')} | {num('dmne', '{:+.3f}')} |")
    return "\n".join(out)


def budget(report: dict) -> str:
    out = ["| variant | backend | threads | landmarks p90 | blendshapes p90 | pre/post | p90 | result |",
           "|---|---|---:|---:|---:|---:|---:|---|"]
    full = sorted((b for b in report["budget"] if b["pipeline"] == "full"), key=lambda b: (b["threads"], b["p90_ms"]))
    for b in full:
        st = b["stages"]
        out.append(f"| {b['variant']} | {b['backend']} | {b['threads']} | {st['landmarks']:.2f} | "
                   f"{st['blendshapes']:.2f} | {b['pre_post_ms']:.2f} | {b['p90_ms']:.2f} | "
                   f"{'PASS' if b['passed'] else 'FAIL'} |")
    return "\n".join(out)


def _ci(r: dict) -> str:
    return "–" if r.get("ratio_lo") is None else f"{r['ratio_lo']:.2f}–{r['ratio_hi']:.2f}"


def ratios(report: dict, backend: str | None = None) -> str:
    out = ["| model | our variant | backend | threads | ours p50 | MediaPipe p50 | ratio ours / MediaPipe | 95 % interval |",
           "|---|---|---|---:|---:|---:|---:|---|"]
    for r in report.get("baseline_ratios") or []:
        if backend and r["backend"] != backend:
            continue
        out.append(f"| {r['model']} | {r['variant']} | {r['backend']} | {r['threads']} | {r['ours_p50_ms']:.3f} | "
                   f"{r['baseline_p50_ms']:.3f} | {r['ratio_p50']:.2f} | {_ci(r)} |")
    out += ["", "| pipeline | our variant | backend | threads | ours p90 | MediaPipe p90 | ratio |", "|---|---|---|---:|---:|---:|---:|"]
    for r in report.get("pipeline_ratios") or []:
        if backend and r["backend"] != backend:
            continue
        out.append(f"| {r['pipeline']} | {r['variant']} | {r['backend']} | {r['threads']} | {r['ours_p90_ms']:.2f} | "
                   f"{r['baseline_p90_ms']:.2f} | {r['ratio_p90']:.2f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a nightly run directory (with report.json), e.g. reports/latest")
    ap.add_argument("--model", default="landmarks")
    ap.add_argument("--tables", default="validation,rows,budget", help="comma-separated: validation, rows, budget, ratios")
    ap.add_argument("--backend", help="ratios: only this backend (e.g. litert)")
    a = ap.parse_args()
    report = json.loads((a.run / "report.json").read_text())
    print(f"<!-- research/readme_tables.py {a.run} --model {a.model}: run {report['run_id']} -->")
    for t in a.tables.split(","):
        print()
        if t == "budget":
            print(budget(report))
        elif t == "ratios":
            print(ratios(report, a.backend))
        else:
            print({"validation": validation, "rows": rows}[t](report, a.model))


if __name__ == "__main__":
    main()
