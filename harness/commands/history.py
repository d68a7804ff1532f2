"""``blendbench history``: the stored runs, per-device per-key p50 trends, an optional trend plot."""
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
    p.add_argument("--limit", type=int, default=20, help="show the newest N runs (default: 20)")
    p.add_argument("--mode", choices=["quick", "full", "adhoc"], help="only runs of this mode")
    p.add_argument("--plot", metavar="OUT.png", help="write a p50-over-runs plot here")
    p.add_argument("--json", action="store_true", help="print runs and trends as JSON")


def _spark(values: list[float]) -> str:
    bars = "▁▂▃▄▅▆▇█"
    lo, hi = min(values), max(values)
    return "".join(bars[int((v - lo) / (hi - lo) * 7)] if hi > lo else bars[3] for v in values)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    with History(args.db, create=False) as h:
        runs = h.runs(mode=args.mode, limit=args.limit, device=args.device)
        series = h.series(mode=args.mode, limit=args.limit, device=args.device)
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
