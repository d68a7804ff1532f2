"""``blendbench report [RUN ...]``: re-render report.md / report.html from report.json; ``--tables``: the README's
markdown tables from stored runs; ``--example DIR``: a small example report; ``--history``: the static site over
the stored runs (``harness.report.history_site``)."""
from __future__ import annotations

import argparse

from harness.report.write import failure_summary, load_report, render_run, resolve_run


def register(subparsers) -> None:
    from harness.report.figures import TABLES
    p = subparsers.add_parser(
        "report",
        help="Render report.md / report.html from a stored run.",
        description="Re-render report.md, report.html (plots embedded as PNG) and plots/*.png of a run "
                    "from its report.json alone. RUN is a run directory, a run id under --reports, "
                    "or 'latest' (the newest run written by bench/nightly). --tables prints the README's markdown "
                    "tables instead (the wall table over every RUN given, the others from the last); --example DIR "
                    "writes a small example report (report.md and at most 3 of the report's plots, under 1 MB).",
    )
    p.add_argument("run", nargs="*", default=["latest"], metavar="RUN",
                   help="run directory, run id, or 'latest' (default)")
    p.add_argument("--reports", default="reports", help="reports folder holding run ids and 'latest' (default: reports)")
    p.add_argument("--tables", action="store_true", help="print the README's markdown tables of RUN (all of them "
                                                         "unless --table)")
    p.add_argument("--table", metavar="A,B", help=f"only these tables (implies --tables): {', '.join(TABLES)}")
    p.add_argument("--model", help="--tables validation, rows, int8: only this model (default: every model of the run)")
    p.add_argument("--backend", help="--tables ratios: only this backend (default all); int8, peak: this backend "
                                     "(default litert)")
    p.add_argument("--threads", type=int, default=1, help="--tables rows: rows of this thread count (default 1)")
    p.add_argument("--example", metavar="DIR", help="write a small example report of RUN into DIR")
    p.add_argument("--history", nargs="?", const="reports/history", metavar="DIR",
                   help="write a static site over the stored runs into DIR (default reports/history): per model "
                        "and variant the trend of latency and accuracy, change points marked, links to each run's "
                        "report")
    p.add_argument("--db", default=None, help="--history: the history database (default: reports/history.sqlite)")
    p.add_argument("--mode", choices=("full", "quick"), help="--history: runs of this mode (default: the newest run's)")
    p.add_argument("--device", help="--history: one device's runs (default: every device)")


def run(args: argparse.Namespace) -> int:
    from models.errors import BadInput
    if args.history is not None:
        return history_site(args)
    runs = [resolve_run(r, args.reports) for r in args.run]
    tables = args.tables or args.table is not None
    if not tables and args.example is None:
        for run_dir in runs:
            paths = render_run(run_dir)
            rep = load_report(run_dir)
            print(f"{rep['run_id']}: {len(rep['rows'])} rows; {failure_summary(rep)}")
            for kind in ("json", "md", "html"):
                print(f"  {kind:4s} {paths[kind]}")
        return 0
    from harness.report.figures import TABLES, figure_tables, tables_markdown, write_example
    reps = [load_report(r) for r in runs]
    if tables:
        names = TABLES if args.table is None else tuple(x.strip() for x in args.table.split(",") if x.strip())
        if args.threads < 1:
            raise BadInput(f"--threads {args.threads}: must be at least 1")
        print(f"<!-- blendbench report {' '.join(args.run)} --table {','.join(names)}: run "
              f"{', '.join(r['run_id'] for r in reps)} -->\n")
        print(tables_markdown(figure_tables(reps, names, args.model, args.backend, args.threads)), end="")
    if args.example is not None:
        if len(reps) != 1:
            raise BadInput(f"--example writes the report of one run ({len(reps)} given)")
        res = write_example(reps[0], args.example, args.run[0])
        print(f"{reps[0]['run_id']}: example report in {args.example} ({len(res['files'])} files, "
              f"{res['bytes'] / 1e3:.0f} kB): " + ", ".join(p.name for p in res["files"]))
    return 0


def history_site(args: argparse.Namespace) -> int:
    from pathlib import Path

    from harness.history.store import DEFAULT_DB, History
    from harness.report.history_site import write_history_site
    from models.errors import BadInput
    db = args.db or str(DEFAULT_DB)
    if "://" not in db and not Path(db).is_file():
        raise BadInput(f"{db}: no history database (run `blendbench nightly` first, or give --db)")
    with History(db, create=False) as h:
        res = write_history_site(h, args.history, mode=args.mode, device=args.device)
    print(f"history site: {res['index']} ({res['runs']} {res['mode']} runs, {len(res['pages'])} model pages, "
          f"{res['changes']} change points; {res['method']})")
    return 0
