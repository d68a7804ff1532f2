"""report.html and ops.html of a run (pure on report.json and the plots' PNG bytes).

The page opens on what decides (``harness.report.first_screen``: per model verdict, coverage, recommended
variant per runtime, change against the release, 30 FPS budget; then the night's plan), then the plots.
Everything else is one click down: each table with a "model" column is split per model into that model's
collapsed section; the run's other tables (steps, machine, versions, ...) are collapsed under "Run".
The per-op profile tables (dozens of them) are a page of their own, ``ops.html``, linked from each model.
"""
from __future__ import annotations

import base64
import html

from harness.report.first_screen import (FIRST_SCREEN, coverage_line, first_screen_table, group_by_model, models_of,
                                          plan_table)

CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px}
th{background:#f2f2f2}td.num{text-align:right;font-variant-numeric:tabular-nums}.note{color:#666;font-size:12px}
.fail{color:#b00;font-weight:bold}.pass{color:#070;font-weight:bold}img{max-width:100%;border:1px solid #ddd}"""
e = html.escape
OPS_PAGE = "ops.html"
EXTRA_CSS = """details{margin:.3em 0 .8em}summary{cursor:pointer;font-weight:bold;font-size:15px}
details>div{margin-left:1em}table.first td{vertical-align:top;max-width:340px}
td.verdict-pass{background:#dfd;color:#060;font-weight:bold}td.verdict-fail{background:#fdd;color:#900;font-weight:bold}
nav a{margin-right:1em}"""


def _is_num(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def table_html(header: list[str], rows: list[list[str]], cls: str = "") -> str:
    if not rows:
        return "<p>(none)</p>"
    parts = [f"<table class='{cls}'>" if cls else "<table>"]
    if header != ["", ""]:
        parts.append("<tr>" + "".join(f"<th>{e(str(h))}</th>" for h in header) + "</tr>")
    for row in rows:
        cells = []
        for c in row:
            s = str(c)
            k = ("num" if _is_num(s) else "fail" if s in ("FAIL", "failed", "regression") else
                 "pass" if s == "PASS" else "")
            if cls == "first" and s in ("PASS", "FAIL"):
                k = f"verdict-{s.lower()}"
            text = e(s).replace("; ", "<br>") if cls == "first" else e(s)   # one runtime / reason a line
            cells.append(f"<td class='{k}'>{text}</td>" if k else f"<td>{text}</td>")
        parts.append("<tr>" + "".join(cells) + "</tr>")
    parts.append("</table>")
    return "\n".join(parts)


def _section(title: str, header, rows, note, level: int = 3) -> str:
    out = f"<h{level}>{e(title)}</h{level}>" + table_html(header, rows)
    return out + (f"<p class='note'>{e(note)}</p>" if note else "")


def _plots_html(plots: dict) -> list[str]:
    from harness.report.plots import PLOTS
    parts = ["<h2 id='plots'>Plots</h2>"]
    for key, (ptitle, _) in PLOTS.items():
        png = plots.get(key)
        if png:
            b64 = base64.b64encode(png).decode()
            parts.append(f"<h3>{e(ptitle)}</h3><img id='plot-{key}' alt='{e(ptitle)}' "
                         f"src='data:image/png;base64,{b64}'>")
        else:
            parts.append(f"<h3>{e(ptitle)}</h3><p class='note'>no data for this plot in this run</p>")
    return parts


def render_html(rep: dict, plots: dict, tables: list, op_tables: list) -> str:
    """The run's page: first screen, plan, plots, then per model and per run collapsed sections."""
    head = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>blendbench {e(rep['run_id'])}</title>"
            f"<style>{CSS}\n{EXTRA_CSS}</style></head><body>")
    models = models_of(rep)
    parts = [head, f"<h1>blendbench report {e(rep['run_id'])}</h1>",
             f"<p class='coverage'><b>{e(coverage_line(rep))}</b></p>"]
    title, header, rows, note = first_screen_table(rep)
    parts += [f"<h2 id='first-screen'>{e(title)}</h2>", table_html(header, rows, "first"),
              f"<p class='note'>{e(note)}</p>"]
    plan = plan_table(rep)
    if plan:
        parts.append(_section(*plan, level=2))
    parts.append("<nav>details: " + "".join(f"<a href='#model-{e(m)}'>{e(m)}</a>" for m in models) +
                 "<a href='#run'>run</a><a href='#plots'>plots</a>" +
                 (f"<a href='{OPS_PAGE}'>per-op profiles</a>" if op_tables else "") + "</nav>")
    parts += _plots_html(plots)
    per_model: dict[str, list[str]] = {m: [] for m in models}
    run_part = []
    for t in tables:
        if t[0] == FIRST_SCREEN:
            continue
        groups = group_by_model(t[1], t[2])
        if groups:
            for m, rs in groups.items():
                per_model.setdefault(m, []).append(_section(t[0], t[1], rs, t[3]))
        else:
            run_part.append(_section(*t))
    for m, secs in per_model.items():
        link = (f"<p><a href='{OPS_PAGE}#ops-{e(m)}'>per-op profiles of {e(m)}</a></p>"
                if any(f": {m} " in ot[0] for ot in op_tables) else "")
        parts.append(f"<details id='model-{e(m)}'><summary>{e(m)}: rows, validation, budget, video</summary>"
                     f"<div>{link}{''.join(secs) or '<p>(no table rows of this model)</p>'}</div></details>")
    parts.append(f"<details id='run'><summary>run: summary, steps, timing, machine</summary><div>"
                 f"{''.join(run_part)}</div></details>")
    parts.append("</body></html>")
    return "\n".join(parts)


def render_ops_html(rep: dict, op_tables: list) -> str:
    """ops.html: the per-op profile tables of the run, one anchor per model, collapsed per table."""
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>per-op profiles {e(rep['run_id'])}</title>"
             f"<style>{CSS}\n{EXTRA_CSS}</style></head><body><h1>Per-op profiles, run {e(rep['run_id'])}</h1>"
             "<p><a href='report.html'>back to the report</a></p>"]
    seen = set()
    for title, header, rows, note in op_tables:
        m = next((x for x in models_of(rep) if f": {x} " in title), None)
        if m and m not in seen:
            seen.add(m)
            parts.append(f"<h2 id='ops-{e(m)}'>{e(m)}</h2>")
        parts.append(f"<details><summary>{e(title)}</summary><div>{table_html(header, rows)}"
                     + (f"<p class='note'>{e(note)}</p>" if note else "") + "</div></details>")
    parts.append("</body></html>")
    return "\n".join(parts)
