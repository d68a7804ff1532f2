"""``blendbench report --history``: a static site over the stored runs (reads the history, writes files).

``<out>/index.html`` lists the runs (newest first, each linked to its report) and one page per model,
``<out>/<model>.html``: per variant a plot of the latency (p50 per backend x threads, one line each) and of the
accuracy (the row's limiting metric as a fraction of its bound, else ΔMNE) over the runs, oldest first, with
the change points of ``harness.history.changepoints`` marked (a row's step as a red triangle on its line, a
whole-run shift as a dashed line on every plot); below each plot the table of those steps. Only runs of one
mode are drawn (a quick run's protocol is not a full run's): the newest run's, unless ``mode`` is given.
"""
from __future__ import annotations

import html
import os
from collections import defaultdict
from pathlib import Path

from models.atomic import atomic_write

from harness.report.html import CSS, table_html

e = html.escape
MAX_RUNS = 60


def _changes(h, device, mode) -> tuple[list[dict], str]:
    """(change points, how they were found or why there are none)."""
    try:
        from harness.history.changepoints import find_changes
    except ImportError:
        return [], "no change points marked: harness/history/changepoints.py is not installed here"
    try:
        found = find_changes(h, device=device, mode=mode, limit=MAX_RUNS)
    except Exception as ex:   # noqa: BLE001 (the page is still written; the reason is on it)
        return [], f"no change points marked: the detection failed ({type(ex).__name__}: {str(ex)[:160]})"
    return found["changes"], found["method"]


def _accuracy(r: dict) -> float | None:
    lim = r.get("limiting") or {}
    bound = lim.get("threshold", lim.get("bound"))
    if isinstance(lim.get("value"), (int, float)) and isinstance(bound, (int, float)) and bound:
        return float(lim["value"]) / float(bound)
    return r.get("dmne")


def load_series(h, mode: str | None, device: str | None) -> tuple[list[dict], dict]:
    """(runs oldest first, {(model, variant): {(backend, threads): [(run index, p50, accuracy)]}})."""
    runs = h.runs(mode=mode, limit=MAX_RUNS, device=device)[::-1]
    series: dict = defaultdict(lambda: defaultdict(list))
    for i, run in enumerate(runs):
        for r in h.run_rows(run["run_id"], device):
            if r.get("status") == "ok" and r.get("p50_ms") is not None:
                series[(r["model"], r["variant"])][(r["backend"], int(r["threads"]))].append(
                    (i, float(r["p50_ms"]), _accuracy(r)))
    return runs, series


def variant_png(variant: str, lines: dict, n_runs: int, steps: list[dict], shifts: list[int]) -> bytes:
    from matplotlib.figure import Figure

    from harness.report.plots import PALETTE, _png
    fig = Figure(figsize=(9, 3.2))
    lat, acc = fig.subplots(1, 2)
    for k, ((backend, threads), pts) in enumerate(sorted(lines.items())):
        c = PALETTE[k % len(PALETTE)]
        xs = [p[0] for p in pts]
        lat.plot(xs, [p[1] for p in pts], "o-", ms=3, color=c, label=f"{backend} t={threads}")
        a = [(p[0], p[2]) for p in pts if p[2] is not None]
        if a:
            acc.plot([x for x, _ in a], [y for _, y in a], "o-", ms=3, color=c)
        for s in steps:
            if (s["backend"], s["threads"]) == (backend, threads):
                y = next((p[1] for p in pts if p[0] == s["index"]), None)
                if y is not None:
                    lat.plot([s["index"]], [y], "v", ms=10, color="#d62728")
    for ax in (lat, acc):
        for x in shifts:
            ax.axvline(x - 0.5, ls="--", color="#d62728", lw=1)
        ax.set_xlim(-0.5, max(n_runs - 0.5, 0.5))
        ax.set_xlabel("run (oldest first)")
    lat.set_ylabel("p50 ms")
    lat.set_yscale("log")
    acc.set_ylabel("limiting metric / bound (else ΔMNE)")
    lat.set_title(variant, fontsize=10)
    lat.legend(fontsize=7, loc="best")
    return _png(fig)


