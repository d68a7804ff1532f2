"""Run reports: ``reports/<run-id>/report.json`` is the record; report.md and report.html are
rendered from it alone (``render_run``), so ``blendbench report`` can redo them at any time.

report.json::

    {"schema": 1, "run_id", "created", "git_sha", "mode", "device", "machine", "versions", "overhead",
     "artifacts": [{"name", "model", "format", "precision", "bytes", "sha256"}],
     "rows": [bench rows, see docs/CONTRACTS.md, plus roofline fields],
     "budget": [harness.timing.budget entries], "roofline": {"peak", "costs"}, "validation", "steps",
     "comparison", "perf": {precision: {device: {runtime: {"<variant>@<threads>t": {...}}}}},
     "plan": the nightly's plan (harness.timing.rotation), "release_ab": the release A/B when the run has one}

report.md / report.html open on the first screen (``harness.report.first_screen``); the per-op profile tables
are ops.md / ops.html beside them (``harness.report.html``).
"""
from __future__ import annotations

import datetime as dt
import json
import os
import secrets
import subprocess
from collections import Counter
from pathlib import Path

from models.atomic import atomic_write
from models.errors import BadInput
from models.jsonsafe import json_default

from harness.report.baselines import baseline_tables
from harness.report.release_ab import release_ab_tables
from harness.cells import cell
from harness.gate.labelled import report_table as labelled_table
from harness.machine import machine_info
from harness.report.video import tables as video_tables
from harness.report.first_screen import coverage_line, first_screen_table, plan_table
from harness.report.html import CSS, render_html, render_ops_html

SCHEMA = 1
REPO_ROOT = Path(__file__).resolve().parents[2]
ROW_COLUMNS = ["device", "model", "variant", "backend", "threads", "p50_ms", "p90_ms", "p99_ms", "peak_rss_mb",
               "mne_avg", "mne_avg_noisy", "dmne", "coef_p99", "rot_p99_deg", "point_p99_px", "reference", "gflops",
               "pct_peak"]


def runs_text(e: dict) -> str:
    """A budget entry's stages with their runs a frame: "detector x2, landmarks x4, blendshapes x1"."""
    runs = e.get("runs") or {m: 1 for m in e.get("stages") or {}}
    return ", ".join(f"{m} x{n}" for m, n in runs.items())


def new_run_id(now: dt.datetime | None = None) -> str:
    """Sortable by time: ``20250101T120000Z-1a2b``."""
    now = now or dt.datetime.now(dt.timezone.utc)
    return now.strftime("%Y%m%dT%H%M%SZ") + "-" + secrets.token_hex(2)


def git_sha(root: Path = REPO_ROOT) -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def perf_index(rows: list[dict], device: str) -> dict:
    """The ok measurements keyed precision -> device -> runtime -> "<variant>@<threads>t"."""
    out: dict = {}
    for r in rows:
        if r.get("status") != "ok":
            continue
        dev = r["device"] if isinstance(r.get("device"), str) else device
        slot = out.setdefault(r.get("precision") or "?", {}).setdefault(dev, {}).setdefault(r["backend"], {})
        slot[f"{r['variant']}@{r['threads']}t"] = {
            k: r.get(k) for k in ("p50_ms", "p90_ms", "p99_ms", "peak_rss_mb", "mne_avg", "dmne", "gflops")}
    return out


def build_report(bench: dict | None, *, run_id: str | None = None, manifest: dict | None = None,
                 budget: list[dict] | None = None, roofline: dict | None = None, validation: dict | None = None,
                 steps: list[dict] | None = None, mode: str = "adhoc", device: str = "this-machine",
                 extra: dict | None = None) -> dict:
    bench = bench or {}
    rows = list(bench.get("rows", []))
    rep = {
        "schema": SCHEMA, "run_id": run_id or new_run_id(),
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "git_sha": git_sha(), "mode": mode, "device": device,
        "machine": bench.get("machine") or machine_info(), "versions": bench.get("versions", {}),
        "overhead": bench.get("overhead"), "protocol": bench.get("protocol"), "timing": bench.get("timing"),
        "artifacts": [{k: v.get(k) for k in ("name", "model", "format", "precision", "bytes", "sha256")}
                      for v in (manifest or {}).get("variants", [])],
        "rows": rows, "budget": budget or [], "roofline": roofline, "validation": validation,
        "steps": steps or [], "comparison": None, "perf": perf_index(rows, device),
    }
    if extra:
        rep.update(extra)
    return rep


