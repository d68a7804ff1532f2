"""``blendbench count``: instructions per invoke of given files or artifact folders under valgrind, on demand."""
from __future__ import annotations

import argparse
import fnmatch
import json
from pathlib import Path

from models.errors import BadInput


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "count",
        help="Instructions per invoke under valgrind (LiteRT / ONNX Runtime, 1 thread).",
        description="Count the instructions one invoke of each file takes (valgrind's cachegrind, Ir; two runs of "
                    "N1 and N2 invokes so the process start cancels): TFLite files on LiteRT, ONNX files on ONNX "
                    "Runtime, 1 thread. A folder with a manifest.json counts its variants (--variants); a file is "
                    "counted as it is. --store keeps each count in the history and compares it with the newest "
                    "stored count of the same model x variant x backend on the same valgrind ISA level "
                    "(a change >= 0.5 %% is a finding). Method: docs/regression.md.",
    )
    p.add_argument("paths", nargs="+", metavar="DIR|FILE", help="artifact folders (manifest.json) or model files")
    p.add_argument("--variants", default="*", help="comma-separated globs over variant names (default: all)")
    p.add_argument("--name", help="a single FILE's variant name (default: the file's stem)")
    p.add_argument("--model", default="file", help="a single FILE's model name (default: file)")
    p.add_argument("--n1", type=int, default=None, help="invokes of the first run (default: the module's N1)")
    p.add_argument("--n2", type=int, default=None, help="invokes of the second run (default: the module's N2)")
    p.add_argument("--store", action="store_true", help="store the counts in --db and compare each with the last")
    p.add_argument("--db", default="reports/history.sqlite", help="history database (default: reports/history.sqlite)")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")


def _targets(args) -> list[dict]:
    from harness.history.counts import count_targets
    from harness.timing.instructions import COUNTED
    from quantization.manifest import load_manifest

    globs = [g.strip() for g in args.variants.split(",") if g.strip()]
    out = []
    for p in map(Path, args.paths):
        if p.is_dir():
            if not (p / "manifest.json").is_file():
                raise BadInput(f"{p}: no manifest.json (export or import into it first)")
            got = [t for t in count_targets(p, load_manifest(p))
                   if any(fnmatch.fnmatch(t["variant"], g) for g in globs)]
            if not got:
                raise BadInput(f"{p}: no TFLite or ONNX variant matches --variants {args.variants}")
            out += got
        elif p.is_file():
            fmt = p.suffix.lstrip(".")
            if fmt not in COUNTED:
                raise BadInput(f"{p}: not a .tflite or .onnx file")
            from quantization.manifest import sha256_file
            out.append({"model": args.model, "variant": args.name or p.stem, "format": fmt, "precision": None,
                        "sha256": sha256_file(p), "op_counts": None, "path": str(p), "backend": COUNTED[fmt]})
        else:
            raise BadInput(f"{p}: no such file or folder")
    return out


def run(args: argparse.Namespace) -> int:
    from harness.history.counts import count_and_store, count_record
    from harness.timing import instructions as I

    if I.valgrind_version() is None:
        raise BadInput("valgrind not installed (apt-get install valgrind)")
    n1, n2 = args.n1 or I.N1, args.n2 or I.N2
    if not 0 < n1 < n2:
        raise BadInput(f"--n1 {n1} --n2 {n2}: need 0 < n1 < n2")
    targets = _targets(args)
    if args.store:
        res = count_and_store(args.db, [(t, "on demand") for t in targets], log=print,
                              counter=lambda path, backend: I.count_file(path, backend, n1, n2))
        counted, findings, failed = res["counted"], res["findings"], res["failed"]
    else:
        counted, findings, failed = [], [], []
        for t in targets:
            try:
                counted.append(count_record(t, I.count_file(t["path"], t["backend"], n1, n2)))
            except (RuntimeError, OSError, ValueError) as e:
                failed.append({"variant": t["variant"], "backend": t["backend"], "reason": str(e)[:300]})
    if args.json:
        print(json.dumps({"counts": counted, "findings": findings, "failed": failed}, indent=1, default=str))
    else:
        for c in counted:
            print(f"{c['variant']} on {c['backend']} {c['runtime_version']}: {c['ir_per_invoke'] / 1e6:.4f} M "
                  f"instructions per invoke (({c['ir_n2']} - {c['ir_n1']}) / ({c['n2']} - {c['n1']}); valgrind "
                  f"{c['valgrind_isa']}, kernels {c['kernel_isa']}; {c['seconds']:.0f} s)")
        for f in findings:
            print(f"  {f['verdict']}: {f['variant']} on {f['backend']}: {f['detail']}")
        for f in failed:
            print(f"  failed: {f['variant']} on {f['backend']}: {f['reason']}")
    from harness.exitcodes import CLEAN, GATE_FAILURE, REGRESSION
    return GATE_FAILURE if failed else REGRESSION if any(f["verdict"] == "regression" for f in findings) else CLEAN
