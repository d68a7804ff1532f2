"""Make a candidate artifact folder B from a release folder A for the `blendbench compare` demo.

    python research/compare_demo.py A B

B is A with its ``blendshapes.onnx.fp32`` slowed (an input-dependent chain of 512x512 MatMuls whose result
is multiplied by 0 and added to the output: the same numbers, more work) and its ``blendshapes.onnx.fp16``
perturbed (+0.03 on every blendshape score: the same speed, worse MNE); every other entry is A's. The two
changed files are listed in B through `blendbench import` (release "candidate").
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harness.imports.importer import import_file  # noqa: E402

OUT = "blendshapes"


def _rewire(model: onnx.ModelProto) -> tuple[str, int]:
    """Rename the graph's blendshapes output to an inner tensor; (its new name, its element type)."""
    raw = OUT + "_raw"
    for node in model.graph.node:
        node.output[:] = [raw if o == OUT else o for o in node.output]
    etype = next(o.type.tensor_type.elem_type for o in model.graph.output if o.name == OUT)
    return raw, etype


def slowed(src: Path, dst: Path, k: int = 512, n: int = 4) -> None:
    m = onnx.load(src)
    raw, etype = _rewire(m)
    dt = helper.tensor_dtype_to_np_dtype(etype)
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.normal(0, 0.01, (292, k)).astype(dt), "slow_w0"),
             numpy_helper.from_array(np.array([1, 292], np.int64), "slow_shape"),
             numpy_helper.from_array(np.zeros((1,), dt), "slow_zero")]
    nodes = [helper.make_node("Reshape", ["landmarks", "slow_shape"], ["slow_x"])]
    if dt != np.float32:
        nodes.append(helper.make_node("Cast", ["slow_x"], ["slow_xc"], to=etype))
    prev = "slow_xc" if dt != np.float32 else "slow_x"
    nodes.append(helper.make_node("MatMul", [prev, "slow_w0"], ["slow_h0"]))
    for i in range(n):
        inits.append(numpy_helper.from_array((rng.normal(0, 1 / np.sqrt(k), (k, k))).astype(dt), f"slow_w{i + 1}"))
        nodes.append(helper.make_node("MatMul", [f"slow_h{i}", f"slow_w{i + 1}"], [f"slow_h{i + 1}"]))
    nodes += [helper.make_node("ReduceSum", [f"slow_h{n}"], ["slow_s"], keepdims=1),
              helper.make_node("Mul", ["slow_s", "slow_zero"], ["slow_z"]),
              helper.make_node("Add", [raw, "slow_z"], [OUT])]
    m.graph.node.extend(nodes)
    m.graph.initializer.extend(inits)
    onnx.checker.check_model(m)
    onnx.save(m, dst)


def perturbed(src: Path, dst: Path, offset: float = 0.03) -> None:
    m = onnx.load(src)
    raw, etype = _rewire(m)
    dt = helper.tensor_dtype_to_np_dtype(etype)
    m.graph.initializer.append(numpy_helper.from_array(np.full((1,), offset, dt), "perturb_offset"))
    m.graph.node.append(helper.make_node("Add", [raw, "perturb_offset"], [OUT]))
    onnx.checker.check_model(m)
    onnx.save(m, dst)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="release artifact folder (blendbench export ... --variants onnx.fp32,onnx.fp16,...)")
    ap.add_argument("b", type=Path, help="candidate folder to write (replaced)")
    args = ap.parse_args()
    shutil.rmtree(args.b, ignore_errors=True)
    shutil.copytree(args.a, args.b)
    work = args.b / "demo-src"
    work.mkdir()
    slowed(args.a / "blendshapes/onnx_fp32.onnx", work / "slowed.onnx")
    perturbed(args.a / "blendshapes/onnx_fp16.onnx", work / "perturbed.onnx")
    for f, name in ((work / "slowed.onnx", "blendshapes.onnx.fp32"), (work / "perturbed.onnx", "blendshapes.onnx.fp16")):
        e = import_file(f, "blendshapes", name, args.b, release="candidate")
        print(f"{name}: {f.name} -> {args.b / e['path']} ({e['precision']}, {e['bytes']:,} bytes)")
    shutil.rmtree(work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