def write_report(report: dict, reports_dir: str | Path = "reports", update_latest: bool = True) -> Path:
    """Write ``<reports_dir>/<run_id>/report.json``, render md + html, point ``latest`` at it."""
    reports_dir = Path(reports_dir)
    run_dir = reports_dir / report["run_id"]
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(run_dir / "report.json", json.dumps(report, indent=1, default=json_default) + "\n")
    render_run(run_dir)
    if update_latest:
        set_latest(reports_dir, report["run_id"])
    return run_dir


def update_report(run_dir: str | Path, **fields) -> dict:
    """Set top-level fields of a stored report.json and re-render it."""
    run_dir = Path(run_dir)
    rep = load_report(run_dir)
    rep.update(fields)
    atomic_write(run_dir / "report.json", json.dumps(rep, indent=1, default=json_default) + "\n")
    render_run(run_dir)
    return rep


def set_latest(reports_dir: Path, run_id: str) -> None:
    """``reports/latest`` -> run id: a relative symlink, or a file holding the id where links fail."""
    latest = reports_dir / "latest"
    tmp = reports_dir / f".latest.tmp{os.getpid()}"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(run_id, target_is_directory=True)
    except OSError:
        tmp.write_text(run_id + "\n")
    if latest.is_dir() and not latest.is_symlink():
        raise BadInput(f"{latest}: is a real directory; cannot point it at run {run_id}")
    os.replace(tmp, latest)


def resolve_run(arg: str | Path | None, reports_dir: str | Path = "reports") -> Path:
    """A run directory from a path, a run id under ``reports_dir``, or "latest"."""
    reports_dir = Path(reports_dir)
    arg = str(arg or "latest")
    p = reports_dir / "latest" if arg == "latest" else Path(arg)
    if not p.exists() and not p.is_symlink() and (reports_dir / arg).exists():
        p = reports_dir / arg
    if p.name == "latest":
        if p.is_file() and not p.is_symlink():
            p = p.parent / p.read_text().strip()
        elif not p.exists():
            raise BadInput(f"{p}: no latest run (run `blendbench nightly` first, or name a run directory)")
        p = p.resolve()
    if not (p / "report.json").is_file():
        raise BadInput(f"{p}: no report.json in this run directory")
    return p


def load_report(run_dir: str | Path) -> dict:
    path = Path(run_dir) / "report.json"
    try:
        rep = json.loads(path.read_text())
    except FileNotFoundError:
        raise BadInput(f"{path}: not found") from None
    except json.JSONDecodeError as e:
        raise BadInput(f"{path}: not valid JSON ({e})") from None
    if not isinstance(rep, dict) or "rows" not in rep or "run_id" not in rep:
        raise BadInput(f"{path}: not a blendbench report (needs run_id and rows)")
    return rep


# ---------------------------------------------------------------- summaries

def status_counts(rep: dict) -> Counter:
    return Counter(r.get("status", "?") for r in rep["rows"])


def failure_summary(rep: dict) -> str:
    """One line: how many rows failed/skipped/lost (a device host died) and the commonest reasons."""
    parts = []
    for status in ("failed", "fallback", "partial", "unsupported", "skipped", "lost"):
        reasons = Counter((r.get("reason") or "no reason given").splitlines()[0][:120]
                          for r in rep["rows"] if r.get("status") == status)
        if reasons:
            n = sum(reasons.values())
            top = "; ".join(f"{c} × {why}" for why, c in reasons.most_common(3))
            more = f"; +{len(reasons) - 3} other reasons" if len(reasons) > 3 else ""
            parts.append(f"{n} row{'s' * (n != 1)} {status}: {top}{more}")
    return " | ".join(parts) if parts else "no rows failed or skipped"


