"""``blendbench bench DIR``: latency + accuracy rows per variant × backend × threads."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from harness.timing.bench import run_bench
from harness.timing.rows import format_rows
from harness.commands.options import add_ci_options, add_labelled_options, add_list_options
from harness.history.store import DEFAULT_DB
from models.atomic import atomic_write
from models.jsonsafe import json_clean
from harness.exitcodes import CLEAN, GATE_FAILURE, HELP


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="Measure latency and accuracy per model variant x backend x threads.",
        description="Benchmark every variant in DIR/manifest.json and the torch fp32 reference on every backend "
                    "that loads it, for each thread count. Each configuration runs in its own subprocess with a "
                    "timeout (a crash or hang becomes a failed row); repeats are interleaved round-robin; each "
                    "worker reports load time, p50/p90/p99/mean/std/min, peak RSS and a bare engine-loop p50 "
                    "(harness overhead); each row's own outputs (this backend, this thread count) are checked on the "
                    "held-out sets against the bounds of harness/gate/thresholds.toml: a miss makes the row "
                    "'failed: accuracy (<metric> <value> > <bound>)'. OpenCL rows carry their proof of device; a net "
                    "run on the CPU target is 'fallback: ran on CPU'. Engine limits known per engine version "
                    "(harness/gate/known_limits.toml) are 'unsupported (known: ...)'. Backends that are missing give "
                    "rows 'skipped: <reason>'. " + HELP)
    p.add_argument("dir", help="artifact directory written by `blendbench export --out DIR`")
    add_list_options(p, threads_default=[1, 2])
    p.add_argument("--quick", action="store_true", help="short smoke run: 1 repeat, ~0.1 s per config, 32 samples")
    p.add_argument("--repeats", type=int, metavar="R", help="interleaved repeats per config (default 3; quick 1)")
    p.add_argument("--n", type=int, metavar="N", help="held-out samples for MNE (default 256; quick 32)")
    p.add_argument("--no-accuracy", action="store_true", help="latency only")
    add_labelled_options(p)
    p.add_argument("--timeout", type=float, metavar="S", help="seconds per subprocess (default 180; quick 60)")
    p.add_argument("--checkpoint", metavar="PT", help="the variants' source checkpoint, if not at the recorded path")
    p.add_argument("--json", action="store_true", help="print the whole result (rows, machine, versions) as JSON")
    p.add_argument("--out", metavar="FILE", help="also write the JSON result to FILE")
    p.add_argument("--store", action="store_true",
                   help="also write reports/<run-id>/report.{json,md,html} and store the run in the history "
                        "(mode 'adhoc'), so `blendbench report` / `history` / `compare` see it")
    p.add_argument("--reports", default="reports", help="reports folder for --store (default: reports)")
    p.add_argument("--db", default=str(DEFAULT_DB), help=f"history database for --store (default: {DEFAULT_DB})")
    add_ci_options(p)


def run(args: argparse.Namespace) -> int:
    from models.errors import BadInput
    if args.repeats is not None and args.repeats < 1:
        raise BadInput(f"--repeats {args.repeats}: must be at least 1")
    result = run_bench(args.dir, backends=args.backends, threads=args.threads or [1, 2], quick=args.quick,
                       repeats=args.repeats, progress=not args.json, n_eval=args.n, accuracy=not args.no_accuracy,
                       timeout=args.timeout, config=args.config, only_models=args.models,
                       eval_images=args.eval_images, eval_data=args.eval_data,
                       checkpoint=args.checkpoint)
    text = json.dumps(json_clean(result), indent=2)
    if args.out:
        atomic_write(args.out, text + "\n")
    print(text if args.json else format_rows(result))
    if args.store:
        run_dir = store_bench(result, args.dir, args.reports, args.db)
        print(f"stored as run {run_dir.name}: {run_dir / 'report.html'}")
    from harness.report.ci import write_ci_files
    write_ci_files(result, junit=args.junit, summary=args.summary_md, suite="blendbench bench")
    return GATE_FAILURE if any(r["status"] == "failed" for r in result["rows"]) else CLEAN


def store_bench(result: dict, artifact_dir: str, reports: str, db: str) -> Path:
    """A bench result as a run: report folder + history row set (mode "adhoc")."""
    from harness.history.store import History
    from harness.report.write import build_report, write_report
    from quantization.manifest import load_manifest
    try:
        manifest = load_manifest(artifact_dir)
    except Exception:   # a partly broken folder was benched row by row; its report lists no artifacts
        manifest = None
    report = build_report(result, manifest=manifest, mode="adhoc", extra={"command": "bench"})
    run_dir = write_report(report, reports)
    with History(db) as h:
        h.store_run(report, run_dir / "report.json")
    return run_dir
