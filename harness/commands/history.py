"""``blendbench history``: the stored runs, per-device per-key p50 trends, an optional trend plot; ``--changes``:
change points over the runs (``harness.history.changepoints``) and the stored instruction counts; ``--load``:
stored report folders into the database (a history rebuilt from kept report.json files)."""
from __future__ import annotations

import argparse
import json

from harness.history.store import DEFAULT_DB, History


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "history",
        help="Show (and plot) stored nightly runs and trends.",
        description="Print the runs stored by `blendbench nightly` (newest first: status, rows ok/failed, "
                    "regressions) and, per model variant x backend x threads, the p50 trend over the shown "
                    "runs. --plot draws p50 per variant x backend over runs to a PNG; --json prints it all "
                    "as JSON instead of tables.",
    )
    p.add_argument("--db", default=str(DEFAULT_DB),
                   help=f"history database: SQLite path / sqlite:///path or postgresql://... (default: {DEFAULT_DB})")
    p.add_argument("--device", help="only this device's runs and rows (default: every device, each its own trend)")
    p.add_argument("--limit", type=int, default=None,
                   help="show the newest N runs (default: 20; with --changes every stored run)")
    p.add_argument("--mode", choices=["quick", "full", "adhoc"], help="only runs of this mode")
    p.add_argument("--plot", metavar="OUT.png", help="write a p50-over-runs plot here")
    p.add_argument("--json", action="store_true", help="print runs and trends as JSON")
    p.add_argument("--changes", action="store_true",
                   help="change points over the runs (ruptures PELT): whole-run shifts and row steps, each with "
                        "the commit / file sha256 / runtime version / CPU change that coincides with it; and the "
                        "stored instruction counts with their comparisons")
    p.add_argument("--load", nargs="+", metavar="REPORT", default=None,
                   help="store these report.json files (or folders holding them, searched recursively) in --db "
                        "first, skipping runs already stored")


def _spark(values: list[float]) -> str:
    bars = "▁▂▃▄▅▆▇█"
    lo, hi = min(values), max(values)
    return "".join(bars[int((v - lo) / (hi - lo) * 7)] if hi > lo else bars[3] for v in values)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    if args.load:
        print(load_reports(args.db, args.load))
    if args.changes:
        return _print_changes(args)
    with History(args.db, create=False) as h:
        runs = h.runs(mode=args.mode, limit=args.limit or 20, device=args.device)
        series = h.series(mode=args.mode, limit=args.limit or 20, device=args.device)
        label = h.path
    trends = [{"model": k[0], "variant": k[1], "backend": k[2], "threads": k[3], "device": k[4],
               "runs": [r for r, _ in v], "p50_ms": [p for _, p in v]}
              for k, v in sorted(series.items(), key=lambda kv: (kv[0][4], *kv[0][:4]))]
    if args.plot:
        from harness.report.plots import history_png

        with open(args.plot, "wb") as f:
            f.write(history_png(trends))
    if args.json:
        print(json.dumps({"runs": runs, "trends": trends}, indent=1, default=str))
        return 0
    con = Console(width=160)
    t = Table(title=f"runs in {label} (newest first)")
    for c in ("run", "devices", "git sha", "mode", "status", "ok", "failed", "skipped", "lost", "regressions",
              "summary"):
        t.add_column(c, overflow="fold")
    for r in runs:
        t.add_row(r["run_id"], ", ".join(r["devices"]) or "–", (r["git_sha"] or "–")[:12], r["mode"] or "–",
                  r["status"], str(r["n_ok"]), str(r["n_failed"]), str(r["n_skipped"]), str(r.get("n_lost") or 0),
                  "–" if r["regressions"] is None else str(r["regressions"]), r["summary"] or "")
    con.print(t)
    t = Table(title="p50 trend per device x variant x backend x threads (oldest -> newest)")
    for c in ("device", "variant", "backend", "threads", "runs", "first ms", "last ms", "change", "trend"):
        t.add_column(c)
    for tr in trends:
        p = tr["p50_ms"]
        t.add_row(tr["device"], tr["variant"], tr["backend"], str(tr["threads"]), str(len(p)), f"{p[0]:.4f}",
                  f"{p[-1]:.4f}", f"{100 * (p[-1] / p[0] - 1):+.1f}%", _spark(p))
    con.print(t)
    if args.plot:
        con.print(f"plot: {args.plot}")
    return 0


def load_reports(db: str, paths: list[str]) -> str:
    """Store every report.json under ``paths`` that is a nightly's (it has a run id and rows) and not stored yet."""
    from pathlib import Path

    from models.errors import BadInput

    files = []
    for p in map(Path, paths):
        if not p.exists():
            raise BadInput(f"{p}: no such file or folder")
        files += [p] if p.is_file() else sorted(p.rglob("report.json"))
    stored, skipped = 0, []
    with History(db) as h:
        have = {r["run_id"] for r in h.runs()}
        for f in files:
            try:
                rep = json.loads(f.read_text())
            except (OSError, ValueError) as e:
                raise BadInput(f"{f}: not a readable report.json ({e})") from None
            if not isinstance(rep, dict) or not rep.get("run_id") or not isinstance(rep.get("rows"), list):
                skipped.append(f"{f} (no run id or rows)")
            elif rep["run_id"] in have:
                skipped.append(f"{f} (run {rep['run_id']} already stored)")
            else:
                h.store_run(rep, f)
                have.add(rep["run_id"])
                stored += 1
    note = f"; skipped {len(skipped)}: {'; '.join(skipped[:5])}" if skipped else ""
    return f"stored {stored} run(s) in {db}{note}"


def _print_changes(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from harness.history.changepoints import find_changes
    from harness.history.counts import count_finding

    with History(args.db, create=False) as h:
        res = find_changes(h, device=args.device, mode=args.mode, limit=args.limit)
        counts = h.counts()
    prev: dict = {}
    for c in counts:
        key = (c["model"], c["variant"], c["backend"], c["valgrind_isa"])
        c["comparison"] = count_finding(c, prev.get(key))
        prev[key] = c
    if args.json:
        print(json.dumps({**res, "instruction_counts": counts}, indent=1, default=str))
        return 0
    con = Console(width=200)
    con.print(f"{res['runs']} run(s), {res['rows']} row series; {res['method']}")
    t = Table(title="change points (oldest first)")
    for col in ("first run after", "scope", "variant", "backend", "threads", "step", "cause", "what changed"):
        t.add_column(col, overflow="fold")
    for c in res["changes"]:
        t.add_row(c["run_after"], c["scope"], c["variant"] or "every row", c["backend"] or "–",
                  "–" if c["threads"] is None else str(c["threads"]), f"{c['step_pct']:+.1f}%", c["cause"],
                  "; ".join(f"{k} {v}" for k, v in c["changes"].items()) or "nothing recorded")
    con.print(t)
    t = Table(title="instruction counts (valgrind, 1 thread; oldest first)")
    for col in ("created", "variant", "backend", "runtime", "valgrind", "kernels", "M instr / invoke", "vs previous"):
        t.add_column(col, overflow="fold")
    for c in counts:
        f = c["comparison"]
        t.add_row(c["created"][:19], c["variant"], c["backend"], c.get("runtime_version") or "–", c["valgrind_isa"],
                  c.get("kernel_isa") or "–", f"{c['ir_per_invoke'] / 1e6:.4f}",
                  "first count" if f is None else f"{f['verdict']} ({f['change_pct']:+.3f} %)")
    con.print(t)
    return 0
