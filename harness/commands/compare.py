"""``blendbench compare A B``: two runs, report folders or artifact folders; verdict per configuration."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from harness.commands.options import add_labelled_options, add_list_options
from harness.history.store import DEFAULT_DB


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "compare",
        help="Compare two releases: runs, report folders or artifact folders (benched together).",
        description="A and B are run ids (reports/<id> or the history database), report folders, or artifact "
                    "folders (manifest.json). Two artifact folders are benchmarked together in one interleaved "
                    "run, so the latency ratio B/A is paired per pass; two runs are compared from their stored "
                    "repeats, the interval widened by each run's run-to-run noise (the history's estimate from "
                    "its last runs, else an assumed prior). Per (model, variant kind, backend, threads): each "
                    "repeat's statistic (the regression check's: p10, or p50 for older rows), the ratio B/A "
                    "with a 95 %% interval, accuracy deltas B - A (an interval where both rows store per-sample "
                    "errors), bytes, and a verdict: worse / better / same within noise / unknown (the interval "
                    "crosses the tolerance) / not compared (one repeat: no interval). Exit 1 when B is worse "
                    "anywhere (latency interval above 1 + --tolerance, an MNE interval above the precision's "
                    "ΔMNE bound, or B outside its bounds where A is inside), 0 otherwise, 2 on bad input.")
    p.add_argument("a", metavar="A", help="the release to compare against (run id, report folder, artifact folder)")
    p.add_argument("b", metavar="B", nargs="?", help="the candidate (not with --runtime)")
    p.add_argument("--runtime", metavar="DIST==OLD",
                   help="runtime upgrade A/B instead: every variant of artifact folder A on the release OLD of a "
                        "pinned runtime (its side venv, built on first use) against the current one, latency "
                        "paired per pass and judged on the release A/B's 3 %% margin (not --tolerance), accuracy on the same "
                        "samples (harness.upgrades.runtime_ab): onnxruntime==1.31.1 or ai-edge-litert==2.2.0")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.add_argument("--html", metavar="FILE", help="also write an HTML page of the comparison")
    p.add_argument("--tolerance", type=float, default=5.0, metavar="PCT",
                   help="latency change inside ±PCT %% counts as the same (default 5)")
    p.add_argument("--reports", default="reports", help="reports folder for run ids (default: reports)")
    p.add_argument("--db", default=str(DEFAULT_DB), help=f"history database for run ids (default: {DEFAULT_DB})")
    add_list_options(p, config_help="thresholds TOML: the ΔMNE bounds per precision (default harness/gate/thresholds.toml)")
    p.add_argument("--quick", action="store_true", help="artifact folders: short protocol (3 repeats)")
    p.add_argument("--repeats", type=int, default=None, metavar="R",
                   help="artifact folders: interleaved repeats per configuration (default 5; quick 3)")
    p.add_argument("--n", type=int, metavar="N", help="artifact folders: held-out samples for MNE (default 256; quick 32)")
    add_labelled_options(p)


def run(args: argparse.Namespace) -> int:
    from harness.compare import (MIN_REPEATS, bench_artifacts, comparison_html, comparison_table, compare_sides,
                                 is_artifact_dir, load_run)
    from harness.gate.validate import json_clean
    from harness.gate.bounds import load_thresholds
    from models.errors import BadInput

    if args.runtime:
        from harness.upgrades.runtime_ab import run_command
        return run_command(args)
    if args.b is None:
        raise BadInput("compare needs A and B (or --runtime DIST==OLD with A)")
    thresholds = load_thresholds(args.config)
    if args.tolerance < 0:
        raise BadInput(f"--tolerance {args.tolerance}: must be >= 0")
    arts = [is_artifact_dir(x) for x in (args.a, args.b)]
    history = None          # stored runs measuring the run-to-run noise (two stored runs only)
    if all(arts):
        repeats = args.repeats or (3 if args.quick else 5)
        if repeats < MIN_REPEATS:
            raise BadInput(f"--repeats {repeats}: a paired interval needs at least {MIN_REPEATS}")
        a, b, _ = bench_artifacts(args.a, args.b, backends=args.backends, threads=args.threads or (1, 2),
                                  quick=args.quick, repeats=repeats, progress=not args.json, n_eval=args.n,
                                  config=args.config, only_models=args.models,
                                  eval_images=args.eval_images, eval_data=args.eval_data)
    elif any(arts):
        raise BadInput("compare two artifact folders (benched together) or two runs, not one of each")
    else:
        a, b = load_run(args.a, args.reports, args.db), load_run(args.b, args.reports, args.db)
        for side in (a, b):
            side["rows"] = [r for r in side["rows"] if _selected(r, args)]
        history = noise_window(args.db, a, b)
    doc = compare_sides(a, b, thresholds, tol=args.tolerance / 100, history=history)
    if args.html:
        Path(args.html).write_text(comparison_html(json_clean(doc)))
    print(json.dumps(json_clean(doc), indent=1) if args.json else comparison_table(doc))
    return 1 if doc["verdict"] == "worse" else 0


def _selected(row: dict, args) -> bool:
    import fnmatch
    return ((not args.backends or row["backend"] in args.backends)
            and (not args.threads or int(row["threads"]) in args.threads)
            and (not args.models or any(fnmatch.fnmatch(row["model"], m) for m in args.models)))


def noise_window(db: str, a: dict, b: dict) -> list[dict] | None:
    """The history's last ``NOISE_WINDOW`` runs but B (of A's mode, and of A's device when its rows name one):
    what the run-to-run noise of two stored runs is measured on; None without a history database."""
    from harness.history.statistic import NOISE_WINDOW
    from harness.history.store import History
    if not Path(db).is_file():
        return None
    devices = {r.get("device") for r in a["rows"] if r.get("device")}
    with History(db, create=False) as h:
        return h.recent(NOISE_WINDOW, mode=a.get("mode"), exclude=b.get("run_id"),
                        device=next(iter(devices)) if len(devices) == 1 else None)