def report_tables(rep: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """(title, header, rows, note) for every table both renderers show."""
    out = []
    counts = status_counts(rep)
    summary = [["run", rep["run_id"]], ["created", rep.get("created")], ["git sha", rep.get("git_sha")],
               ["mode", rep.get("mode")], ["device profile", rep.get("device")],
               ["rows", ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) or "none"],
               ["failures", failure_summary(rep)]]
    cmp_ = rep.get("comparison")
    if cmp_:
        summary.append(["regressions", cmp_.get("summary", "")])
    out.append(("Summary", ["", ""], [[a, cell(b)] for a, b in summary], ""))
    if rep.get("steps"):
        out.append(("Steps", ["step", "status", "seconds", "detail"],
                    [[s["name"], s["status"], cell(s.get("seconds"), 1), (s.get("error") or s.get("detail") or "")]
                     for s in rep["steps"]], ""))
    from harness.report.sections import time_tables
    out += time_tables(rep)
    ok = sorted((r for r in rep["rows"] if r.get("status") == "ok"),
                key=lambda r: (str(r.get("device") or ""), r["model"], r["variant"], r["backend"], r["threads"]))
    out.append(("Latency and accuracy (ok rows)", ROW_COLUMNS,
                [[cell(r.get(c, f"{r['model']}.torch.fp32" if c == "reference" else None), 2 if c.endswith("_mb") else 3)
                  for c in ROW_COLUMNS] for r in ok],
                "latency in ms per inference; MNE in %; ΔMNE vs the row's reference (torch fp32 unless it names "
                "another) in percentage points; coef p99 = worst coefficient's p99 error, rot p99 in degrees, point p99 "
                "in crop pixels (this row's own outputs); "
                "GFLOP/s achieved at p50 and % of the measured peak at the same thread count"))
    from .gate_tables import gpu_table, limiting_table, opencl_table
    out += [t for t in (limiting_table(rep["rows"], rep.get("validation")), opencl_table(rep["rows"]),
                        gpu_table(rep["rows"])) if t]
    bad = [r for r in rep["rows"] if r.get("status") != "ok"]
    out.append(("Failed, fallback, unsupported, skipped and lost rows", ["device", "model", "variant", "backend", "threads", "status", "reason"],
                [[cell(r.get("device")), r.get("model"), r.get("variant"), r.get("backend"), cell(r.get("threads")),
                  r.get("status"),
                  (r.get("reason") or "")] for r in bad], failure_summary(rep)))
    out += baseline_tables(rep) + labelled_table(rep) + release_ab_tables(rep)
    if rep.get("budget"):
        cols = ["device", "pipeline", "release", "variant", "backend", "threads", "runs", "p90_ms", "budget_ms",
                "headroom_ms", "fps", "passed"]
        out.append((f"Frame budget ({rep.get('device')})", cols,
                    [[("PASS" if e["passed"] else "FAIL") if c == "passed" else
                      runs_text(e) if c == "runs" else
                      cell(e.get(c, "ours" if c == "release" else None), 2) for c in cols]
                     for e in sorted(rep["budget"], key=lambda e: (e.get("device") or "", e["pipeline"], e["p90_ms"]))],
                    "pipeline p90 = sum of stage p90s x their runs a frame + measured pre/post-processing; "
                    "headroom = budget − p90; picture: what `blendbench run` runs on a picture"))
    out += video_tables(rep)
    roof = rep.get("roofline") or {}
    if roof.get("peak"):
        pk = roof["peak"]
        threads = sorted(pk.get("fp32_gflops", {}), key=int)
        out.append(("Measured peak", ["threads", "fp32 GFLOP/s", "int8 GOP/s", "copy GB/s"],
                    [[t, cell(pk["fp32_gflops"].get(t), 1), cell(pk.get("int8_gops", {}).get(t), 1),
                      cell(pk.get("bandwidth_gbs", {}).get(t), 1)] for t in threads],
                    f"torch matmul {pk.get('n')}×{pk.get('n')}, int8 kernel: {pk.get('int8_kernel')}"))
    if roof.get("costs"):
        out.append(("Work per variant (from the ONNX graph)", ["variant", "MFLOP", "weights KB", "activations KB",
                                                               "FLOP/byte"],
                    [[name, cell(c["flops"] / 1e6, 2), cell(c["weight_bytes"] / 1e3, 1),
                      cell(c["activation_bytes"] / 1e3, 1), cell(c.get("intensity"), 2)]
                     for name, c in sorted(roof["costs"].items()) if "flops" in c], ""))
    if cmp_ and cmp_.get("findings"):
        cols = ["device", "kind", "model", "variant", "backend", "threads", "baseline", "current", "change", "bound",
                "verdict"]
        out.append(("Comparison with the baseline", cols,
                    [[cell(f.get(c)) for c in cols] for f in cmp_["findings"]], cmp_.get("method", "")))
    ov = rep.get("overhead") or {}
    if ov.get("rows"):
        cols = ["variant", "backend", "threads", "p50_ms", "bare_p50_ms", "overhead_pct"]
        out.append(("Harness timing overhead vs a bare engine loop", cols,
                    [[cell(o.get(c)) for c in cols] for o in ov["rows"]],
                    f"median overhead {cell(ov.get('median_pct'), 2)} %"))
    if rep.get("protocol"):
        out.append(("Latency protocol", ["", ""], [[k, cell(v)] for k, v in rep["protocol"].items()], ""))
    if rep.get("versions"):
        out.append(("Versions", ["package", "version"], [[k, cell(v)] for k, v in sorted(rep["versions"].items())],
                    ""))
    if rep.get("machine"):
        out.append(("Machine", ["", ""], [[k, cell(v)] for k, v in rep["machine"].items()], ""))
    return out


