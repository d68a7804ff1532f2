"""Mutation check of the gate: change one fp32 ONNX file on purpose, then `blendbench validate` it.

    python research/mutate_onnx.py artifacts /tmp/mut-coef --coefficient jawOpen --factor 1.2
    python research/mutate_onnx.py artifacts /tmp/mut-rot --rotation
    python research/mutate_onnx.py artifacts /tmp/control --control
    blendbench validate /tmp/mut-coef        # exit 3, names jawOpen; /tmp/mut-rot: rot_p99_deg in degrees

Writes DST with the one variant (default blendshapes.onnx.fp32) and its manifest entry (sha256 updated).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    from harness.gate.mutation import coefficient_index, copy_variant, mutate
    from models.errors import BadInput
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", help="artifact folder written by `blendbench export`")
    p.add_argument("dst", help="folder to write the mutated copy to")
    p.add_argument("--variant", default="blendshapes.onnx.fp32")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--coefficient", help="coefficient name (or index) whose head channel is scaled")
    g.add_argument("--rotation", action="store_true", help="rotation head: r10 += 0.1 r00")
    g.add_argument("--control", action="store_true", help="copy the variant unchanged")
    p.add_argument("--factor", type=float, default=1.2, help="scale of the coefficient's channel (default 1.2)")
    a = p.parse_args(argv)
    try:
        if a.control:
            copy_variant(a.src, a.dst, a.variant)
            print(f"{a.dst}: {a.variant} unchanged")
            return 0
        if a.rotation:
            res = mutate(a.src, a.dst, a.variant, "rotation6d", channel=1, mix_from=0, amount=0.1)
        else:
            from models.registry import get_model
            model = a.variant.split(".")[0]
            labels = next(t.labels for t in get_model(model).outputs if t.kind == "coefficients")
            res = mutate(a.src, a.dst, a.variant, "blendshapes", channel=coefficient_index(labels, a.coefficient),
                         factor=a.factor)
    except BadInput as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.dst}: {res['variant']}: {res['node']} {res['change']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
