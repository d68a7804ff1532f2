"""``blendbench report [RUN ...]``: re-render report.md / report.html from report.json; ``--tables``: the README's
markdown tables from stored runs; ``--example DIR``: a small example report."""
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


def run(args: argparse.Namespace) -> int:
    from models.errors import BadInput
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
