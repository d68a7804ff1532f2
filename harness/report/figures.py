"""The README's and the docs' tables from stored runs (``blendbench report RUN --tables``), regenerated rather than
retyped, and a small example report (``blendbench report RUN --example DIR``).

Every table is (title, header, rows, note) as the report's own (``harness.report.write.report_tables``) and is
rendered by the same ``markdown_table``. Read from report.json alone:

* ``validation``: every variant x runtime check of a model (bytes as % of its fp32 file, max abs, ΔMNE, the check
  closest to its bound, the gate's verdict);
* ``rows``: a model's bench rows at one thread count (p50 / p90 ms, MNE % on clean input, ΔMNE vs its reference);
* ``budget``: the full-pipeline frame budget rows (image -> landmarks -> blendshapes) with their stages;
* ``ratios``: latency ours / MediaPipe's released models from the same run (paired repeats, 95 % interval) and
  the full-pipeline p90 ratios (``harness.report.baselines``);
* ``wall``: wall time and the seconds of every step, one line per run given;
* ``int8``: int8-static and int8-dynamic p50 over fp32 p50 per model on one backend (LiteRT by default);
* ``peak``: GFLOP/s and % of the measured peak of each file on one backend at 1 thread.
"""
from __future__ import annotations

from pathlib import Path

from models.errors import BadInput

from harness.cells import cell
from harness.report.write import markdown_table, report_tables

TABLES = ("validation", "rows", "budget", "ratios", "wall", "int8", "peak")
PLOT_ORDER = ("pareto", "size_dmne", "budget", "latency", "video_trace", "op_profile")   # the example's, in turn
EXAMPLE_BYTES = 1_000_000


def _cut(s, n: int = 70) -> str:
    s = " ".join(str(s).split())
    return s if len(s) <= n else s[:n] + "…"


def _signed(v) -> str:
    return "–" if v is None else f"{v:+.3f}"


def _models(rep: dict, model: str | None) -> list[str]:
    seen = list(dict.fromkeys(r["model"] for r in rep.get("rows", []) if r.get("model")))
    if model is not None and model not in seen:
        raise BadInput(f"--model {model}: not in run {rep['run_id']} (models: {', '.join(seen) or 'none'})")
    return [model] if model else seen


def validation_table(rep: dict, model: str) -> tuple | None:
    from harness.gate.validate import limiting_text, verdict
    vs = [v for v in (rep.get("validation") or {}).get("variants", []) if v["model"] == model]
    if not vs:
        return None
    fp32 = {(v["format"], v.get("release", "ours")): v["bytes"] for v in vs if v["precision"] == "fp32"}
    rows = []
    for v in vs:
        base = fp32.get((v["format"], v.get("release", "ours")))
        size = f"{v['bytes']:,}" + (f" ({100 * v['bytes'] / base:.0f} %)" if base and v.get("bytes") else "")
        if v.get("max_abs") is None:      # not run, or an import with no reference (task metrics only)
            rows.append([v["name"], v["runtime"], size, "–", "–", _cut(v.get("reason") or v["status"]), verdict(v)])
            continue
        dm = f"{_signed(v.get('dmne_clean'))} / {_signed(v.get('dmne_noisy'))}"
        rows.append([v["name"], v["runtime"], size, f"{v['max_abs']:.2g}", dm, limiting_text(v), verdict(v)])
    return (f"Validation: {model}", ["variant", "runtime", "bytes (% of fp32)", "max abs", "ΔMNE clean / noisy (pp)",
                                     "closest to its bound", "result"], rows,
            f"{(rep.get('validation') or {}).get('n')} held-out samples per set (clean and noisy) vs the reference")


def rows_table(rep: dict, model: str, threads: int = 1) -> tuple | None:
    rs = [r for r in rep.get("rows", []) if r.get("model") == model and r.get("threads") == threads]
    if not rs:
        return None
    out = []
    for r in rs:
        reason = r.get("reason") or ""
        status = r["status"] if r["status"] == "ok" else _cut(reason if reason.startswith(r["status"])
                                                               else f"{r['status']}: {reason}")
        out.append([r["variant"], r["backend"], status, cell(r.get("p50_ms")), cell(r.get("p90_ms")),
                    cell(r.get("mne_avg")), _signed(r.get("dmne"))])
    return (f"Bench rows: {model}, {threads} thread{'s' * (threads != 1)}",
            ["variant", "backend", "status", "p50", "p90", "MNE", "ΔMNE"], out,
            "p50 / p90 in ms; MNE avg % on clean input; ΔMNE vs the row's reference in pp")


