"""A file whose instructions per invoke grow by about 1 %, for the instruction count's detection check.

    python research/instruction_counts.py build --from A --variant blendshapes.onnx.fp32 --chain K --out DIR

writes ``DIR/manifest.json`` with ``A``'s ``variant`` alone, its file changed by a chain of K (Add c, Sub c)
pairs on its input (``research/release_ab_rates.py``'s ``add_chain``: a real graph change, the same outputs, a
new sha256). Then, into one history database (docs/regression.md, "Instruction counts"):

    blendbench count A --variants blendshapes.onnx.fp32 --store --db H     # first count
    blendbench count A --variants blendshapes.onnx.fp32 --store --db H     # A/A: "same", within 0.1 %
    blendbench count DIR --store --db H                                    # the chain: "regression", >= 0.5 %
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("--from", dest="src", required=True, help="artifact folder (manifest.json)")
    b.add_argument("--variant", default="blendshapes.onnx.fp32")
    b.add_argument("--chain", type=int, required=True, help="(Add, Sub) pairs on the input")
    b.add_argument("--out", required=True)
    args = ap.parse_args()
    from release_ab_rates import _rewrite, add_chain

    _rewrite(Path(args.src), Path(args.out), args.variant, add_chain(args.chain))
    print(f"{args.out}: {args.variant} + {args.chain} (Add, Sub) pairs on its input")


if __name__ == "__main__":
    main()
