"""A file whose instructions per invoke grow by about 1 %, for the instruction count's detection check.

    python research/instruction_counts.py build --from A --variant blendshapes.onnx.fp32 --chain K --out DIR

writes ``DIR/manifest.json`` with ``A``'s ``variant`` alone, its file changed by a chain of K (Add c, Sub c)
pairs on its input (``research/release_ab_rates.py``'s ``add_chain``: a real graph change, the same outputs, a
new sha256). Then, into one history database (docs/regression.md, "Instruction counts"):

    blendbench count A --variants blendshapes.onnx.fp32 --store --db H     # first count
    blendbench count A --variants blendshapes.onnx.fp32 --store --db H     # A/A: "same", within 0.1 %
    blendbench count DIR --store --db H                                    # the chain: "regression", >= 0.5 %

ONNX Runtime's counts are not reproducible (docs/results.md, "Known weak points"), so the check that a 1 %
change is flagged every time runs on LiteRT. ``build-tflite`` writes the shipped model's TFLite fp32 file
exported again from torch with a chain of K (add c, subtract c) pairs on its input, and the same model
exported with no chain (the file the chain is compared with, from the same converter run), both under the
shipped variant's name, so the chain is a new build of that file:

    python research/instruction_counts.py build-tflite --model blendshapes --chain K --out DIR
    blendbench count DIR/base --store --db H             # twice: A/A, "same"
    blendbench count DIR/chainK --store --db H           # the chain, a new build: "regression" when >= 0.5 %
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
    t = sub.add_parser("build-tflite")
    t.add_argument("--model", default="blendshapes", help="a registered model (shipped weights)")
    t.add_argument("--chain", type=int, required=True, help="(add, subtract) pairs on the input")
    t.add_argument("--from", dest="src", default="artifacts", help="artifact folder whose <model>.tflite.fp32 entry "
                   "the manifest's entries copy (converter, checkpoint, I/O)")
    t.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.cmd == "build-tflite":
        build_tflite(args.model, args.chain, Path(args.out), Path(args.src))
        return
    from release_ab_rates import _rewrite, add_chain

    _rewrite(Path(args.src), Path(args.out), args.variant, add_chain(args.chain))
    print(f"{args.out}: {args.variant} + {args.chain} (Add, Sub) pairs on its input")


def build_tflite(model: str, k: int, out: Path, src: Path) -> None:
    """``out/base`` and ``out/chain<k>``: each a manifest with ``<model>.tflite.fp32`` (the entry of ``src``), the
    model exported again with no chain and with ``k`` pairs: the same converter, the same weights, two builds."""
    import json

    import litert_torch
    import torch
    from torch import nn

    from models.registry import get_model, load_model
    from quantization.export_tflite import _Named, op_counts
    from quantization.manifest import sha256_bytes
    spec = get_model(model)
    net = load_model(model).eval()
    x = torch.from_numpy(spec.calibration(1, 0)[spec.inputs[0].name][:1].astype("float32"))

    class Chain(nn.Module):
        def __init__(self, n: int):
            super().__init__()
            self.n, self.net = n, net

        def forward(self, x):
            for _ in range(self.n):
                x = (x + 0.5) - 0.5
            return self.net(x)

    ins, outs = [t.name for t in spec.inputs], [t.name for t in spec.outputs]
    template = next(v for v in json.loads((src / "manifest.json").read_text())["variants"]
                    if v["name"] == f"{model}.tflite.fp32")
    for n in (0, k):        # as quantization.export_tflite.fp32 converts: the contract's names in the signature
        named = _Named(Chain(n), ins, outs).eval()
        data = bytes(litert_torch.convert(named, sample_kwargs={ins[0]: x}).model_content())
        d = out / ("base" if n == 0 else f"chain{n}")
        d.mkdir(parents=True, exist_ok=True)
        (d / "file.tflite").write_bytes(data)
        ops = op_counts(data)
        entry = {**template, "path": "file.tflite", "bytes": len(data), "sha256": sha256_bytes(data), "op_counts": ops}
        (d / "manifest.json").write_text(json.dumps({"schema": 1, "variants": [entry]}, indent=1))
        print(f"{d}: {template['name']}, {len(data):,} bytes, ops {dict(sorted(ops.items()))}")


if __name__ == "__main__":
    main()
