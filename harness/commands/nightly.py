"""``blendbench nightly``: parse the options, run :func:`harness.nightly.run_nightly`, print its summary line."""
from __future__ import annotations

import argparse

from harness.commands.options import ListArg, add_ci_options, add_labelled_options, add_list_options
from harness.exitcodes import HELP
from harness.history.store import DEFAULT_DB
from harness.nightly import DEFAULT_MODELS, NightlyOptions, run_nightly, run_summary
from harness.history.regression import DEFAULT_ALPHA, DEFAULT_K


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "nightly",
        help="export -> validate -> bench -> report -> history -> regression check.",
        description="The whole pipeline on the shipped weights: export every variant of --models to --out, "
                    "validate them on every runtime against torch fp32, benchmark each variant x backend x "
                    "threads in subprocesses, count FLOPs/bytes and measure the machine's peak (roofline), "
                    "check the frame budget, write reports/<run-id>/report.{json,md,html}, store the run in the "
                    "history (SQLite or PostgreSQL, one transaction) and compare each device with the median "
                    "of its last k stored runs of the same mode. With --cluster each bench job runs on the host "
                    "that owns its device; a row of another artifact sha256 starts a new baseline. One-line summary; the "
                    "report is written in every case. " + HELP + " --budget plans the night: expensive, "
                    "low-information work (the video step, per-op profiles, others' registered checks) rotates "
                    "so that each runs at least once in its number of nights (harness/timing/rotation.py); the "
                    "report lists what ran, what rotated and when it last ran.",
    )
    p.add_argument("--quick", action="store_true",
                   help="short smoke run: every variant x backend at 1 thread (unless --threads), 1 repeat, fewer "
                        "timed runs, 16 held-out samples per set, 5 video sequences; the same artifacts as the full run")
    p.add_argument("--out", default="artifacts", help="artifact folder for export (default: artifacts/)")
    p.add_argument("--db", default=str(DEFAULT_DB),
                   help=f"history database: a SQLite path or sqlite:///path, or postgresql://user@host/db "
                        f"for a history shared by many hosts (default: {DEFAULT_DB})")
    p.add_argument("--reports", default="reports", help="reports folder (default: reports/)")
    p.add_argument("--models", action=ListArg, nargs="+", default=list(DEFAULT_MODELS), metavar="A,B",
                   help=f"registered models to export and bench (default: {','.join(DEFAULT_MODELS)})")
    add_list_options(p, models=False, threads_default=None, spaces=True,
                     backends_help="backends to bench (default: all registered)",
                     threads_help="comma-separated thread counts (default: 1,2; with --quick 1)",
                     config_help="thresholds TOML for validate, bench and the regression check (default: "
                                 "harness/gate/thresholds.toml)")
    p.add_argument("--json", action="store_true",
                   help="print the run_summary as JSON (run id, status, failed steps, regressions, ratios, report)")
    p.add_argument("--repeats", type=int, help="interleaved repeats per row (default: the bench's, fewer with --quick)")
    p.add_argument("--device", help="device profile in harness/timing/devices.toml this machine is (its rows, history and "
                                    "budget; default: the file's default)")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="bench on the device hosts of a Ray cluster instead of here: ray://HEAD:CLIENT_PORT, "
                        "HEAD:PORT or auto (docs/team.md); export and validate still run here")
    p.add_argument("--devices", nargs="+", help="with --cluster: only these devices (default: every device host)")
    p.add_argument("-k", "--baseline-runs", type=int, default=DEFAULT_K,
                   help=f"baseline = median of the last K stored runs (default: {DEFAULT_K})")
    p.add_argument("--alpha", type=float, default=DEFAULT_ALPHA,
                   help=f"false-alarm level of the latency check per run, split over its rows "
                        f"(Bonferroni; default: {DEFAULT_ALPHA})")
    p.add_argument("--variants", default="*",
                   help="export only these format.precision globs, e.g. 'onnx.fp32,tflite.*' (default: all)")
    add_labelled_options(p)
    p.add_argument("--baseline", dest="release_baseline", metavar="NAME",
                   help="the release the release A/B step compares every file with (default: the newest tagged; "
                        "`blendbench release tag`); exit 1 when a shipped file is SLOWER than its counterpart")
    p.add_argument("--no-baselines", dest="baselines", action="store_false",
                   help="leave out MediaPipe's released models (baseline rows; `blendbench fetch-baselines`)")
    p.add_argument("--op-profiles", dest="op_profiles", action="store_true", default=None,
                   help="per-op profiles of each variant x backend (default: on, off with --quick)")
    p.add_argument("--checkpoint", help="with one model in --models: export (and compare against) these weights "
                   "instead of the shipped ones")
    p.add_argument("--budget", metavar="DURATION",
                   help="time budget of a full nightly: 10m, 600s, 1h; 0 = none, everything runs (default: 10m; "
                        "a --quick run never rotates)")
    p.add_argument("--lock-wait", type=float, default=10.0,
                   help="seconds to wait for another nightly's lock before refusing (default: 10)")
    add_ci_options(p)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    res = run_nightly(NightlyOptions.from_namespace(args), Console(stderr=True))
    line, status = run_summary(res)
    if args.json:
        import json

        from harness.nightly import json_verdict
        from models.jsonsafe import json_clean
        print(json.dumps(json_clean(json_verdict(res, line, status)), indent=1, default=str))
    else:
        print(line)
    if args.junit or args.summary_md:
        from harness.report.ci import write_ci_files
        report = res["report"]
        if res.get("coverage") and not report.get("coverage"):
            report = {**report, "coverage": res["coverage"]}
        write_ci_files(report, junit=args.junit, summary=args.summary_md, suite="blendbench nightly",
                       title=f"nightly {report.get('run_id')}: {res['run_dir'] / 'report.html'}")
    return status
