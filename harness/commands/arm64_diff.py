"""``blendbench arm64-diff``: every TFLite file's outputs on LiteRT's x86 and aarch64 kernels, side by side."""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from models.errors import BadInput


def register(subparsers) -> None:
    from harness.backends.arm64_root import CPUS, DEFAULT_CPU
    p = subparsers.add_parser(
        "arm64-diff", help="Max |x86 - aarch64| per output of every TFLite file (LiteRT's aarch64 build, qemu-user).",
        description="Runs every TFLite file of the artifact folders (and MediaPipe's released files with "
                    "--baselines) on ai-edge-litert's x86 build and on its aarch64 build under qemu-user "
                    f"(blendbench setup-runtimes --only arm64) for each CPU model, on the same held-out samples, "
                    "and prints per file and output the largest difference and the output's range. Accuracy "
                    "only: no time is reported.")
    p.add_argument("dirs", nargs="*", help="artifact folders (manifest.json); default: artifacts")
    p.add_argument("--baselines", action="store_true",
                   help="also MediaPipe's released files (.cache/baselines/mediapipe, blendbench fetch-baselines)")
    p.add_argument("--cpus", default=DEFAULT_CPU, help=f"comma-separated qemu CPU models, of {', '.join(CPUS)} "
                                                      f"(default {DEFAULT_CPU})")
    p.add_argument("--n", type=int, default=8, help="held-out samples per set (clean and noisy; default 8)")
    p.add_argument("--seed", type=int, default=7, help="held-out sampling seed (default 7, the bench's)")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="seconds per worker (default 120; the aarch64 workers get 10x, the backend's timeout_scale)")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of the table")
    p.add_argument("--out", help="also write the JSON result to this file")


def run(args: argparse.Namespace) -> int:
    from harness.backends.arm64_root import CPUS
    from harness.timing.arm64 import diff_table, format_diff_table
    cpus = [c.strip() for c in args.cpus.split(",") if c.strip()]
    bad = [c for c in cpus if c not in CPUS]
    if bad or not cpus:
        raise BadInput(f"--cpus {args.cpus!r}: each one of {', '.join(CPUS)}")
    if args.n < 1:
        raise BadInput(f"--n {args.n}: at least 1 sample per set")
    dirs = list(args.dirs) or ["artifacts"]
    if args.baselines:
        from harness.imports.baselines import cache_dir
        dirs.append(str(cache_dir() / "mediapipe"))
    for d in dirs:
        if not (Path(d) / "manifest.json").is_file():
            raise BadInput(f"{d}: no manifest.json (blendbench export --out {d}, or fetch-baselines)")
    with tempfile.TemporaryDirectory(prefix="bb-arm64-") as work:
        try:
            res = diff_table(dirs, cpus, args.n, args.seed, work, args.timeout,
                             step=lambda m: print(f"arm64-diff: {m}", flush=True))
        except RuntimeError as e:
            raise BadInput(str(e)) from None
    text = json.dumps(res, indent=1)
    if args.out:
        from models.atomic import atomic_write
        atomic_write(args.out, text)
    print(text if args.json else format_diff_table(res))
    print(f"x86 and aarch64 builds: {res['versions']}; {args.n} samples per set (clean + noisy), seed {args.seed}")
    return 0
