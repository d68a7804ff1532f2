"""``blendbench export``: every registered model to ONNX/TFLite x fp32/fp16/int8, plus the manifest."""
from __future__ import annotations

import argparse

from rich.markup import escape

from quantization.calibration import METHODS, CalibrationConfig


def register(sub) -> None:
    p = sub.add_parser("export", help="Convert registered models to ONNX/TFLite fp32/fp16/int8 with a manifest.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", required=True, help="artifact directory (manifest.json, export.log, <model>/...)")
    p.add_argument("--models", default="blendshapes", help="comma-separated registered model names")
    p.add_argument("--checkpoint", default=None, help="weights to export instead of the shipped ones (one model)")
    p.add_argument("--calib-n", type=int, default=CalibrationConfig.n, help="calibration samples for int8-static")
    p.add_argument("--calib-seed", type=int, default=CalibrationConfig.seed, help="calibration sampling seed")
    p.add_argument("--calib-method", choices=METHODS, default=CalibrationConfig.method,
                   help="ORT static calibration (TFLite static is always min/max)")
    p.add_argument("--variants", default="*", help="comma-separated globs over format.precision, e.g. 'onnx.*,*.fp16'")


def run(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from quantization.export import export_all

    models = [m.strip() for m in args.models.split(",") if m.strip()]
    manifest = export_all(args.out, models, checkpoint=args.checkpoint, calib_n=args.calib_n,
                          calib_seed=args.calib_seed, method=args.calib_method, variants=args.variants)
    fp32 = {(e["model"], e["format"]): e["bytes"] for e in manifest["variants"] if e["precision"] == "fp32"}
    table = Table(title=f"{args.out}/manifest.json")
    for col, just in (("variant", "left"), ("bytes", "right"), ("% of fp32", "right"), ("ops", "left")):
        table.add_column(col, justify=just, no_wrap=col != "ops")
    for e in manifest["variants"]:
        base = fp32.get((e["model"], e["format"]))
        table.add_row(e["name"], f"{e['bytes']:,}", f"{100 * e['bytes'] / base:.1f}" if base else "-",
                      _ops_summary(e["op_counts"]))
    Console().print(table)
    return 0


def _ops_summary(counts: dict[str, int], top: int = 3) -> str:
    """The most frequent quantization-related ops (or, for float files, conv/matmul), and the total."""
    marks = ("quantize", "integer", "[", "cast")
    keys = [k for k in counts if any(m in k.lower() for m in marks)] or [k for k in counts if k.upper().startswith(("CONV", "MATMUL", "GEMM"))]
    keys = sorted(keys, key=lambda k: (-counts[k], k))[:top]
    return escape(", ".join(f"{k}:{counts[k]}" for k in keys) + f" / {sum(counts.values())} ops")
