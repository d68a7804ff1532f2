"""``blendbench sensitivity DIR|MODEL``: per-layer sensitivity of an int8 scheme, per output."""
from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sensitivity", help="Per-layer table: one layer kept in float (or quantized alone), per-output errors.",
        description="For every Conv/MatMul/Gemm of the model's fp32 ONNX graph, re-quantize with that layer kept "
                    "in float (--mode float-one) or with that layer alone quantized (--mode quant-one), run it on "
                    "the held-out sets with onnxruntime and print the per-output errors (worst coefficient p99 "
                    "with its name, rotation p99 in degrees, landmark p99 in pixels) and ΔMNE vs the fp32 graph. "
                    "TARGET is an artifact folder (its onnx.fp32 variant) or a registered model (shipped weights).")
    p.add_argument("target", help="artifact folder written by `blendbench export`, or a registered model name")
    p.add_argument("--scheme", default="int8-static", choices=("int8-static", "int8-dynamic"))
    p.add_argument("--mode", default="float-one", choices=("float-one", "quant-one"))
    p.add_argument("--n", type=int, default=64, help="held-out samples per set (default 64)")
    p.add_argument("--calib-n", type=int, default=128, help="calibration samples (default 128)")
    p.add_argument("--layers", help="comma-separated node names (default: every quantizable layer)")
    p.add_argument("--json", metavar="FILE", help="also write the table's data as JSON")


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from harness.gate.sensitivity import sensitivity, sensitivity_table
    from models.jsonsafe import json_clean
    from models.errors import BadInput
    if args.n < 1 or args.calib_n < 1:
        raise BadInput("--n and --calib-n must be at least 1")
    console = Console(stderr=True)
    res = sensitivity(args.target, args.scheme, args.mode, n=args.n, calib_n=args.calib_n,
                      layers=[x.strip() for x in args.layers.split(",")] if args.layers else None,
                      progress=lambda msg: console.print(f"  {msg}"))
    print(sensitivity_table(res))
    if args.json:
        rows = [{"layer": r["layer"], "op": r["op"], **{k: v for k, v in r["metrics"].items() if k != "per_output"}}
                for r in res["rows"]]
        with open(args.json, "w") as f:
            json.dump(json_clean({**res, "rows": rows}), f, indent=1)
    return 0
