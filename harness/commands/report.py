"""``blendbench report [RUN_DIR|RUN_ID|latest]``: re-render report.md / report.html from report.json."""
from __future__ import annotations

import argparse

from harness.report.write import failure_summary, load_report, render_run, resolve_run


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="Render report.md / report.html from a stored run.",
        description="Re-render report.md, report.html (plots embedded as PNG) and plots/*.png of a run "
                    "from its report.json alone. RUN is a run directory, a run id under --reports, "
                    "or 'latest' (the newest run written by bench/nightly).",
    )
    p.add_argument("run", nargs="?", default="latest", metavar="RUN",
                   help="run directory, run id, or 'latest' (default)")
    p.add_argument("--reports", default="reports", help="reports folder holding run ids and 'latest' (default: reports)")


def run(args: argparse.Namespace) -> int:
    run_dir = resolve_run(args.run, args.reports)
    paths = render_run(run_dir)
    rep = load_report(run_dir)
    print(f"{rep['run_id']}: {len(rep['rows'])} rows; {failure_summary(rep)}")
    for kind in ("json", "md", "html"):
        print(f"  {kind:4s} {paths[kind]}")
    return 0
