"""How many first convolutions an int8 scheme keeps float, against the gate's per-output errors.

    python research/float_layers_sweep.py --model blendshapes --precision int8-static --keep 6,9,12 \
        --out runs/float_sweep [--n 64,256] [--backends litert,onnxruntime]

For each N in ``--keep``: export the model's ONNX and TFLite files of that precision with the first N
convolutions float (``quantization/float_layers.toml`` overridden for this process only) into
``OUT/kN``, validate them on each ``--n`` (held-out samples per set) and print one row per file and
runtime: worst coefficient p99, rotation p99, bytes. Latency of two choices: ``blendbench compare
OUT/k6 OUT/k12 --backends litert``. Writes ``OUT/sweep.json``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from quantization import float_layers


def keep_first(model: str, precision: str, k: int) -> None:
    """Make ``float_first(model, precision)`` answer ``k`` in this process (the other rows as configured)."""
    table = float_layers._table

    def float_first(m: str, p: str) -> int:
        return k if (m, p) == (model, precision) else int(table().get(m, {}).get(p, 0))

    float_layers.float_first = float_first


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="blendshapes")
    ap.add_argument("--precision", default="int8-static", choices=("int8-static", "int8-dynamic"))
    ap.add_argument("--keep", default="6,12", help="comma-separated N (first convolutions kept float)")
    ap.add_argument("--n", default="64,256", help="comma-separated held-out samples per set")
    ap.add_argument("--backends", default="litert,onnxruntime")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from harness.cli import main as cli
    from harness.gate.validate import validate_dir

    out, rows = Path(a.out), []
    print("| keep float | n | file | runtime | coef p99 (worst) | rot p99 ° | bytes |\n|---|---|---|---|---|---|---|")
    for k in (int(x) for x in a.keep.split(",")):
        keep_first(a.model, a.precision, k)
        d = out / f"k{k}"
        try:
            cli(["export", "--out", str(d), "--models", a.model, "--variants", f"*.{a.precision}"])
        except SystemExit as e:
            if e.code:
                raise
        for n in (int(x) for x in a.n.split(",")):
            res = validate_dir(d, n=n, backends=a.backends.split(","))
            for v in res["variants"]:
                row = {"keep": k, "n": n, "file": v["name"], "runtime": v["runtime"], "coef_p99": v.get("coef_p99"),
                       "rot_p99_deg": v.get("rot_p99_deg"), "bytes": v["bytes"], "reason": v.get("reason", "")}
                rows.append(row)
                print(f"| {k} | {n} | {v['name']} | {v['runtime']} | {row['coef_p99']:.4f} | "
                      f"{row['rot_p99_deg']:.3f} | {v['bytes']:,} |", flush=True)
    (out / "sweep.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
