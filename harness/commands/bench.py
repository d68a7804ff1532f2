"""``blendbench bench DIR``: latency + accuracy rows per variant × backend × threads."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from harness.bench import format_rows, run_bench
from harness.validate import json_clean


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="Measure latency and accuracy per model variant x backend x threads.",
        description="Benchmark every variant in DIR/manifest.json and the torch fp32 reference on every backend "
                    "that loads it, for each thread count. Each configuration runs in its own subprocess with a "
                    "timeout (a crash or hang becomes a failed row); repeats are interleaved round-robin; each "
                    "worker reports load time, p50/p90/p99/mean/std/min, peak RSS and a bare engine-loop p50 "
                    "(harness overhead); MNE and ΔMNE vs torch fp32 come from the same held-out set. "
                    "Backends that are missing give rows 'skipped: <reason>'. Exits 1 if any row failed.")
    p.add_argument("dir", help="artifact directory written by `blendbench export --out DIR`")
    p.add_argument("--backend", metavar="A,B", help="comma-separated backends (default: all)")
    p.add_argument("--threads", default="1,2", metavar="1,2", help="comma-separated thread counts (default 1,2)")
    p.add_argument("--quick", action="store_true", help="short smoke run: 1 repeat, ~0.1 s per config, 32 samples")
    p.add_argument("--repeats", type=int, metavar="R", help="interleaved repeats per config (default 3; quick 1)")
    p.add_argument("--n", type=int, metavar="N", help="held-out samples for MNE (default 256; quick 32)")
    p.add_argument("--no-accuracy", action="store_true", help="latency only")
    p.add_argument("--timeout", type=float, metavar="S", help="seconds per subprocess (default 180; quick 60)")
    p.add_argument("--json", action="store_true", help="print the whole result (rows, machine, versions) as JSON")
    p.add_argument("--out", metavar="FILE", help="also write the JSON result to FILE")


def run(args: argparse.Namespace) -> int:
    from models.errors import BadInput
    try:
        threads = [int(t) for t in args.threads.split(",") if t.strip()]
    except ValueError:
        raise BadInput(f"--threads {args.threads!r}: expected comma-separated integers like 1,2") from None
    if args.repeats is not None and args.repeats < 1:
        raise BadInput(f"--repeats {args.repeats}: must be at least 1")
    backends = [b.strip() for b in args.backend.split(",") if b.strip()] if args.backend else None
    result = run_bench(args.dir, backends=backends, threads=threads, quick=args.quick, repeats=args.repeats,
                       progress=not args.json, n_eval=args.n, accuracy=not args.no_accuracy, timeout=args.timeout)
    text = json.dumps(json_clean(result), indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text if args.json else format_rows(result))
    return 1 if any(r["status"] == "failed" for r in result["rows"]) else 0