def _run_link(run: dict, out: Path) -> str:
    p = Path(run.get("report_path") or "")
    page = p.with_name("report.html") if p.name else p
    if p.name and page.is_file():
        return f"<a href='{e(os.path.relpath(page.resolve(), out.resolve()))}'>{e(run['run_id'])}</a>"
    return e(run["run_id"]) + " (report not on this host)"


def write_history_site(h, out: str | Path, mode: str | None = None, device: str | None = None) -> dict:
    """Write the site; ``{"index", "pages", "runs", "mode", "changes", "method"}``."""
    from models.errors import BadInput
    out = Path(out)
    if mode is None:
        newest = h.runs(limit=1, device=device)
        if not newest:
            raise BadInput(f"{h.path}: no stored runs (run `blendbench nightly` first)")
        mode = newest[0]["mode"]
    runs, series = load_series(h, mode, device)
    if not runs:
        raise BadInput(f"{h.path}: no stored runs of mode {mode!r}")
    changes, method = _changes(h, device, mode)
    index_of = {r["run_id"]: i for i, r in enumerate(runs)}
    shifts = sorted({index_of[c["run_after"]] for c in changes if c["scope"] == "run" and c["run_after"] in index_of})
    img_dir = out / "img"
    img_dir.mkdir(parents=True, exist_ok=True)
    head = "<!DOCTYPE html><html><head><meta charset='utf-8'><title>TITLE</title><style>" + CSS + "</style></head><body>"
    pages = []
    for model in sorted({m for m, _ in series}):
        parts = [head.replace("TITLE", f"blendbench history: {e(model)}"), f"<h1>{e(model)}: trends over {len(runs)} "
                 f"{e(mode)} runs</h1><p><a href='index.html'>all runs</a></p><p class='note'>{e(method)}</p>"]
        for (m, variant), lines in sorted(series.items()):
            if m != model:
                continue
            mine = [{**c, "index": index_of.get(c["run_after"])} for c in changes
                    if c["scope"] == "row" and c["variant"] == variant and c["run_after"] in index_of]
            name = f"{variant}.png".replace("/", "_")
            atomic_write(img_dir / name, variant_png(variant, lines, len(runs), mine, shifts))
            parts.append(f"<h2 id='{e(variant)}'>{e(variant)}</h2><img alt='{e(variant)}' src='img/{e(name)}'>")
            parts.append(table_html(["backend", "threads", "step", "from run", "cause", "what changed"],
                                    [[c["backend"], str(c["threads"]), f"{c['step_pct']:+.1f} %", c["run_after"],
                                      c["verdict"], c["detail"]] for c in mine])
                         if mine else "<p class='note'>no change point in this variant's rows</p>")
        page = out / f"{model}.html"
        atomic_write(page, "\n".join(parts + ["</body></html>"]))
        pages.append(page)
    rows = [[_run_link(r, out), e(str(r.get("created"))), e(str(r.get("git_sha") or "–")), e(str(r.get("status"))),
             f"{r.get('n_ok')} of {r.get('n_rows')}"] for r in runs[::-1]]
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    shift_rows = [[c["run_after"], f"{c['step_pct']:+.1f} %", c["verdict"], c["detail"]]
                  for c in changes if c["scope"] == "run"]
    index = [head.replace("TITLE", "blendbench history"), f"<h1>blendbench history: {len(runs)} {e(mode)} runs"
             f"{' on ' + e(device) if device else ''}</h1>",
             "<p>models: " + " ".join(f"<a href='{e(p.name)}'>{e(p.stem)}</a>" for p in pages) + "</p>",
             f"<p class='note'>change points: {e(method)}; {len(changes)} found</p>",
             "<h2>Whole-run shifts</h2>", table_html(["from run", "step", "verdict", "detail"], shift_rows),
             "<h2>Runs</h2><table><tr><th>report</th><th>created</th><th>git sha</th><th>status</th>"
             f"<th>ok rows</th></tr>{body}</table></body></html>"]
    atomic_write(out / "index.html", "\n".join(index))
    return {"index": out / "index.html", "pages": pages, "runs": len(runs), "mode": mode, "changes": len(changes),
            "method": method}