def budget_table(rep: dict) -> tuple | None:
    from harness.report.write import runs_text
    full = sorted((b for b in rep.get("budget") or [] if b.get("pipeline") in ("full", "picture")),
                  key=lambda b: (b["pipeline"], b["threads"], b["p90_ms"]))
    if not full:
        return None
    rows = [[b["pipeline"], b["variant"], b.get("release", "ours"), b["backend"], str(b["threads"]), runs_text(b),
             cell((b.get("stages") or {}).get("detector"), 2),
             cell((b.get("stages") or {}).get("landmarks"), 2), cell((b.get("stages") or {}).get("blendshapes"), 2),
             cell(b.get("pre_post_ms"), 2), cell(b["p90_ms"], 2), "PASS" if b["passed"] else "FAIL"] for b in full]
    return (f"Full pipeline budget ({rep.get('device')})",
            ["pipeline", "variant", "release", "backend", "threads", "runs a frame", "detector p90", "landmarks p90",
             "blendshapes p90", "pre/post", "p90", "result"], rows,
            "full: one video frame (landmarks on the tracked crop, then blendshapes); picture: what `blendbench run` "
            "runs on a picture (the detector on the view and its mirror, two landmark passes, the second mirror averaged, "
            "blendshapes); p90 = stage p90s x their runs + the measured per-frame work; budget "
            + cell(full[0].get("budget_ms"), 1) + " ms")


def ratio_tables(rep: dict, backend: str | None = None) -> list[tuple]:
    from harness.report.baselines import baseline_tables
    keep = (lambda r: backend is None or r["backend"] == backend)  # noqa: E731
    return baseline_tables({"baseline_ratios": [r for r in rep.get("baseline_ratios") or [] if keep(r)],
                            "pipeline_ratios": [r for r in rep.get("pipeline_ratios") or [] if keep(r)]})


def wall_table(reps: list[dict]) -> tuple | None:
    names = list(dict.fromkeys(s["name"] for r in reps for s in r.get("steps") or []))
    if not names:
        return None
    rows = []
    for r in reps:
        secs = {s["name"]: s.get("seconds") for s in r.get("steps") or []}
        total = sum(v or 0 for v in secs.values())
        rows.append([r["run_id"], f"{total / 60:.1f} min ({total:.0f} s)"]
                    + ["–" if secs.get(n) is None else f"{secs[n]:.0f}" for n in names])
    return ("Wall time and steps (seconds)", ["run", "wall"] + names, rows, "wall = the sum of the steps' seconds")


def _ok_row(rep: dict, variant: str, backend: str, threads: int) -> dict | None:
    return next((x for x in rep.get("rows", []) if x["variant"] == variant and x["backend"] == backend
                 and x["threads"] == threads and x["status"] == "ok" and x.get("p50_ms")), None)


def _over(x: dict | None, f: dict) -> list[str]:
    return ["–", "–"] if x is None else [f"{x['p50_ms']:.3f}", f"{x['p50_ms'] / f['p50_ms']:.2f}"]


def int8_table(rep: dict, models: list[str], backend: str = "litert") -> tuple | None:
    fmt = "onnx" if backend == "onnxruntime" else "tflite"
    rows = []
    for m in models:
        for t in sorted({r["threads"] for r in rep.get("rows", [])}):
            f, s, d = (_ok_row(rep, f"{m}.{fmt}.{p}", backend, t) for p in ("fp32", "int8-static", "int8-dynamic"))
            if f and (s or d):
                rows.append([m, str(t), f"{f['p50_ms']:.3f}", *_over(s, f), *_over(d, f)])
    if not rows:
        return None
    return (f"int8 / fp32 on {backend}", ["model", "threads", "fp32 p50", "int8-static p50", "int8-static / fp32",
                                          "int8-dynamic p50", "int8-dynamic / fp32"], rows, "p50 in ms, same run")