def _md_cell(s) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def markdown_table(title: str, header: list[str], rows: list[list[str]], note: str = "") -> list[str]:
    """One (title, header, rows, note) table as markdown lines: a ``##`` title, the table (or "(none)"), the note."""
    lines = [f"## {title}", ""]
    if not rows:
        return lines + ["(none)", ""]
    if header != ["", ""]:
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    else:
        lines += ["| | |", "|---|---|"]
    lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in rows]
    if note:
        lines += ["", f"_{note}_"]
    return lines + [""]


def render_markdown(rep: dict, plot_files: dict[str, str], has_ops: bool = False) -> str:
    lines = [f"# blendbench report {rep['run_id']}", "", f"**{coverage_line(rep)}**", ""]
    lines += markdown_table(*first_screen_table(rep))
    plan = plan_table(rep)
    if plan:
        lines += markdown_table(*plan)
    if has_ops:
        lines += ["Per-op profiles: [ops.md](ops.md)", ""]
    for table in report_tables(rep):
        lines += markdown_table(*table)
    if plot_files:
        lines += ["## Plots", ""]
        from .plots import PLOTS

        lines += [f"![{PLOTS[k][0]}]({f})" for k, f in plot_files.items()]
        lines.append("")
    return "\n".join(lines)


def render_run(run_dir: str | Path) -> dict[str, Path]:
    """(Re)write report.md, report.html and plots/*.png from ``run_dir/report.json``."""
    from .plots import PLOTS

    run_dir = Path(run_dir)
    rep = load_report(run_dir)
    pngs = {k: fn(rep) for k, (_, fn) in PLOTS.items()}
    plot_dir = run_dir / "plots"
    plot_dir.mkdir(exist_ok=True)
    files = {}
    for k, png in pngs.items():
        target = plot_dir / f"{k}.png"
        if png:
            atomic_write(target, png)
            files[k] = f"plots/{k}.png"
        elif target.exists():
            target.unlink()
    from harness.report.sections import op_profile_tables
    ops = op_profile_tables(rep)
    atomic_write(run_dir / "report.md", render_markdown(rep, files, bool(ops)))
    atomic_write(run_dir / "report.html", render_html(rep, pngs, report_tables(rep), ops))
    for name, text in (("ops.md", "\n".join(f"# Per-op profiles, run {rep['run_id']}\n".splitlines() + [""] +
                                              [ln for t in ops for ln in markdown_table(*t)])),
                       ("ops.html", render_ops_html(rep, ops))):
        if ops:
            atomic_write(run_dir / name, text)
        elif (run_dir / name).exists():
            (run_dir / name).unlink()
    return {"json": run_dir / "report.json", "md": run_dir / "report.md", "html": run_dir / "report.html"}
