"""``blendbench validate DIR``: every variant on every runtime vs torch fp32, against thresholds."""
from __future__ import annotations

import argparse
import json

from harness.commands.options import add_ci_options, add_list_options
from harness.exitcodes import CLEAN, GATE_FAILURE, HELP
from harness.gate.validate import format_table, json_summary, validate_dir
from models.jsonsafe import json_clean


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "validate", help="Check every exported variant on its validation runtimes against torch fp32.",
        description="Run every variant in DIR/manifest.json on its validation runtimes (ONNX: onnxruntime; "
                    "TFLite: litert and tflite-runtime; the OpenCL engines are bench-only) next to torch fp32 on "
                    "the same held-out samples (clean and noisy). Reports max/mean abs diff, cosine of the "
                    "coefficient vectors and ΔMNE (pp) and checks them against thresholds per precision "
                    "and per output in its own units (worst coefficient p99, rotation error in degrees, landmark error "
                    "in pixels) against bounds per model x precision (defaults: harness/gate/thresholds.toml), vs the "
                    "checkpoint each variant was exported from (the manifest's sha256). Fails (exit 3) when a "
                    "runtime that ran the file gives numbers outside the bounds (any runtime), or when the "
                    "primary runtime (onnxruntime, litert) cannot load or run it. A secondary runtime "
                    "(tflite-runtime) that cannot load a variant is reported as 'FAIL (secondary: cannot run)' "
                    "and does not change the exit code. Missing runtimes are skipped. " + HELP)
    p.add_argument("dir", help="artifact directory written by `blendbench export --out DIR`")
    p.add_argument("--json", action="store_true", help='print {"variants": [...]} as JSON instead of the table')
    p.add_argument("--n", type=int, default=256, metavar="M", help="held-out samples per set (default 256)")
    p.add_argument("--seed", type=int, default=7, help="seed of the held-out sets (default 7)")
    add_list_options(p, threads=False,
                     backends_help="only these runtimes, comma-separated (default: onnxruntime, litert, tflite-runtime)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per runtime subprocess (default 300)")
    p.add_argument("--checkpoint", metavar="PT", help="the checkpoint the variants were exported from, if it is not "
                   "at the path the manifest records (found by the manifest's sha256; a different file is an error)")
    p.add_argument("--report-dir", metavar="DIR", help="also write validation.md and validation.json there")
    add_ci_options(p)


def run(args: argparse.Namespace) -> int:
    from models.errors import BadInput
    if args.n < 1:
        raise BadInput(f"--n {args.n}: must be at least 1")
    backends = args.backends
    if backends is not None:
        from harness.backends import VALIDATION_RUNTIMES
        known = list(dict.fromkeys(r for rs in VALIDATION_RUNTIMES.values() for r in rs))
        unknown = [b for b in backends if b not in known]
        if unknown:
            raise BadInput(f"--backends: {', '.join(unknown)} is not a validation runtime (known: {', '.join(known)})")
    result = validate_dir(args.dir, n=args.n, seed=args.seed, config=args.config, backends=backends,
                          timeout=args.timeout, progress=not args.json, report_dir=args.report_dir,
                          only_models=args.models,
                          checkpoint=args.checkpoint)
    if args.json:
        print(json.dumps(json_clean(json_summary(result)), indent=2))
    else:
        print(format_table(result))
    from harness.report.ci import write_ci_files
    write_ci_files(result, junit=args.junit, summary=args.summary_md, suite="blendbench validate")
    return CLEAN if result["passed"] else GATE_FAILURE