def peak_table(rep: dict, backend: str = "litert", threads: int = 1) -> tuple | None:
    rows = [[x["variant"], f"{x['p50_ms']:.3f}", f"{(x.get('flops') or 0) / 1e6:.0f}", cell(x.get("gflops"), 1),
             cell(x["pct_peak"], 1)]
            for x in rep.get("rows", []) if x["backend"] == backend and x["threads"] == threads
            and x["status"] == "ok" and x.get("pct_peak") is not None]
    if not rows:
        return None
    return (f"% of the measured peak ({backend}, {threads} thread{'s' * (threads != 1)})",
            ["file", "p50 ms", "MFLOP", "GFLOP/s", "% of peak"], rows,
            "fp32 files against the measured fp32 peak, int8 files against the int8 peak (report 'Measured peak')")


def figure_tables(reps: list[dict], names=TABLES, model: str | None = None, backend: str | None = None,
                  threads: int = 1) -> list[tuple]:
    """The tables ``names`` (module docstring): ``wall`` over every run of ``reps``, the others from the last."""
    unknown = [n for n in names if n not in TABLES]
    if unknown:
        raise BadInput(f"--table {','.join(unknown)}: unknown (tables: {', '.join(TABLES)})")
    rep, models = reps[-1], _models(reps[-1], model)
    out: list = []
    for name in names:
        if name == "validation":
            out += [validation_table(rep, m) for m in models]
        elif name == "rows":
            out += [rows_table(rep, m, threads) for m in models]
        elif name == "budget":
            out.append(budget_table(rep))
        elif name == "ratios":
            out += ratio_tables(rep, backend)
        elif name == "wall":
            out.append(wall_table(reps))
        elif name == "int8":
            out.append(int8_table(rep, models, backend or "litert"))
        else:
            out.append(peak_table(rep, backend or "litert"))
    return [t for t in out if t]


def tables_markdown(tables: list[tuple]) -> str:
    return "\n".join(line for t in tables for line in markdown_table(*t)).rstrip() + "\n"


def _regressions(rep: dict) -> tuple | None:
    cmp_ = rep.get("comparison") or {}
    bad = [f for f in cmp_.get("findings") or [] if f.get("verdict") == "regression"]
    if not cmp_:
        return None
    cols = ["kind", "model", "variant", "backend", "threads", "baseline", "current", "change", "bound"]
    return ("Regressions against the stored history", cols, [[cell(f.get(c)) for c in cols] for f in bad],
            cmp_.get("summary", ""))


def write_example(rep: dict, out_dir: str | Path, source: str, limit: int = EXAMPLE_BYTES, max_plots: int = 3) -> dict:
    """``out_dir``/report.md (the run's summary, steps, README tables, LiteRT ratios, regressions) and up to ``max_plots`` PNG plots
    of ``harness.report.plots``, in ``PLOT_ORDER``, each kept only while the folder stays under ``limit`` bytes.
    Returns {"files": [paths], "bytes": total}."""
    from harness.report.plots import PLOTS
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    picked = [t for t in report_tables(rep) if t[0] in ("Summary", "Steps")]
    picked += figure_tables([rep], ("validation", "rows", "budget")) + ratio_tables(rep, "litert")
    picked += [t for t in (_regressions(rep),) if t]
    head = [f"# Example report: run {rep['run_id']}", "",
            f"A shortened copy of the report of run {rep['run_id']} ({rep.get('mode')}, {rep.get('created')}), "
            f"written by `blendbench report {source} --example DIR`. The whole report (every table, the per-op "
            "profiles, the video tables, versions and machine) is report.md / report.html in the run's folder, "
            "rendered from its report.json by `blendbench report RUN`.", ""]
    body = "\n".join(head + [line for t in picked for line in markdown_table(*t)])
    used, plots = len(body.encode()) + 2000, []            # room for the plots' lines
    for key in PLOT_ORDER:
        png = PLOTS[key][1](rep) if len(plots) < max_plots else None
        if png and used + len(png) < limit:
            (out / f"{key}.png").write_bytes(png)
            plots.append(key)
            used += len(png)
    for stale in out.glob("*.png"):
        if stale.stem not in plots:
            stale.unlink()
    if plots:
        body += "\n## Plots\n\n" + "\n".join(f"![{PLOTS[k][0]}]({k}.png)" for k in plots) + "\n"
    (out / "report.md").write_text(body)
    files = [out / "report.md"] + [out / f"{k}.png" for k in plots]
    return {"files": files, "bytes": sum(f.stat().st_size for f in files)}
